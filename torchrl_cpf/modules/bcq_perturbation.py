"""BCQ's perturbation network: a bounded correction of a behaviour-model action."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from torchrl_cpf.modules.io_widths import check_input_width
from torchrl_cpf.modules.reduced_precision_linear import (
    check_matmul_dtype,
    reduced_precision_linear,
)
from torchrl_cpf.modules.split_input_linear import SplitInputLinear
from torchrl_cpf.utils.argument_checks import check_positive_int, check_positive_ints

_ACTIVATIONS = {"relu": torch.relu_, "tanh": torch.tanh_}
_WHAT = "perturbation network"


class BCQPerturbation(nn.Module):
    """``xi(s, a) = clamp(a + phi * max_action * tanh(f(s, a)), -max_action, max_action)``.

    The MLP ``f`` has ``hidden_sizes`` hidden units with ``activation`` (OSRL's
    ``MLPGaussianPerturbationActor``: ``[256, 256]``, tanh hidden units, ``phi = 0.05``).
    Observation and action batch shapes broadcast (``[B, 1, D]`` with ``[B, n, A]``).

    Args:
        observation_dim: D.
        action_dim: A.
        hidden_sizes: hidden widths.
        phi: the largest perturbation, as a fraction of ``max_action`` (0.05).
        activation: hidden activation, ``"tanh"`` (OSRL) or ``"relu"`` (the original BCQ).
        max_action: the action bound (actions live in ``[-max_action, max_action]``).
        matmul_dtype: optional reduced precision (``torch.bfloat16``) of the matrix products;
            the (small) output is cast back to float32.

    Examples:
        >>> xi = BCQPerturbation(observation_dim=3, action_dim=2, hidden_sizes=(8, 8))
        >>> a = torch.rand(5, 2) * 2 - 1
        >>> out = xi(torch.randn(5, 3), a)
        >>> out.shape, bool(((out - a).abs() <= 0.05 + 1e-6).all())
        (torch.Size([5, 2]), True)
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        hidden_sizes: Sequence[int] = (256, 256),
        phi: float = 0.05,
        activation: str = "tanh",
        max_action: float = 1.0,
        matmul_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        check_positive_int("observation_dim", observation_dim)
        check_positive_int("action_dim", action_dim)
        hidden_sizes = check_positive_ints("hidden_sizes", hidden_sizes)
        if not 0 <= float(phi):
            raise ValueError(f"phi must be >= 0, got {phi!r}")
        if not float(max_action) > 0:
            raise ValueError(f"max_action must be > 0, got {max_action!r}")
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}"
            )
        self.observation_dim = observation_dim
        self.action_dim = action_dim
        self.phi = float(phi)
        self.max_action = float(max_action)
        self.activation = activation
        self.matmul_dtype = check_matmul_dtype(matmul_dtype)
        self.input_layer = SplitInputLinear(
            (observation_dim, action_dim), hidden_sizes[0], matmul_dtype=matmul_dtype
        )
        self.hidden_layers = nn.ModuleList(
            [nn.Linear(hidden_sizes[i], hidden_sizes[i + 1]) for i in range(len(hidden_sizes) - 1)]
        )
        self.output_layer = nn.Linear(hidden_sizes[-1], action_dim)

    @property
    def supports_interval_bounds(self) -> bool:
        """:meth:`bounds` applies: full-precision products only, and the forward it bounds is
        this class's (a subclass with its own ``forward`` needs its own ``bounds``)."""
        cls = type(self)
        return self.matmul_dtype is None and (
            cls.forward is BCQPerturbation.forward or cls.bounds is not BCQPerturbation.bounds)

    @torch.no_grad()
    def bounds(
        self, observation: Tensor, action_low: Tensor, action_high: Tensor,
        native: bool | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Float64 interval bounds of the perturbed action over the box
        ``[action_low, action_high]``: ``a + phi * max_action * tanh(f)`` is bounded by adding
        the box's ends and the bounds of ``tanh(f)``, then clamping (both monotone). The
        bounds of ``tanh(f)`` come from the native kernel where it applies (``native=None``;
        :func:`~torchrl_cpf.modules.linear_relaxation_bounds.native_interval_mlp_bounds`, the
        same operations in one call), from PyTorch's operations with ``native=False``.

        Examples:
            >>> xi = BCQPerturbation(3, 2, hidden_sizes=[16])
            >>> obs, lo = torch.randn(1, 1, 3), torch.full((1, 1, 2), -0.3)
            >>> low, high = xi.bounds(obs, lo, lo + 0.2)
            >>> a = xi(obs, lo + 0.2 * torch.rand(1, 500, 2)).double()
            >>> bool(((a >= low) & (a <= high)).all())
            True
        """
        from torchrl_cpf.modules.interval_bounds import (elementwise_error, linear_bounds,
                                                         monotone_bounds, split_linear_bounds,
                                                         widen)

        # float32 rounding included (interval_bounds): ReLU is exact, tanh is widened
        dtype = self.output_layer.weight.dtype
        act_dtype = None if self.activation == "relu" else dtype
        act = torch.relu if self.activation == "relu" else torch.tanh
        bounds = None
        if native is not False:  # the constructor allows relu and tanh only
            from torchrl_cpf.modules.linear_relaxation_bounds import native_interval_mlp_bounds

            bounds = native_interval_mlp_bounds(
                self.input_layer, [*self.hidden_layers, self.output_layer], observation,
                action_low, action_high, relu_hidden=self.activation == "relu")
        if bounds is not None:
            low, high = bounds
        else:
            low, high = split_linear_bounds(self.input_layer, observation, action_low,
                                            action_high)
            low, high = monotone_bounds(act, low, high, act_dtype)
            for layer in self.hidden_layers:
                low, high = linear_bounds(low, high, layer.weight, layer.bias)
                low, high = monotone_bounds(act, low, high, act_dtype)
            low, high = linear_bounds(low, high, self.output_layer.weight,
                                      self.output_layer.bias)
            low, high = monotone_bounds(torch.tanh, low, high, dtype)
        scale = self.phi * self.max_action
        lower = action_low.to(low.dtype) + scale * low
        upper = action_high.to(high.dtype) + scale * high
        # the product by scale and the sum, each rounded once in float32 (clamp is exact)
        lower, upper = widen(lower, upper, elementwise_error(lower, upper, dtype, ulps=1)
                             + elementwise_error(scale * low, scale * high, dtype, ulps=1))
        return (lower.clamp(-self.max_action, self.max_action),
                upper.clamp(-self.max_action, self.max_action))

    def forward(self, observation: Tensor, action: Tensor) -> Tensor:
        check_input_width(observation, self.observation_dim, "observation", _WHAT)
        check_input_width(action, self.action_dim, "action", _WHAT)
        act_fn = _ACTIVATIONS[self.activation]
        h = act_fn(self.input_layer(observation, action))
        for layer in self.hidden_layers:
            h = act_fn(reduced_precision_linear(h, layer.weight, layer.bias, self.matmul_dtype))
        out = self.output_layer
        delta = reduced_precision_linear(h, out.weight, out.bias, self.matmul_dtype)
        delta = torch.tanh(delta.to(out.weight.dtype))
        scale = self.phi * self.max_action
        return (action + scale * delta).clamp(-self.max_action, self.max_action)
