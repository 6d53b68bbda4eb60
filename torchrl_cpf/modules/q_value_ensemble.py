"""An ensemble of K state-action value MLPs evaluated in one vectorised call."""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from torchrl_cpf.modules.io_widths import check_input_width
from torchrl_cpf.modules.reduced_precision_linear import check_matmul_dtype
from torchrl_cpf.utils.argument_checks import check_positive_int, check_positive_ints

_ACTIVATIONS = {"relu": torch.relu_, "tanh": torch.tanh_}


class _ValueHead(torch.autograd.Function):
    """``hidden [K, N, H] @ weight [K, H, 1]`` whose backward writes contiguous gradients: the
    hidden layers' ReLU backward and products run several times slower on the strided
    gradient of the transposed product ``[K, 1, H] @ [K, H, N]``, and autograd's weight
    gradient of this one is a strided GEMV. The gradients are an elementwise product and one
    ``[K, 1, N] @ [K, N, H]`` product."""

    @staticmethod
    def forward(hidden: Tensor, weight: Tensor) -> Tensor:
        return torch.bmm(hidden, weight)

    @staticmethod
    def setup_context(ctx, inputs: tuple[Tensor, Tensor], output: Tensor) -> None:  # noqa: ANN001
        ctx.save_for_backward(*inputs)  # (separate from forward: torch.func compatible)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, Tensor | None]:  # noqa: ANN001
        hidden, weight = ctx.saved_tensors
        grad_hidden = grad_weight = None
        if ctx.needs_input_grad[0]:
            grad_hidden = grad * weight.transpose(1, 2)  # [K, N, 1] * [K, 1, H]
        if ctx.needs_input_grad[1]:
            grad_weight = torch.bmm(grad.transpose(1, 2), hidden).transpose(1, 2)
        return grad_hidden, grad_weight


class QValueEnsemble(nn.Module):
    """K independent MLP critics ``Q_k(s, a)`` with stacked weights.

    The weights of the K networks are stored as ``[K, in, out]`` tensors, so the whole ensemble
    is a handful of batched matrix products (``torch.baddbmm``) instead of K Python-level
    calls. The first layer is split into an observation part and an action part (as
    :class:`~torchrl_cpf.modules.split_input_linear.SplitInputLinear`), so ``observation`` and
    ``action`` only need broadcastable batch shapes: with observations ``[B, 1, D]`` and
    ``n`` candidate actions ``[B, n, A]`` the observation product runs once per state.
    Each network is initialised like an ``nn.Linear`` stack on ``cat(observation, action)``.

    Args:
        observation_dim: observation width D.
        action_dim: action width A.
        num_nets: ensemble size K. BCQ/BEAR's lambda-mixed target treats the first and the
            second half of the ensemble as the two "double-Q" groups, as OSRL does with its
            ``EnsembleDoubleQCritic(num_q=2)`` (4 networks, the default here).
        hidden_sizes: hidden widths (OSRL: ``[256, 256]``).
        activation: ``"relu"`` (OSRL) or ``"tanh"``.
        matmul_dtype: optional reduced precision (``torch.bfloat16``) for the products of the
            input and hidden layers; the output layer accumulates and returns float32.
        max_chunk_elements: large batches are evaluated in chunks of leading-batch rows whose
            ``[K, rows, H]`` activations hold at most about this many elements (the values do
            not depend on it; it keeps the activations in cache).

    Returns (forward):
        ``[K, *batch, 1]`` values, ``batch`` the broadcast of the two inputs' batch shapes.

    Examples:
        >>> q = QValueEnsemble(observation_dim=3, action_dim=2, num_nets=4, hidden_sizes=(8, 8))
        >>> q(torch.randn(5, 1, 3), torch.randn(5, 7, 2)).shape
        torch.Size([4, 5, 7, 1])
        >>> net = q.member(2)          # the third network as a plain nn.Sequential
        >>> obs, act = torch.randn(6, 3), torch.randn(6, 2)
        >>> bool(torch.allclose(q(obs, act)[2], net(torch.cat([obs, act], -1)), atol=1e-6))
        True
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        num_nets: int = 4,
        hidden_sizes: Sequence[int] = (256, 256),
        activation: str = "relu",
        matmul_dtype: torch.dtype | None = None,
        max_chunk_elements: int = 2**20,
    ) -> None:
        super().__init__()
        for name, value in (
            ("observation_dim", observation_dim),
            ("action_dim", action_dim),
            ("num_nets", num_nets),
            ("max_chunk_elements", max_chunk_elements),
        ):
            check_positive_int(name, value)
        hidden_sizes = check_positive_ints("hidden_sizes", hidden_sizes)
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}"
            )
        self.observation_dim = observation_dim
        self.action_dim = action_dim
        self.num_nets = num_nets
        self.hidden_sizes = hidden_sizes
        self.activation = activation
        self.matmul_dtype = check_matmul_dtype(matmul_dtype)
        self.max_chunk_elements = max_chunk_elements
        k, h0 = num_nets, hidden_sizes[0]
        # (nested, not top-level: torchrl's target-parameter copies of top-level tensors would
        # be listed among the loss's parameters)
        self.input_layer = nn.ParameterDict(
            {
                "observation_weight": nn.Parameter(torch.empty(k, observation_dim, h0)),
                "action_weight": nn.Parameter(torch.empty(k, action_dim, h0)),
                "bias": nn.Parameter(torch.empty(k, 1, h0)),
            }
        )
        sizes = list(hidden_sizes) + [1]
        self.weights = nn.ParameterList(
            [nn.Parameter(torch.empty(k, sizes[i], sizes[i + 1])) for i in range(len(sizes) - 1)]
        )
        self.biases = nn.ParameterList(
            [nn.Parameter(torch.empty(k, 1, sizes[i + 1])) for i in range(len(sizes) - 1)]
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Initialises every member like ``nn.Linear`` (uniform in +-1/sqrt(fan_in))."""
        with torch.no_grad():
            bound = 1.0 / math.sqrt(self.observation_dim + self.action_dim)
            for p in self.input_layer.values():
                p.uniform_(-bound, bound)
            for weight, bias in zip(self.weights, self.biases):
                bound = 1.0 / math.sqrt(weight.shape[1])
                weight.uniform_(-bound, bound)
                bias.uniform_(-bound, bound)

    def forward(
        self, observation: Tensor, action: Tensor, full_precision_output: bool = True
    ) -> Tensor:
        """Values ``[K, *batch, 1]`` (float32).

        With ``matmul_dtype`` set and ``full_precision_output=False`` the output layer also
        runs in ``matmul_dtype`` (its result rounded to about 3 significant digits, then cast
        to float32): for no-grad uses such as TD targets, where that rounding is far below the
        target's sampling noise. The regressed values (``full_precision_output=True``, the
        default) always come from a float32 output layer.
        """
        check_input_width(observation, self.observation_dim, "observation", "critic")
        check_input_width(action, self.action_dim, "action", "critic")
        batch = torch.broadcast_shapes(observation.shape[:-1], action.shape[:-1])
        # Evaluate in chunks along the leading batch dimension so that the [K, rows, H]
        # activations stay in cache: one [4, 5120, 256] pass is memory-bound on a CPU.
        rows_per_lead = math.prod(batch[1:])
        width = self.num_nets * max(self.hidden_sizes)
        lead = max(1, self.max_chunk_elements // max(1, width * rows_per_lead))
        if len(batch) == 0 or batch[0] <= lead:
            return self._forward_block(observation, action, full_precision_output)

        def rows(x: Tensor, start: int) -> Tensor:
            if x.dim() - 1 < len(batch) or x.shape[0] == 1:
                return x  # broadcast along the chunked dimension
            return x[start : start + lead]

        chunks = [
            self._forward_block(rows(observation, i), rows(action, i), full_precision_output)
            for i in range(0, batch[0], lead)
        ]
        return torch.cat(chunks, dim=1)

    def _forward_block(
        self, observation: Tensor, action: Tensor, full_precision_output: bool
    ) -> Tensor:
        k, h0 = self.num_nets, self.hidden_sizes[0]
        dtype = self.matmul_dtype
        obs_batch, act_batch = observation.shape[:-1], action.shape[:-1]
        batch = torch.broadcast_shapes(obs_batch, act_batch)
        first = self.input_layer
        obs_w, act_w, in_b = first["observation_weight"], first["action_weight"], first["bias"]
        if dtype is not None:
            observation, action = observation.to(dtype), action.to(dtype)
            obs_w, act_w, in_b = obs_w.to(dtype), act_w.to(dtype), in_b.to(dtype)
        # First layer, split in an observation and an action product, each [K, n_rows, H0];
        # the products' outputs are not saved for backward, so they are updated in place.
        obs_part = torch.matmul(observation.reshape(-1, self.observation_dim), obs_w)
        # (batch shapes are right-aligned: pad them on the left, after the ensemble dim)
        obs_shape = (1,) * (len(batch) - len(obs_batch)) + tuple(obs_batch)
        act_shape = (1,) * (len(batch) - len(act_batch)) + tuple(act_batch)
        obs_part = obs_part.add_(in_b).view(k, *obs_shape, h0)
        act_part = torch.matmul(action.reshape(-1, self.action_dim), act_w)
        act_part = act_part.view(k, *act_shape, h0)
        if act_shape == tuple(batch):
            hidden = act_part.add_(obs_part)
        elif obs_shape == tuple(batch):
            hidden = obs_part.add_(act_part)
        else:
            hidden = obs_part + act_part
        act_fn = _ACTIVATIONS[self.activation]
        hidden = act_fn(hidden.reshape(k, -1, h0))
        n_layers = len(self.weights)
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            if i < n_layers - 1:
                if dtype is not None:
                    weight, bias = weight.to(dtype), bias.to(dtype)
                hidden = act_fn(torch.bmm(hidden, weight).add_(bias))
            else:
                # Output layer, in float32 unless told otherwise.
                if dtype is None or full_precision_output:
                    hidden = hidden.to(weight.dtype)
                else:
                    weight = weight.to(dtype)
                if torch.is_grad_enabled() and (hidden.requires_grad or weight.requires_grad):
                    # [K, N, H] @ [K, H, 1] with contiguous gradients (_ValueHead)
                    out = _ValueHead.apply(hidden, weight)
                else:  # [K, 1, H] @ [K, H, N]: a faster forward than the GEMV
                    out = torch.bmm(weight.transpose(1, 2), hidden.transpose(1, 2))
                    out = out.transpose(1, 2)
                hidden = out.to(bias.dtype).add_(bias)
        return hidden.view(k, *batch, 1)

    def member(self, index: int) -> nn.Sequential:
        """A copy of network ``index`` as an ``nn.Sequential`` on ``cat(observation, action)``."""
        if not 0 <= index < self.num_nets:
            raise ValueError(f"index must be in [0, {self.num_nets}), got {index}")
        layers: list[nn.Module] = []
        act_cls = nn.ReLU if self.activation == "relu" else nn.Tanh
        first = nn.Linear(self.observation_dim + self.action_dim, self.hidden_sizes[0])
        with torch.no_grad():
            weights = self.input_layer
            first.weight.copy_(
                torch.cat(
                    [weights["observation_weight"][index], weights["action_weight"][index]], 0
                ).T
            )
            first.bias.copy_(weights["bias"][index, 0])
        layers += [first, act_cls()]
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            lin = nn.Linear(weight.shape[1], weight.shape[2])
            with torch.no_grad():
                lin.weight.copy_(weight[index].T)
                lin.bias.copy_(bias[index, 0])
            layers.append(lin)
            if i < len(self.weights) - 1:
                layers.append(act_cls())
        return nn.Sequential(*layers)


COST_ENSEMBLE_REDUCTIONS = ("min", "mean", "max")  # how BCQL/BEARL reduce a cost ensemble


def check_cost_ensemble(cost_ensemble: str) -> str:
    """``cost_ensemble`` if it is one of :data:`COST_ENSEMBLE_REDUCTIONS`, else ``ValueError``."""
    if cost_ensemble not in COST_ENSEMBLE_REDUCTIONS:
        raise ValueError(
            f"cost_ensemble must be one of {COST_ENSEMBLE_REDUCTIONS}, got {cost_ensemble!r}"
        )
    return cost_ensemble


def reduce_ensemble(values: Tensor, reduction: str) -> Tensor:
    """``[K, ...]`` ensemble values -> their ``min`` / ``mean`` / ``max`` over ``K``.

    Examples:
        >>> import torch
        >>> v = torch.tensor([[1.0], [3.0]])
        >>> [reduce_ensemble(v, r).item() for r in ("min", "mean", "max")]
        [1.0, 2.0, 3.0]
    """
    if reduction == "mean":
        return values.mean(0)
    return values.amax(0) if reduction == "max" else values.amin(0)
