r"""Interval bound propagation (IBP) through the library's MLP building blocks, in float64.

A box ``lower <= x <= upper`` is pushed through a layer ``y = W x + b`` as centre and radius,
``c' = W c + b``, ``r' = |W| r``, and through an elementwise non-decreasing activation
endpoint-wise: the result contains ``y`` for every ``x`` in the box. These bounds let the filter
prove that a whole block of candidate actions is predicted unsafe without evaluating it
(:mod:`~torchrl_cpf.modules.interval_safe_set`). Everything is computed in float64 so that the
bounds hold for the exact function; the float32 networks differ from it by rounding only.

Examples:
    >>> import torch
    >>> from torchrl_cpf.modules.interval_bounds import linear_bounds
    >>> layer = torch.nn.Linear(2, 3)
    >>> low, high = torch.tensor([[-1.0, 0.0]]), torch.tensor([[1.0, 0.5]])
    >>> lo, hi = linear_bounds(low, high, layer.weight, layer.bias)
    >>> x = low + torch.rand(1000, 2) * (high - low)
    >>> y = layer(x).double()
    >>> bool(((y >= lo - 1e-9) & (y <= hi + 1e-9)).all())
    True
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["linear_bounds", "split_linear_bounds", "monotone_bounds"]

F64 = torch.float64


def linear_bounds(
    lower: torch.Tensor,
    upper: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds of ``x W^T + b`` over the box ``[lower, upper]`` (float64)."""
    weight = weight.to(F64)
    centre = F.linear((lower.to(F64) + upper.to(F64)) / 2, weight, None if bias is None else bias.to(F64))
    radius = F.linear((upper.to(F64) - lower.to(F64)) / 2, weight.abs())
    return centre - radius, centre + radius


def split_linear_bounds(
    layer: torch.nn.Module,
    fixed: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds of a two-input :class:`~torchrl_cpf.modules.split_input_linear.SplitInputLinear`
    ``W_0 s + W_1 x + b`` with ``s`` fixed (``[..., 1, d_0]`` or broadcastable) and ``x`` in
    ``[lower, upper]``."""
    weight_fixed, weight_box = layer.weights
    state = F.linear(fixed.to(F64), weight_fixed.to(F64), layer.bias.to(F64))
    low, high = linear_bounds(lower, upper, weight_box)
    return low + state, high + state


def monotone_bounds(
    activation, lower: torch.Tensor, upper: torch.Tensor  # noqa: ANN001
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds through an elementwise non-decreasing function (ReLU, tanh, clamp, ...)."""
    return activation(lower), activation(upper)
