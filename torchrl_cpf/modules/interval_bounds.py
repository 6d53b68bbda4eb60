r"""Interval bound propagation (IBP) through the library's MLP building blocks, in float64,
with the networks' own floating-point rounding included.

A box ``lower <= x <= upper`` is pushed through a layer ``y = W x + b`` as centre and radius,
``c' = W c + b``, ``r' = |W| r``, and through an elementwise non-decreasing activation
endpoint-wise: the result contains ``y`` for every real ``x`` in the box. These bounds let the
filter prove that a whole block of candidate actions is predicted unsafe without evaluating it
(:mod:`~torchrl_cpf.modules.interval_safe_set`), so they must contain what the *float32* network
computes, not only the exact function: a float32 dot product of length ``k`` plus a bias differs
from the exact one by at most ``gamma_{k+1} (|W| |x| + |b|)`` whatever the summation order
(``gamma_n = n u / (1 - n u)``, ``u`` the unit roundoff; Higham, *Accuracy and Stability of
Numerical Algorithms*, Sec. 3.1), so every layer's box is widened by that, with ``|x|`` bounded by
the input box; elementwise functions (tanh, sigmoid, ...) are widened by
:data:`ELEMENTWISE_ULPS` units in the last place. ``u`` follows the parameters' dtype and, for
float32 matrix products, ``torch.get_float32_matmul_precision()`` (TF32 or bfloat16 products
when it is not ``"highest"``); float64's own rounding is added on top. Then the box holds the
network's float32 output for every float32 input in the input box, and a bound that clears the
decision threshold decides the float32 comparison.

Examples:
    >>> import torch
    >>> from torchrl_cpf.modules.interval_bounds import linear_bounds
    >>> layer = torch.nn.Linear(2, 3)
    >>> low, high = torch.tensor([[-1.0, 0.0]]), torch.tensor([[1.0, 0.5]])
    >>> lo, hi = linear_bounds(low, high, layer.weight, layer.bias)
    >>> x = low + torch.rand(1000, 2) * (high - low)
    >>> y = layer(x).double()
    >>> bool(((y >= lo) & (y <= hi)).all())
    True
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = [
    "ELEMENTWISE_ULPS",
    "elementwise_error",
    "gamma",
    "linear_bounds",
    "magnitude",
    "monotone_bounds",
    "rounding_error",
    "split_linear_bounds",
    "split_linear_error",
    "unit_roundoff",
    "widen",
]

F64 = torch.float64
#: Units in the last place allowed for one elementwise float32 function (torch's tanh, exp,
#: sigmoid, ... are within a few ulps; this is a generous margin).
ELEMENTWISE_ULPS = 8
# float32 matrix products at a reduced matmul precision: TF32 (10-bit mantissa), bfloat16.
_MATMUL_ROUNDOFF = {"high": 2.0**-11, "medium": 2.0**-8}


def unit_roundoff(dtype: torch.dtype, matmul: bool = False) -> float:
    """The unit roundoff of arithmetic in ``dtype`` (of a float32 matrix product under the
    current ``torch.get_float32_matmul_precision()`` if ``matmul``), plus float64's own.

    Examples:
        >>> unit_roundoff(torch.float32) == 2.0**-24 + 2.0**-52
        True
    """
    u = torch.finfo(dtype).eps / 2
    if matmul and dtype == torch.float32:
        u = max(u, _MATMUL_ROUNDOFF.get(torch.get_float32_matmul_precision(), u))
    return u + torch.finfo(F64).eps


def gamma(n: int, u: float) -> float:
    """``gamma_n = n u / (1 - n u)`` (``inf`` once ``n u >= 1``).

    Examples:
        >>> gamma(2, 0.25)
        1.0
    """
    nu = n * u
    return nu / (1.0 - nu) if nu < 1.0 else math.inf


def widen(
    lower: torch.Tensor, upper: torch.Tensor, error: torch.Tensor | float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The box ``[lower - error, upper + error]``; an infinite or NaN error makes it the whole
    line (sound, and it decides nothing).

    Examples:
        >>> widen(torch.tensor([0.0]), torch.tensor([1.0]), torch.tensor([0.5]))
        (tensor([-0.5000]), tensor([1.5000]))
    """
    error = torch.as_tensor(error, dtype=lower.dtype, device=lower.device)
    error = error.nan_to_num(nan=math.inf, posinf=math.inf, neginf=math.inf)  # NaN, -inf: inf
    return lower - error, upper + error


def magnitude(lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """``max(|lower|, |upper|)``: the largest absolute value in the box.

    Examples:
        >>> magnitude(torch.tensor([-2.0]), torch.tensor([1.0]))
        tensor([2.])
    """
    return torch.maximum(lower.abs(), upper.abs())


def elementwise_error(
    lower: torch.Tensor, upper: torch.Tensor, dtype: torch.dtype, ulps: int = ELEMENTWISE_ULPS
) -> torch.Tensor:
    """Rounding error bound of an elementwise function computed in ``dtype`` whose result lies
    in ``[lower, upper]``: ``ulps`` units in the last place (``2 ulps u |y|``, plus ``ulps``
    smallest normals for results near zero).

    Examples:
        >>> e = elementwise_error(torch.tensor([0.5]), torch.tensor([1.0]), torch.float32)
        >>> bool(e > 0) and bool(e < 1e-5)
        True
    """
    info = torch.finfo(dtype)
    return 2 * ulps * unit_roundoff(dtype) * magnitude(lower, upper) + ulps * info.tiny


def rounding_error(size: torch.Tensor, g: float, terms: int, dtype: torch.dtype) -> torch.Tensor:
    """Error bound of a sum of ``terms`` products computed in ``dtype`` whose absolute values
    add up to at most ``size``: ``g size`` (``g = gamma_terms``) plus one subnormal spacing per
    term (products that underflow have an absolute, not a relative, error), and infinite where
    the computation may overflow (``size (1 + g)`` reaching the largest finite value).

    Examples:
        >>> e = rounding_error(torch.tensor([1.0, 4e38], dtype=torch.float64), 1e-6, 3, torch.float32)
        >>> bool(e[0] >= 1e-6), bool(torch.isinf(e[1]))
        (True, True)
    """
    info = torch.finfo(dtype)
    error = g * size + terms * info.smallest_normal * info.eps
    return torch.where(size * (1.0 + g) >= info.max, torch.full_like(error, math.inf), error)


def linear_bounds(
    lower: torch.Tensor,
    upper: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
    *,
    rounding: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds of ``x W^T + b`` over the box ``[lower, upper]`` (float64); with ``rounding``,
    widened to hold the layer computed in ``weight``'s dtype for every ``x`` in the box."""
    lower, upper = lower.to(F64), upper.to(F64)
    weight64 = weight.to(F64)
    bias64 = None if bias is None else bias.to(F64)
    centre = F.linear((lower + upper) / 2, weight64, bias64)
    radius = F.linear((upper - lower) / 2, weight64.abs())
    low, high = centre - radius, centre + radius
    if not rounding:
        return low, high
    terms = weight.shape[-1] + 1
    g = gamma(terms, unit_roundoff(weight.dtype, matmul=True))
    size = F.linear(magnitude(lower, upper), weight64.abs(),
                    None if bias64 is None else bias64.abs())
    return widen(low, high, rounding_error(size, g, terms, weight.dtype))


def split_linear_error(
    layer: torch.nn.Module,
    fixed: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
    *,
    fixed_radius: torch.Tensor | None = None,
    rounding: bool = True,
    u: float | None = None,
) -> torch.Tensor:
    """How far what a two-input
    :class:`~torchrl_cpf.modules.split_input_linear.SplitInputLinear` computes can be from the
    exact ``W_0 s + W_1 x + b`` at ``s = fixed``, for ``x`` in ``[lower, upper]`` (float64):
    ``|W_0| r`` when the layer sees ``s`` only within ``r = fixed_radius``, plus, with
    ``rounding``, its rounding in its weights' dtype (any order of the two products and the
    sum: ``gamma_{d_0 + d_1 + 2}``; ``u``: the products' unit roundoff, by default
    ``unit_roundoff(dtype, matmul=True)`` of the weights' dtype)."""
    weight_fixed, weight_box = layer.weights
    fixed = fixed.to(F64)
    abs_w0 = weight_fixed.to(F64).abs()
    error = torch.zeros((), dtype=F64, device=fixed.device)
    fixed_magnitude = fixed.abs()
    if fixed_radius is not None:
        error = F.linear(fixed_radius.to(F64), abs_w0)
        fixed_magnitude = fixed_magnitude + fixed_radius.to(F64)
    if not rounding:
        return error
    k = weight_fixed.shape[-1] + weight_box.shape[-1] + 2
    g = gamma(k, unit_roundoff(weight_box.dtype, matmul=True) if u is None else u)
    size = F.linear(fixed_magnitude, abs_w0, layer.bias.to(F64).abs()) + F.linear(
        magnitude(lower.to(F64), upper.to(F64)), weight_box.to(F64).abs()
    )
    return error + rounding_error(size, g, k, weight_box.dtype)


def split_linear_bounds(
    layer: torch.nn.Module,
    fixed: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
    *,
    fixed_radius: torch.Tensor | None = None,
    rounding: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds of a two-input :class:`~torchrl_cpf.modules.split_input_linear.SplitInputLinear`
    ``W_0 s + W_1 x + b`` with ``s`` fixed (``[..., 1, d_0]`` or broadcastable; within
    ``fixed_radius`` of ``fixed`` if given) and ``x`` in ``[lower, upper]``; with ``rounding``,
    widened for the layer computed in its weights' dtype (:func:`split_linear_error`)."""
    weight_fixed, weight_box = layer.weights
    state = F.linear(fixed.to(F64), weight_fixed.to(F64), layer.bias.to(F64))
    low, high = linear_bounds(lower, upper, weight_box, rounding=False)
    low, high = low + state, high + state
    if fixed_radius is None and not rounding:
        return low, high
    return widen(low, high, split_linear_error(layer, fixed, lower, upper,
                                               fixed_radius=fixed_radius, rounding=rounding))


def monotone_bounds(
    activation,  # noqa: ANN001
    lower: torch.Tensor,
    upper: torch.Tensor,
    dtype: torch.dtype | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds through an elementwise non-decreasing function (ReLU, tanh, clamp, ...); with
    ``dtype``, widened by :func:`elementwise_error` for the function computed in it."""
    low, high = activation(lower), activation(upper)
    if dtype is None:
        return low, high
    return widen(low, high, elementwise_error(low, high, dtype))
