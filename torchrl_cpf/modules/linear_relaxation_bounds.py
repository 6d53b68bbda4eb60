r"""Bounds of a ReLU MLP over an input box by linear relaxation, far tighter than intervals.

Interval bound propagation (:mod:`~torchrl_cpf.modules.interval_bounds`) forgets at every layer
that all neurons depend on the same few inputs, so its bound over a box grows with the weights'
absolute row sums, not with how much the function changes: on the trained PointGoal1 estimator
the IBP width over a 4 x 4 block of BEAR's grid is about 25x the true range of ``d`` there, and
over the whole grid about 20x, so interval pruning decided almost no block and the filter
evaluated the whole 10,201-candidate grid in every state where few candidates were safe.

Here every neuron instead carries two affine functions of the box coordinates ``t in [-1, 1]^A``
(``a = mid + rad * t``) that bound it from below and above for every ``a`` in the box (a
forward, symbolic-interval form of the CROWN relaxation; Zhang et al., *Efficient Neural Network
Robustness Certification with General Activation Functions*, NeurIPS 2018; Wang et al.,
*Formal Security Analysis of Neural Networks using Symbolic Intervals*, USENIX Security 2018):

* the first layer ``W_s s + W_a a + b`` is affine in ``a``: both functions are exact;
* a linear layer ``y = W x + b`` maps them as ``L' = W^+ L + W^- U + b``,
  ``U' = W^+ U + W^- L + b``, computed as ``W C -/+ |W| R + b`` with ``C = (L + U) / 2``,
  ``R = (U - L) / 2`` (the same forms, half the products);
* ReLU, with the neuron's pre-activation known to lie in ``[l, u]``: exact where ``l >= 0``
  (identity) or ``u <= 0`` (zero); otherwise ``relu(z) <= u (z - l) / (u - l)`` (the chord)
  and ``relu(z) >= lambda z`` with ``lambda = 1`` if ``u >= -l`` else 0 (both valid on
  ``[l, u]``; substituting ``U`` in the first and ``L`` in the second keeps them bounds because
  both slopes are non-negative).

``[l, u]`` at each layer is the tighter of the two affine functions' extremes over the box
(``c -/+ sum_k |w_k|``) and plain interval propagation, both sound for the exact network. In a
small box almost every neuron is stable and the bounds approach the function's true range.

Rounding. Those bounds hold for the network computed in exact arithmetic; the filter compares
what the float32 network computes. With ``e_k`` a bound on ``|z_fl - z_exact|`` at layer ``k``,
a float32 layer adds at most ``gamma_{n+1} (|W| |x_fl| + |b|)`` (Higham, Sec. 3.1) and the
inputs' error passes through as ``|W| e_k`` (ReLU is exact and 1-Lipschitz), so
``e_{k+1} = |W| e_k + gamma_{n+1} (|W| |x_fl| + |b|)`` with ``|x_fl|`` bounded by the layer's
box widened by ``e_k``; the result is widened by the last ``e``. The first layer's error is the
one of :func:`~torchrl_cpf.modules.interval_bounds.split_linear_bounds` (the normalised state
is given within ``fixed_radius`` of its exact value). The float64 arithmetic of the bounds
themselves is covered as in :mod:`~torchrl_cpf.modules.interval_bounds`: the unit roundoff there
includes float64's own, and every float64 sum here is bounded by the same magnitudes.

Examples:
    >>> import torch
    >>> from torchrl_cpf.modules.linear_relaxation_bounds import split_mlp_bounds
    >>> from torchrl_cpf.modules.split_input_linear import SplitInputLinear
    >>> _ = torch.manual_seed(0)
    >>> first = SplitInputLinear((3, 2), 16)
    >>> trunk = torch.nn.Sequential(torch.nn.ReLU(), torch.nn.Linear(16, 1))
    >>> s = torch.randn(1, 1, 3)
    >>> low, high = torch.zeros(1, 1, 2), torch.full((1, 1, 2), 0.1)
    >>> lo, hi = split_mlp_bounds(first, trunk, s.double(), low, high)
    >>> a = low + torch.rand(1, 500, 2) * (high - low)
    >>> y = trunk(first(s, a)).double()
    >>> bool(((y >= lo) & (y <= hi)).all())
    True
"""
from __future__ import annotations

import ctypes
import weakref

import torch
import torch.nn.functional as F
from torch import nn

from torchrl_cpf.modules.interval_bounds import (ELEMENTWISE_ULPS, gamma, magnitude, rounding_error,
                                                 split_linear_error, unit_roundoff, widen)

__all__ = ["float64_parameters", "native_interval_mlp_bounds", "split_mlp_bounds",
           "supports_linear_relaxation"]

F64 = torch.float64
_F32 = torch.finfo(torch.float32)
_F32_U, _F32_TINY, _F32_MAX = unit_roundoff(torch.float32), _F32.tiny, _F32.max
_F32_TINY_EPS = _F32.smallest_normal * _F32.eps


def supports_linear_relaxation(first_layer: nn.Module, trunk: nn.Sequential) -> bool:
    """Whether :func:`split_mlp_bounds` applies: a two-input first layer computed in its
    parameters' dtype, then only ``nn.Linear`` and ``nn.ReLU`` layers.

    Examples:
        >>> from torchrl_cpf.modules.split_input_linear import SplitInputLinear
        >>> first = SplitInputLinear((3, 2), 4)
        >>> supports_linear_relaxation(first, nn.Sequential(nn.ReLU(), nn.Linear(4, 1)))
        True
        >>> supports_linear_relaxation(first, nn.Sequential(nn.Tanh(), nn.Linear(4, 1)))
        False
    """
    weights = getattr(first_layer, "weights", None)
    return (
        weights is not None
        and len(weights) == 2
        and getattr(first_layer, "bias", None) is not None
        and getattr(first_layer, "matmul_dtype", None) is None
        and all(isinstance(m, (nn.Linear, nn.ReLU)) for m in trunk)
    )


_FLOAT64_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _read_tensors(layer: nn.Module) -> list[torch.Tensor]:
    """The tensors the bounds read from a layer (weights, then bias)."""
    if isinstance(layer, nn.Linear):  # (hasattr on a module raises inside: microseconds)
        weights = [layer.weight]
    else:
        weights = list(layer.weights) if hasattr(layer, "weights") else [layer.weight]
    bias = layer.bias
    return [w.detach() for w in weights] + ([] if bias is None else [bias.detach()])


def float64_parameters(first_layer: nn.Module, trunk: nn.Sequential) -> list[dict]:
    """The float64 weights :func:`split_mlp_bounds` reads, one dict per layer with weights
    (the first layer, then the trunk's ``nn.Linear`` layers), cached while the layers' tensors
    are unchanged: pass them as ``parameters=`` to bound without the cache's checks (e.g. inside
    ``torch.compile``).

    Examples:
        >>> from torchrl_cpf.modules.split_input_linear import SplitInputLinear
        >>> first = SplitInputLinear((3, 2), 4)
        >>> trunk = nn.Sequential(nn.ReLU(), nn.Linear(4, 1))
        >>> [sorted(p) for p in float64_parameters(first, trunk)]
        [['bias', 'w0', 'w1'], ['abs', 'abs_bias', 'bias', 'w']]
    """
    return [_float64_parameters(first_layer)] + [
        _float64_parameters(layer) for layer in trunk if isinstance(layer, nn.Linear)
    ]


_MEMCMP: object = None  # the C library's memcmp through ctypes; False where there is none


def _memcmp() -> object:
    global _MEMCMP
    if _MEMCMP is None:
        try:
            function = ctypes.CDLL(None).memcmp
            function.argtypes = (ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t)
            function.restype = ctypes.c_int
            _MEMCMP = function
        except (AttributeError, OSError, TypeError):  # no C library to look it up in
            _MEMCMP = False
    return _MEMCMP


def _unchanged(old: torch.Tensor, new: torch.Tensor, compare_bytes: bool = True) -> bool:
    """``new`` holds what the cache's copy ``old`` holds: the same dtype, device and shape, and
    the same bytes (``memcmp``, where both are plain dense CPU tensors whose memory holds their
    values: about 8x faster here than ``torch.equal``, which is the fallback). Equal bytes
    make the same float64 copy; a change of only ``-0.0`` to ``0.0`` or of a NaN's payload
    makes the copy again, which is sound either way. ``compare_bytes=False``: ``torch.equal``
    only (under ``torch.compile``)."""
    if not (old.dtype == new.dtype and old.device == new.device and old.shape == new.shape):
        return False
    memcmp = _MEMCMP if _MEMCMP is not None else _memcmp()
    # plain tensors only: a subclass (a fake or wrapper tensor) or a zero tensor may report a
    # null data pointer without raising
    if (memcmp and compare_bytes and type(new) is torch.Tensor and type(old) is torch.Tensor
            and new.is_cpu and new.is_contiguous() and old.is_contiguous()
            and not (new.is_neg() or new.is_conj() or old.is_neg() or old.is_conj()
                     or new._is_zerotensor() or old._is_zerotensor())):
        size = new.numel() * new.element_size()
        if size == 0:
            return True
        try:  # a functorch wrapper or a tensor without storage has no data pointer
            first, second = old.data_ptr(), new.data_ptr()
        except RuntimeError:
            return torch.equal(old, new)
        if first and second:
            return memcmp(first, second, size) == 0
    return torch.equal(old, new)


def _float64_parameters(layer: nn.Module) -> dict[str, torch.Tensor]:
    """float64 copies of a layer's weights (``w0``, ``w1`` for the split first layer; ``w``
    and ``|w|`` for a linear one) and bias, cached while
    the layer's tensors hold what the cached copies hold (their bytes compared at every call,
    so any change, in place or not, with or without autograd, is seen)."""
    tensors = _read_tensors(layer)
    cached = _FLOAT64_CACHE.get(layer)
    compare_bytes = not torch.compiler.is_compiling()
    if cached is not None and len(cached[0]) == len(tensors) and all(
        _unchanged(old, new, compare_bytes) for old, new in zip(cached[0], tensors)
    ):
        return cached[1]
    bias = None if layer.bias is None else layer.bias.detach().to(F64)
    if isinstance(layer, nn.Linear):
        w = layer.weight.detach().to(F64)
        values = {"w": w, "abs": w.abs(), "bias": bias,
                  "abs_bias": None if bias is None else bias.abs()}
    else:
        w0, w1 = (w.detach().to(F64) for w in layer.weights)
        values = {"w0": w0, "w1": w1, "bias": bias}
    _FLOAT64_CACHE[layer] = ([t.clone() for t in tensors], values)
    return values


# The native kernel's transposed copies ([in, out], contiguous) of a layer's float64
# parameters, with the parameter dict they were made from (made again for another dict).
_NATIVE_WEIGHTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _transposed(layer: nn.Module, values: dict) -> dict[str, torch.Tensor | None]:
    entry = _NATIVE_WEIGHTS.get(layer)
    if entry is not None and entry[0] is values:
        return entry[1]
    if "w" in values:
        bias = values["bias"]
        t = {"wt": values["w"].t().contiguous(), "abs_wt": values["abs"].t().contiguous(),
             "bias": None if bias is None else bias.contiguous(),
             "abs_bias": None if bias is None else values["abs_bias"].contiguous()}
    else:
        w0, w1, bias = values["w0"], values["w1"], values["bias"]
        t = {"w0t": w0.t().contiguous(), "abs_w0t": w0.abs().t().contiguous(),
             "w1t": w1.t().contiguous(), "abs_w1t": w1.abs().t().contiguous(),
             "b0": bias.contiguous(), "abs_b0": bias.abs().contiguous()}
    _NATIVE_WEIGHTS[layer] = (values, t)
    return t


# A network's prepared kernel arguments (weight pointers, widths), per first layer, with the
# parameter dicts and layer structure they were made from.
_NATIVE_PLANS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _native_plan(first_layer: nn.Module, linears: list[nn.Linear], parameters: list[dict],
                 ops: tuple[int, ...]) -> tuple | None:
    """``(n0, A, d0, first-layer pointers, ops array, column arrays, finite, tensors kept
    alive)`` for the kernel (``finite``: every weight is finite, so its products may skip zero
    inputs), cached while the parameter dicts are the same objects; ``None`` where the
    weights' shapes do not chain as ``ops`` says (the kernel would read past them)."""
    entry = _NATIVE_PLANS.get(first_layer)
    if (entry is not None and entry[1] == ops and len(entry[0]) == len(parameters)
            and all(a is b for a, b in zip(entry[0], parameters))):
        return entry[2]
    first = _transposed(first_layer, parameters[0])
    layers = [_transposed(layer, p) for layer, p in zip(linears, parameters[1:])]
    # the kernel walks the weights' own shapes (``ops`` comes from them, not from attributes
    # such as out_features, stale after a weight is replaced by one of another shape): a
    # chain that does not fit is left to PyTorch, which raises or computes as the layers do
    n0 = first["b0"].shape[0]
    widths, previous = [], n0
    for t in layers:
        n_in, n_out = t["wt"].shape
        if n_in != previous or n_out == 0 or (t["bias"] is not None
                                              and t["bias"].shape != (n_out,)):
            return None
        widths.append(n_out)
        previous = n_out
    if (first["w0t"].shape[1] != n0 or first["w1t"].shape[1] != n0 or n0 == 0
            or first["b0"].ndim != 1):
        return None
    if [w for w in ops if w] != widths:  # a layer without outputs reads as a ReLU in ops
        return None
    pointers = ctypes.c_void_p * max(len(layers), 1)
    columns = tuple(pointers(*[None if t[key] is None else t[key].data_ptr() for t in layers])
                    for key in ("wt", "abs_wt", "bias", "abs_bias"))
    first_pointers = tuple(first[key].data_ptr() for key in
                           ("w0t", "abs_w0t", "w1t", "abs_w1t", "b0", "abs_b0"))
    finite = all(bool(torch.isfinite(t).all()) for t in
                 [first["w0t"], first["w1t"]] + [t["wt"] for t in layers])
    plan = (n0, first["w1t"].shape[0], first["w0t"].shape[0], first_pointers,
            (ctypes.c_int64 * len(ops))(*ops), columns, int(finite), (first, layers))
    _NATIVE_PLANS[first_layer] = (tuple(parameters), ops, plan)
    return plan


def _native_network(first_layer: nn.Module, linears: list[nn.Linear], parameters: list[dict],
                    ops: tuple[int, ...], d0: int, A: int) -> tuple | None:
    """:func:`_native_plan` for float32 layers whose first layer takes inputs of widths
    ``(d0, A)``, else ``None``."""
    if any(w.dtype != torch.float32 for w in first_layer.weights) or any(
            layer.weight.dtype != torch.float32 for layer in linears):
        return None
    plan = _native_plan(first_layer, linears, parameters, ops)
    if plan is None or plan[2] != d0 or plan[1] != A:
        return None
    return plan


def _native_box_inputs(fixed: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
                       fixed_radius: torch.Tensor | None = None,
                       ) -> tuple[ctypes.CDLL | None, tuple[int, int, int]]:
    """The native library and the boxes' ``(R, m, A)`` where the kernels take these inputs
    (``fixed [R, 1, d_0]``, boxes ``[R, m, A]``, ``fixed_radius`` shaped as ``fixed``, all
    on the CPU, not under ``torch.compile``), else ``(None, ...)``."""
    from torchrl_cpf.modules.native_first_round import native_library

    shape = tuple(lower.shape) if lower.ndim == 3 else (0, 0, 0)
    R, m, _ = shape
    on_cpu = all(t.device.type == "cpu" for t in (fixed, lower, upper, fixed_radius)
                 if t is not None)
    if (torch.compiler.is_compiling() or R == 0 or m == 0 or upper.shape != lower.shape
            or fixed.ndim != 3 or fixed.shape[:2] != (R, 1) or not on_cpu
            or (fixed_radius is not None and fixed_radius.shape != fixed.shape)):
        return None, shape
    return native_library(), shape


def _split_mlp_plan(first_layer: nn.Module, trunk: nn.Sequential, fixed: torch.Tensor,
                    lower: torch.Tensor, upper: torch.Tensor, fixed_radius: torch.Tensor | None,
                    parameters: list[dict]) -> tuple | None:
    """``(library, (R, m, A), ops, plan)`` for the split-MLP kernel on these inputs, or
    ``None`` where it does not apply (see :func:`_native_split_mlp_bounds`)."""
    library, shape = _native_box_inputs(fixed, lower, upper, fixed_radius)
    if library is None:
        return None
    linears = [layer for layer in trunk if isinstance(layer, nn.Linear)]
    if len(parameters) != len(linears) + 1:
        return None
    ops = tuple(0 if isinstance(layer, nn.ReLU) else layer.weight.shape[0] for layer in trunk)
    plan = _native_network(first_layer, linears, parameters, ops, fixed.shape[-1], shape[2])
    return None if plan is None else (library, shape, ops, plan)


def own_methods(module: nn.Module, base: type, names: tuple[str, ...]) -> bool:
    """Each of ``module``'s methods ``names`` is ``base``'s own: not a subclass's, not one
    set on the instance (the native calls that replace those methods' steps run only then)."""
    return all(getattr(type(module), name, None) is getattr(base, name)
               and name not in vars(module) for name in names)


class _NativeNetwork(ctypes.Structure):
    """``CpfNetwork`` of ``native/linear_relaxation_bounds.c``: a network's arguments to either
    bounds kernel, for the calls that run a kernel with the steps around it
    (``native_latent_action_boxes``, ``native_margin_bounds``)."""

    _fields_ = [("n0", ctypes.c_int64)] + [(name, ctypes.c_void_p) for name in (
        "w0t", "abs_w0t", "w1t", "abs_w1t", "b0", "abs_b0")] + [
        ("count", ctypes.c_int64), ("shape", ctypes.c_void_p), ("wt", ctypes.c_void_p),
        ("abs_wt", ctypes.c_void_p), ("bias", ctypes.c_void_p), ("abs_bias", ctypes.c_void_p),
        ("finite", ctypes.c_int64)]


# a plan's struct, per first layer, with the plan it was made from (made again for another)
_NETWORK_STRUCTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _network_struct(first_layer: nn.Module, plan: tuple) -> _NativeNetwork:
    """The :class:`_NativeNetwork` of a :func:`_native_plan` (which keeps its arrays and
    weights alive), cached with it."""
    entry = _NETWORK_STRUCTS.get(first_layer)
    if entry is not None and entry[0] is plan:
        return entry[1]
    n0, _, _, first, shape, columns, finite, _ = plan
    struct = _NativeNetwork(n0, *first, len(shape), ctypes.addressof(shape),
                            *(ctypes.addressof(c) for c in columns), finite)
    _NETWORK_STRUCTS[first_layer] = (plan, struct)
    return struct


def _native_split_mlp_bounds(
    first_layer: nn.Module, trunk: nn.Sequential, fixed: torch.Tensor, lower: torch.Tensor,
    upper: torch.Tensor, fixed_radius: torch.Tensor | None, rounding: bool,
    parameters: list[dict], u: float,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """:func:`split_mlp_bounds` by the native kernel (``native/linear_relaxation_bounds.c``),
    or ``None`` where it does not apply: no kernel, tensors off the CPU, other shapes than
    ``fixed [R, 1, d_0]`` with boxes ``[R, m, A]``, networks not in float32, or under
    ``torch.compile``."""
    prepared = _split_mlp_plan(first_layer, trunk, fixed, lower, upper, fixed_radius,
                               parameters)
    if prepared is None:
        return None
    library, (R, m, A), ops, plan = prepared
    d0 = fixed.shape[-1]
    n0, _, _, first, ops_array, columns, finite, _ = plan
    n_out = next((w for w in reversed(ops) if w), n0)
    fixed64 = fixed.to(F64).contiguous()
    radius64 = None if fixed_radius is None else fixed_radius.to(F64).contiguous()
    lower64, upper64 = lower.to(F64).contiguous(), upper.to(F64).contiguous()
    low = torch.empty(R, m, n_out, dtype=F64)
    high = torch.empty_like(low)
    status = library.cpf_split_mlp_bounds(
        R, m, d0, A, fixed64.data_ptr(), None if radius64 is None else radius64.data_ptr(),
        lower64.data_ptr(), upper64.data_ptr(), n0, *first, len(ops), ops_array, *columns,
        int(rounding), u, _F32_TINY_EPS, _F32_MAX, finite, low.data_ptr(), high.data_ptr())
    if status != 0:
        raise MemoryError("the native linear-relaxation bounds could not allocate their buffers")
    return low, high


def _concretise(forms: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Extremes over ``t in [-1, 1]^A`` of affine forms ``[..., A + 1, n]`` (last row: the
    constant): ``(min, max)`` ``[..., n]``."""
    spread = forms[..., :-1, :].abs().sum(-2)
    return forms[..., -1, :] - spread, forms[..., -1, :] + spread


@torch.no_grad()
def split_mlp_bounds(
    first_layer: nn.Module,
    trunk: nn.Sequential,
    fixed: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
    *,
    fixed_radius: torch.Tensor | None = None,
    rounding: bool = True,
    parameters: list[dict] | None = None,
    u: float | None = None,
    native: bool | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds ``[R, m, out]`` of ``trunk(first_layer(fixed, x))`` for every ``x`` in each box.

    Args:
        first_layer: a :class:`~torchrl_cpf.modules.split_input_linear.SplitInputLinear` with
            two inputs (the fixed one first).
        trunk: ``nn.Linear`` and ``nn.ReLU`` layers (:func:`supports_linear_relaxation`).
        fixed: the first input, ``[R, 1, d_0]`` (broadcast over the boxes).
        lower, upper: the boxes of the second input, ``[R, m, A]``.

    Keyword Args:
        fixed_radius: the network sees the fixed input within this radius of ``fixed``
            (e.g. the rounding of its float32 normalisation).
        rounding: widen by the float32 network's own rounding (module docstring).
        parameters: :func:`float64_parameters` of the layers (default: read through its cache).
        u: the float32 products' unit roundoff (default ``unit_roundoff(dtype, matmul=True)``
            under the current matmul precision). With both given the function makes no host
            synchronisation and reads no global state, so ``torch.compile`` captures it whole.
        native: compute the bounds in the native kernel (``native/linear_relaxation_bounds.c``:
            the same operations in one call, float64 sums in another order) where it applies
            (``None``, default: float32 networks on the CPU, ``fixed [R, 1, d_0]``, boxes
            ``[R, m, A]``, a native kernel built, not under ``torch.compile``); ``False``:
            PyTorch's operations; ``True``: the kernel or an error.

    Returns:
        ``(low, high)`` in float64: with ``rounding``, they hold the network's output in its
        parameters' dtype for every input in the box; without, the exact function's.
    """
    if not supports_linear_relaxation(first_layer, trunk):
        raise TypeError(
            "split_mlp_bounds needs a two-input SplitInputLinear then nn.Linear / nn.ReLU "
            f"layers only, got {first_layer} and {trunk}"
        )
    if u is None:
        u = unit_roundoff(first_layer.weights[1].dtype, matmul=True)
    if parameters is None:
        parameters = float64_parameters(first_layer, trunk)
    if native is not False:
        bounds = _native_split_mlp_bounds(first_layer, trunk, fixed, lower, upper, fixed_radius,
                                          rounding, parameters, u)
        if bounds is not None:
            return bounds
        if native:
            raise RuntimeError("split_mlp_bounds(native=True): the native kernel does not "
                               "apply here (see _native_split_mlp_bounds)")
    p, layer_parameters = parameters[0], iter(parameters[1:])
    lower, upper = lower.to(F64), upper.to(F64)
    mid, rad = (lower + upper) / 2, (upper - lower) / 2  # [R, m, A]
    fixed = fixed.to(F64)
    state = F.linear(fixed, p["w0"], p["bias"])  # [R, 1, n]
    # Affine forms in t: coefficient rows rad_k * W_a[:, k], then the constant row.
    coefficients = rad.unsqueeze(-1) * p["w1"].t()  # [R, m, A, n]
    constant = (state + F.linear(mid, p["w1"])).unsqueeze(-2)  # [R, m, 1, n]
    # Lower and upper forms stacked on a leading axis: [2, R, m, A + 1, n].
    forms = torch.cat([coefficients, constant], dim=-2).unsqueeze(0).expand(2, *constant.shape[:-2], -1, -1)
    low, high = _concretise(forms[0])  # exact extremes of an affine function
    error = None  # bound on |float output - exact output|, per neuron
    if rounding or fixed_radius is not None:
        error = split_linear_error(first_layer, fixed, lower, upper, fixed_radius=fixed_radius,
                                   rounding=rounding, u=u).expand_as(low)
    nonnegative = False  # whether the current values are ReLU outputs (float value >= 0)
    for layer in trunk:
        if isinstance(layer, nn.ReLU):
            on, off = low >= 0, high <= 0
            unstable = ~(on | off)
            on64 = on.to(F64)
            chord = torch.where(unstable, high / (high - low).clamp_min(1e-300), on64)
            lam = torch.where(unstable, (high >= -low).to(F64), on64)
            forms = forms * torch.stack([lam, chord]).unsqueeze(-2)
            forms[1, ..., -1, :] -= torch.where(unstable, chord * low, torch.zeros_like(low))
            if error is not None:
                # both the float32 and the exact output lie in [0, relu(high + e)]
                error = torch.minimum(error, (high + error).clamp_min(0))
            low, high = low.clamp_min(0), high.clamp_min(0)
            nonnegative = True
            continue
        q = next(layer_parameters)
        # L' = W+ L + W- U = W C - |W| R and U' = W+ U + W- L = W C + |W| R with C = (L + U) / 2,
        # R = (U - L) / 2 (an identity for any forms L, U): two products of one form's size
        # instead of two of the stacked pair.
        centre_form = F.linear((forms[0] + forms[1]) * 0.5, q["w"])
        radius_form = F.linear((forms[1] - forms[0]) * 0.5, q["abs"])
        forms = torch.stack([centre_form - radius_form, centre_form + radius_form])
        if q["bias"] is not None:
            forms[..., -1, :] += q["bias"]
        # Interval propagation of the previous box, intersected with the forms' extremes.
        centre = F.linear((low + high) / 2, q["w"], q["bias"])
        radius = F.linear((high - low) / 2, q["abs"])
        form_low, _ = _concretise(forms[0])
        _, form_high = _concretise(forms[1])
        if error is not None:
            carried = F.linear(error, q["abs"])  # the inputs' error, through |W|
            if rounding:
                # the float inputs lie in the box widened by their error
                value_magnitude = (high + error) if nonnegative else magnitude(low - error,
                                                                               high + error)
                k = layer.weight.shape[-1] + 1
                size = F.linear(value_magnitude, q["abs"], q["abs_bias"])
                carried = carried + rounding_error(size, gamma(k, u), k, layer.weight.dtype)
            error = carried
        low = torch.maximum(form_low, centre - radius)
        high = torch.minimum(form_high, centre + radius)
        nonnegative = False
    if error is None:
        return low, high
    return widen(low, high, error)


def native_interval_mlp_bounds(
    first_layer: nn.Module, layers: list[nn.Linear], fixed: torch.Tensor, lower: torch.Tensor,
    upper: torch.Tensor, *, relu_hidden: bool = False,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Interval bounds, float32 rounding included, of ``tanh(L_k(act(... act(first(fixed,
    x)))))`` over each box ``[lower, upper]`` (``act``: tanh, or ReLU with ``relu_hidden``)
    in the native kernel: the operations of
    :func:`~torchrl_cpf.modules.interval_bounds.split_linear_bounds`,
    :func:`~torchrl_cpf.modules.interval_bounds.linear_bounds` and
    :func:`~torchrl_cpf.modules.interval_bounds.monotone_bounds` (ulps of float32 per tanh)
    in one call (``BCQPerturbation.bounds``). ``None`` where the kernel does not apply (as
    :func:`split_mlp_bounds`' native path: float32 layers on the CPU, ``fixed [R, 1, d_0]``,
    boxes ``[R, m, A]``).

    Examples:
        >>> from torchrl_cpf.modules.split_input_linear import SplitInputLinear
        >>> from torchrl_cpf.modules.interval_bounds import (linear_bounds, monotone_bounds,
        ...                                                  split_linear_bounds)
        >>> _ = torch.manual_seed(0)
        >>> first, out = SplitInputLinear((3, 2), 8), nn.Linear(8, 2)
        >>> s, lo = torch.randn(1, 1, 3).double(), torch.zeros(1, 4, 2)
        >>> bounds = native_interval_mlp_bounds(first, [out], s, lo, lo + 0.1)
        >>> low, high = monotone_bounds(torch.tanh, *split_linear_bounds(first, s, lo, lo + 0.1),
        ...                             torch.float32)
        >>> low, high = monotone_bounds(torch.tanh, *linear_bounds(low, high, out.weight,
        ...                             out.bias), torch.float32)
        >>> bounds is None or all(torch.allclose(a, b, rtol=1e-12, atol=1e-15)
        ...                       for a, b in zip(bounds, (low, high)))
        True
    """
    library, (R, m, A) = _native_box_inputs(fixed, lower, upper)
    if library is None or not layers:
        return None
    weights = getattr(first_layer, "weights", None)
    if (weights is None or len(weights) != 2 or getattr(first_layer, "bias", None) is None
            or getattr(first_layer, "matmul_dtype", None) is not None):
        return None
    parameters = [_float64_parameters(first_layer)] + [_float64_parameters(layer)
                                                       for layer in layers]
    widths = tuple(layer.weight.shape[0] for layer in layers)
    d0 = fixed.shape[-1]
    plan = _native_network(first_layer, list(layers), parameters, widths, d0, A)
    if plan is None:
        return None
    n0, _, _, first, widths_array, columns, finite, _ = plan
    fixed64 = fixed.to(F64).contiguous()
    lower64, upper64 = lower.to(F64).contiguous(), upper.to(F64).contiguous()
    low = torch.empty(R, m, widths[-1], dtype=F64)
    high = torch.empty_like(low)
    status = library.cpf_interval_mlp_bounds(
        R, m, d0, A, fixed64.data_ptr(), lower64.data_ptr(), upper64.data_ptr(), n0, *first,
        len(layers), widths_array, *columns, int(relu_hidden),
        unit_roundoff(torch.float32, matmul=True), _F32_U, ELEMENTWISE_ULPS, _F32_TINY,
        _F32_TINY_EPS, _F32_MAX, finite, low.data_ptr(), high.data_ptr())
    if status != 0:
        raise MemoryError("the native interval bounds could not allocate their buffers")
    return low, high
