"""An MLP mapping observations to a diagonal Gaussian's ``loc`` and ``scale`` (pre-squash)."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from torchrl_cpf.modules.io_widths import check_input_width
from torchrl_cpf.modules.reduced_precision_linear import (
    check_matmul_dtype,
    reduced_precision_linear,
)
from torchrl_cpf.utils.argument_checks import (
    check_ordered_bounds,
    check_positive_int,
    check_positive_ints,
)


class GaussianPolicyNet(nn.Module):
    """``s -> (loc, scale)`` of the pre-squash Gaussian of a tanh-Gaussian policy.

    As OSRL's ``SquashedGaussianMLPActor``: ReLU hidden layers (``[256, 256]``), one linear
    head for ``loc`` and one for ``log_scale`` (fused into one matrix here), ``log_scale``
    clamped to ``log_std_bounds = (-20, 2)``.

    Args:
        observation_dim: D.
        action_dim: A.
        hidden_sizes: hidden widths.
        log_std_bounds: clamp of the log standard deviation.
        matmul_dtype: optional reduced precision (``torch.bfloat16``) of the matrix products;
            the (small) output is cast back to float32.

    Examples:
        >>> net = GaussianPolicyNet(observation_dim=3, action_dim=2, hidden_sizes=(8, 8))
        >>> loc, scale = net(torch.randn(5, 3))
        >>> loc.shape, bool((scale > 0).all())
        (torch.Size([5, 2]), True)
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        hidden_sizes: Sequence[int] = (256, 256),
        log_std_bounds: tuple[float, float] = (-20.0, 2.0),
        matmul_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        check_positive_int("observation_dim", observation_dim)
        check_positive_int("action_dim", action_dim)
        hidden_sizes = check_positive_ints("hidden_sizes", hidden_sizes)
        log_std_bounds = check_ordered_bounds("log_std_bounds", log_std_bounds)
        self.observation_dim = observation_dim
        self.action_dim = action_dim
        self.log_std_bounds = log_std_bounds
        self.matmul_dtype = check_matmul_dtype(matmul_dtype)
        sizes = (observation_dim, *hidden_sizes)
        self.hidden_layers = nn.ModuleList(
            [nn.Linear(sizes[i], sizes[i + 1]) for i in range(len(sizes) - 1)]
        )
        self.head = nn.Linear(hidden_sizes[-1], 2 * action_dim)

    def forward(self, observation: Tensor) -> tuple[Tensor, Tensor]:
        check_input_width(observation, self.observation_dim, "observation", "policy")
        h = observation
        for layer in self.hidden_layers:
            h = reduced_precision_linear(h, layer.weight, layer.bias, self.matmul_dtype)
            h = torch.relu_(h)
        head = self.head
        out = reduced_precision_linear(h, head.weight, head.bias, self.matmul_dtype)
        out = out.to(head.weight.dtype)
        loc, log_scale = out.split(self.action_dim, dim=-1)
        return loc, log_scale.clamp(*self.log_std_bounds).exp()
