"""The estimator's interval bounds of ``d`` in one native call (``cpf_margin_bounds``).

:meth:`~torchrl_cpf.modules.safety_margin_estimator.SafetyMarginEstimator.unsafe_logit_bounds`
bounds its trunk over action boxes by linear relaxation in the native kernel, then maps the
bounds through the residual (the bounded change ``r tanh(f / r)`` and the state's own margins)
and the max over heads, widening each step by the float32 network's rounding. For the few
boxes of an infeasibility proof those thirty-odd small PyTorch operations cost more than the
kernel. :func:`native_margin_bounds` makes the same computation after the trunk in C, in the
same float64 order, so the bounds are the method's own (up to the last bit of tanh: libm's
against torch's).

Examples:
    >>> import torch
    >>> from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
    >>> est = SafetyMarginEstimator(3, 2, [0, 1], hidden_sizes=[8])
    >>> obs, lo = torch.zeros(1, 3), -torch.ones(1, 4, 2)
    >>> lower, upper = est.unsafe_logit_bounds(obs, lo, lo + 0.5)
    >>> d = est.unsafe_logit_for_candidates(obs, lo[:, :1] + 0.5 * torch.rand(1, 100, 2))
    >>> bool(((d >= lower[:, :1]) & (d <= upper[:, :1])).all())
    True
"""
from __future__ import annotations

import ctypes
import math

import torch
from torch import nn

from torchrl_cpf.modules.interval_bounds import ELEMENTWISE_ULPS, unit_roundoff
from torchrl_cpf.modules.native_first_round import native_threads
from torchrl_cpf.modules.linear_relaxation_bounds import (_F32_MAX, _F32_TINY, _F32_TINY_EPS,
                                                          _network_struct, _split_mlp_plan)

__all__ = ["native_margin_bounds"]

F64 = torch.float64


def native_margin_bounds(
    first_layer: nn.Module, trunk: nn.Sequential, fixed: torch.Tensor, fixed_radius: torch.Tensor,
    lower: torch.Tensor, upper: torch.Tensor, parameters: list[dict], u_matmul: float,
    current: torch.Tensor | None, max_change: float,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Float64 bounds ``[R, m]`` of ``max_h (bc(f_h) + current_h)`` (``bc``: the bounded
    change ``r tanh(f / r)`` with ``r = max_change``, the identity where it is inf; without
    ``current``, ``max_h f_h``) over the boxes ``[lower, upper]`` ``[R, m, A]``, ``f`` the
    trunk of ``first_layer(fixed, a)`` at the normalised states ``fixed [R, 1, d_0]`` within
    ``fixed_radius``, with the float32 estimator's rounding at every step as
    :meth:`SafetyMarginEstimator.unchecked_unsafe_logit_bounds` adds it (``current [R, H]``:
    the states' own margins; ``parameters``: the layers' float64 copies). ``None`` where the
    native kernel does not apply (the method then computes them)."""
    prepared = _split_mlp_plan(first_layer, trunk, fixed, lower, upper, fixed_radius,
                               parameters)
    if prepared is None:
        return None
    library, (R, m, A), ops, plan = prepared
    d0 = fixed.shape[-1]
    heads = next((w for w in reversed(ops) if w), plan[0])
    if current is not None and (current.shape != (R, heads) or current.dtype != F64):
        return None
    bounded = not math.isinf(max_change)
    if current is not None and bounded and not max_change > 0:
        return None
    # named, so that they live through the call
    struct = _network_struct(first_layer, plan)
    fixed64, radius64 = fixed.to(F64).contiguous(), fixed_radius.to(F64).contiguous()
    lower64, upper64 = lower.to(F64).contiguous(), upper.to(F64).contiguous()
    current64 = None if current is None else current.contiguous()
    low = torch.empty(R, m, dtype=F64)
    high = torch.empty_like(low)
    status = library.cpf_margin_bounds(
        R, m, d0, A, fixed64.data_ptr(), radius64.data_ptr(), lower64.data_ptr(),
        upper64.data_ptr(), ctypes.addressof(struct), heads, u_matmul,
        _F32_TINY_EPS, _F32_MAX, None if current64 is None else current64.data_ptr(),
        max_change if bounded else 0.0, unit_roundoff(torch.float32), ELEMENTWISE_ULPS, _F32_TINY,
        native_threads(), low.data_ptr(), high.data_ptr())
    if status != 0:
        raise MemoryError("the native margin bounds could not allocate their buffers")
    return low, high
