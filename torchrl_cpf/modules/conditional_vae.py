"""The state-conditional VAE behaviour model of BCQ and BEAR."""
from __future__ import annotations

import torch
from torch import Tensor, nn

from torchrl_cpf.modules.io_widths import check_input_width
from torchrl_cpf.modules.reduced_precision_linear import (
    check_matmul_dtype,
    reduced_precision_linear,
)
from torchrl_cpf.modules.split_input_linear import SplitInputLinear
from torchrl_cpf.utils.argument_checks import check_ordered_bounds, check_positive_int


#: The methods that decode (what ``decode_bounds`` bounds, the native candidates replace, and
#: the filter's network check guards).
DECODING_METHODS = ("decode", "decode_pre_tanh", "_mlp")


class ConditionalVAE(nn.Module):
    """A VAE of the behaviour policy ``p(a | s)`` (Fujimoto et al., BCQ; OSRL's ``VAE``).

    Encoder ``(s, a) -> (mean, std)`` of ``q(z | s, a)``, decoder ``(s, z) -> a = tanh(.)``,
    both with two hidden layers of ``hidden_size`` ReLU units (OSRL: 400). The latent has
    ``latent_dim = 2 * action_dim`` dimensions by default, the encoder's log-std is clamped
    to ``log_std_bounds = (-4, 15)``, and latent codes drawn from the prior ``N(0, I)`` are
    clipped to the box ``[-latent_clip, latent_clip]^latent_dim`` (0.5), as in BCQ.

    The decoder broadcasts: ``decode(observation [B, 1, D], z [B, n, L]) -> [B, n, A]`` runs
    the observation half of its first layer once per state.

    Args:
        observation_dim: D.
        action_dim: A.
        hidden_size: hidden width of encoder and decoder (400).
        latent_dim: L; ``2 * action_dim`` if None.
        latent_clip: half-width of the latent box for prior samples (0.5).
        log_std_bounds: clamp of the encoder's log-std ((-4, 15)).
        matmul_dtype: optional reduced precision (``torch.bfloat16``) of the matrix products;
            the (small) outputs are cast back to float32.

    Examples:
        >>> vae = ConditionalVAE(observation_dim=3, action_dim=2, hidden_size=16)
        >>> vae.latent_dim, vae.latent_clip
        (4, 0.5)
        >>> obs = torch.randn(5, 3)
        >>> recon, mean, std = vae(obs, torch.rand(5, 2) * 2 - 1)
        >>> recon.shape, mean.shape
        (torch.Size([5, 2]), torch.Size([5, 4]))
        >>> z = vae.sample_latent((5, 10))                      # clipped prior draws
        >>> bool(z.abs().max() <= 0.5), vae.decode(obs.unsqueeze(1), z).shape
        (True, torch.Size([5, 10, 2]))
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        hidden_size: int = 400,
        latent_dim: int | None = None,
        latent_clip: float = 0.5,
        log_std_bounds: tuple[float, float] = (-4.0, 15.0),
        matmul_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if latent_dim is None:
            latent_dim = 2 * action_dim if isinstance(action_dim, int) else action_dim
        for name, value in (
            ("observation_dim", observation_dim),
            ("action_dim", action_dim),
            ("hidden_size", hidden_size),
            ("latent_dim", latent_dim),
        ):
            check_positive_int(name, value)
        if not float(latent_clip) > 0:
            raise ValueError(f"latent_clip must be > 0, got {latent_clip!r}")
        log_std_bounds = check_ordered_bounds("log_std_bounds", log_std_bounds)
        self.observation_dim = observation_dim
        self.action_dim = action_dim
        self.latent_dim = latent_dim
        self.latent_clip = float(latent_clip)
        self.log_std_bounds = log_std_bounds
        self.matmul_dtype = check_matmul_dtype(matmul_dtype)
        self.encoder_input = SplitInputLinear(
            (observation_dim, action_dim), hidden_size, matmul_dtype=matmul_dtype
        )
        self.encoder_hidden = nn.Linear(hidden_size, hidden_size)
        # mean and log-std heads fused into one matrix (same init distribution as two heads)
        self.encoder_head = nn.Linear(hidden_size, 2 * latent_dim)
        self.decoder_input = SplitInputLinear(
            (observation_dim, latent_dim), hidden_size, matmul_dtype=matmul_dtype
        )
        self.decoder_hidden = nn.Linear(hidden_size, hidden_size)
        self.decoder_head = nn.Linear(hidden_size, action_dim)

    def encode(self, observation: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """Returns the mean and standard deviation of ``q(z | s, a)``."""
        self._check_width(observation, self.observation_dim, "observation")
        self._check_width(action, self.action_dim, "action")
        out = self._mlp(
            self.encoder_input, observation, action, self.encoder_hidden, self.encoder_head
        )
        mean, log_std = out.split(self.latent_dim, dim=-1)
        std = log_std.clamp(*self.log_std_bounds).exp()
        return mean, std

    def decode_pre_tanh(self, observation: Tensor, z: Tensor) -> Tensor:
        """The decoder's output before the final tanh (BEAR's MMD is computed on it)."""
        self._check_width(observation, self.observation_dim, "observation")
        self._check_width(z, self.latent_dim, "latent z")
        return self._mlp(self.decoder_input, observation, z, self.decoder_hidden, self.decoder_head)

    def decode(self, observation: Tensor, z: Tensor) -> Tensor:
        """Decodes latent codes into actions in ``[-1, 1]`` (batch shapes broadcast)."""
        return torch.tanh(self.decode_pre_tanh(observation, z))

    @property
    def supports_interval_bounds(self) -> bool:
        """:meth:`decode_bounds` applies: full-precision products only (bf16 rounding is not
        bounded by float64 interval arithmetic), and the decoding it bounds is this class's (a
        subclass with its own ``decode``, ``decode_pre_tanh`` or ``_mlp`` needs its own
        ``decode_bounds``: the inherited one bounds another function).

        Examples:
            >>> class Halved(ConditionalVAE):
            ...     def decode(self, observation, z):
            ...         return super().decode(observation, z) * 0.5
            >>> ConditionalVAE(3, 2).supports_interval_bounds, Halved(3, 2).supports_interval_bounds
            (True, False)
        """
        cls = type(self)
        decoding_is_ours = all(getattr(cls, name) is getattr(ConditionalVAE, name)
                               for name in DECODING_METHODS)
        return self.matmul_dtype is None and (
            decoding_is_ours or cls.decode_bounds is not ConditionalVAE.decode_bounds)

    @torch.no_grad()
    def decode_bounds(
        self, observation: Tensor, z_low: Tensor, z_high: Tensor, method: str = "linear"
    ) -> tuple[Tensor, Tensor]:
        """Float64 bounds of :meth:`decode` over the latent box ``[z_low, z_high]``
        (``observation`` broadcasts against the boxes, e.g. ``[R, 1, obs]`` with ``[R, m, L]``).

        ``method="linear"`` (default) bounds the decoder before its tanh by linear relaxation
        (:func:`~torchrl_cpf.modules.linear_relaxation_bounds.split_mlp_bounds`, never wider
        than intervals and far tighter over wide boxes: over the whole latent box of the
        trained PointGoal1 BCQ the action box is 0.10 x 0.57 wide in the median state);
        ``"interval"`` uses interval propagation (also what ``linear`` falls back to with
        ``observation`` not broadcast as ``[R, 1, obs]``). Both include the float32 decoder's
        own rounding (:mod:`~torchrl_cpf.modules.interval_bounds`), so they hold the actions
        it computes.

        Examples:
            >>> vae = ConditionalVAE(3, 2, hidden_size=16)
            >>> obs, lo = torch.randn(1, 1, 3), torch.full((1, 1, 4), -0.2)
            >>> low, high = vae.decode_bounds(obs, lo, lo + 0.1)
            >>> a = vae.decode(obs, lo + 0.1 * torch.rand(1, 500, 4)).double()
            >>> bool(((a >= low) & (a <= high)).all())
            True
        """
        from torchrl_cpf.modules.interval_bounds import (linear_bounds, monotone_bounds,
                                                         split_linear_bounds)
        from torchrl_cpf.modules.linear_relaxation_bounds import split_mlp_bounds

        if method not in ("linear", "interval"):
            raise ValueError(f"method must be 'linear' or 'interval', got {method!r}")
        if method == "linear" and observation.ndim == z_low.ndim and observation.shape[-2] == 1:
            trunk = nn.Sequential(nn.ReLU(), self.decoder_hidden, nn.ReLU(), self.decoder_head)
            low, high = split_mlp_bounds(self.decoder_input, trunk, observation, z_low, z_high)
        else:
            # float32 rounding included (interval_bounds): the bounds hold the float32 decoder's
            # actions; ReLU is exact, tanh is widened by a few ulps
            low, high = split_linear_bounds(self.decoder_input, observation, z_low, z_high)
            low, high = linear_bounds(low.relu(), high.relu(), self.decoder_hidden.weight,
                                      self.decoder_hidden.bias)
            low, high = linear_bounds(low.relu(), high.relu(), self.decoder_head.weight,
                                      self.decoder_head.bias)
        return monotone_bounds(torch.tanh, low, high, self.decoder_head.weight.dtype)

    def sample_latent(
        self,
        batch_shape: tuple[int, ...] | torch.Size,
        device: torch.device | str | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Latent codes from the prior ``N(0, I)`` clipped to the latent box."""
        device = self.decoder_head.weight.device if device is None else device
        z = torch.randn(
            (*batch_shape, self.latent_dim),
            device=device,
            dtype=self.decoder_head.weight.dtype,
            generator=generator,
        )
        return z.clamp_(-self.latent_clip, self.latent_clip)

    def forward(self, observation: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Reconstruction ``decode(s, mean + std * eps)`` with the posterior's mean and std."""
        mean, std = self.encode(observation, action)
        z = mean + std * torch.randn_like(std)
        return self.decode(observation, z), mean, std

    def _mlp(
        self,
        input_layer: SplitInputLinear,
        observation: Tensor,
        other: Tensor,
        hidden: nn.Linear,
        head: nn.Linear,
    ) -> Tensor:
        """The encoder's or the decoder's two ReLU layers and linear head (float32 output)."""
        dtype = self.matmul_dtype
        h = torch.relu_(input_layer(observation, other))
        h = torch.relu_(reduced_precision_linear(h, hidden.weight, hidden.bias, dtype))
        return reduced_precision_linear(h, head.weight, head.bias, dtype).to(head.weight.dtype)

    @staticmethod
    def _check_width(x: Tensor, width: int, name: str) -> None:
        check_input_width(x, width, name, "VAE")
