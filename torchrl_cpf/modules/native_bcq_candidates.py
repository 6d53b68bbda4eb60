"""BCQ's latent-grid candidate actions by the native kernel (``native/bcq_candidate_actions.c``).

:class:`~torchrl_cpf.modules.latent_grid_candidates.LatentGridCandidates` maps every latent
point through ``ConditionalVAE.decode`` and ``BCQPerturbation``; in PyTorch that is about 20
operations per call, each candidate's 400 x 400 decoder product included although most of
the decoder's first-layer units are off for a state. The kernel computes the same networks in
float32 in one call: each state's share of the two first layers once, the products in
increasing input order with the inputs that are zero in a whole block of 16 candidates left
out (exact where the weights are finite), and tanh in float32 within two ulps
(:func:`native_tanh`). A candidate's action then depends on its state and latent point only,
never on the other candidates of the call; against PyTorch's products, whose summation order
differs, it can differ in its last bits (the filter's infeasibility proofs bound the float32
networks in any summation order and tanh within ``ELEMENTWISE_ULPS``, so they hold it too).

Examples:
    >>> import torch
    >>> from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
    >>> from torchrl_cpf.modules.conditional_vae import DECODING_METHODS, ConditionalVAE
    >>> vae, xi = ConditionalVAE(3, 2, hidden_size=16), BCQPerturbation(3, 2, hidden_sizes=[8])
    >>> obs, z = torch.randn(2, 3), torch.rand(2, 5, 4) - 0.5
    >>> actions = native_candidate_actions(vae, xi, obs, z)
    >>> eager = xi(obs.unsqueeze(-2), vae.decode(obs.unsqueeze(-2), z))
    >>> actions is None or bool(torch.allclose(actions, eager, atol=1e-5))
    True
"""
from __future__ import annotations

import ctypes
from typing import Any

import torch
from torch import nn
from torch.nn.modules import module as torch_module
from torch.nn.utils import parametrize

from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
from torchrl_cpf.modules.conditional_vae import DECODING_METHODS, ConditionalVAE
from torchrl_cpf.modules.linear_relaxation_bounds import own_methods
from torchrl_cpf.modules.split_input_linear import SplitInputLinear

_F32 = torch.float32
_is_functorch_wrapped = torch._C._functorch.is_functorch_wrapped_tensor


def _float32_matmul(module: nn.Module) -> bool:
    """The module multiplies in float32 (no reduced-precision products)."""
    return getattr(module, "matmul_dtype", None) in (None, _F32)


def _member(module: nn.Module, name: str) -> Any:
    """``getattr(module, name)``, through the module's dicts of parameters, buffers and
    submodules where that is where Python's lookup ends (``nn.Module.__getattr__`` costs about
    a microsecond a call, and this module's checks read some fifty members a call)."""
    if _lookup_ends_in_dicts(module, name):
        own = module.__dict__
        for store in _STORES:
            members = own[store]
            if name in members:
                return members[name]
    return getattr(module, name)


_STORES = ("_parameters", "_buffers", "_modules")  # nn.Module.__getattr__'s order


def _lookup_ends_in_dicts(module: nn.Module, name: str) -> bool:
    """Python's lookup of ``module.name`` falls through to ``nn.Module.__getattr__`` (the
    dicts of parameters, buffers and submodules): the class looks attributes up as
    ``nn.Module`` does (no ``__getattr__`` or ``__getattribute__`` of its own, which could
    serve other tensors than the dicts hold), and neither the instance nor its class has the
    name itself."""
    cls = type(module)
    return (cls.__getattr__ is nn.Module.__getattr__
            and cls.__getattribute__ is object.__getattribute__
            and name not in module.__dict__ and not _class_has(cls, name))


def _class_has(cls: type, name: str) -> bool:
    """``hasattr(cls, name)`` by the dicts of its MRO (``hasattr`` raises inside where the
    name is missing, a microsecond a call)."""
    for klass in cls.__mro__:
        if name in klass.__dict__:
            return True
    return False


def _plain_tensor(t: Any) -> bool:
    """A dense CPU tensor whose memory holds its values: a ``torch.Tensor`` or
    ``nn.Parameter`` itself (a subclass such as a fake or wrapper tensor may report a null
    data pointer), not a functorch wrapper or a zero tensor, no lazy negation or conjugation
    bit."""
    return (type(t) in _PLAIN_TYPES and t.is_cpu and t.layout == torch.strided
            and not t.is_neg() and not t.is_conj() and not t._is_zerotensor()
            and not _is_functorch_wrapped(t))


_PLAIN_TYPES = (torch.Tensor, nn.Parameter)


def _dense_float32(t: Any, shape: tuple[int, ...]) -> bool:
    """``t`` is a plain contiguous float32 tensor of ``shape`` (the kernel reads it as such)."""
    return (_plain_tensor(t) and t.dtype == _F32 and t.shape == shape and t.is_contiguous())


def _linear_tensors(layer: Any, n_in: int) -> tuple[torch.Tensor, Any] | None:
    """``(weight [out, n_in], bias [out] or None)`` of an ``nn.Linear`` computed by its own
    forward, as the kernel reads them; ``None`` otherwise."""
    if not (isinstance(layer, nn.Linear) and type(layer).forward is nn.Linear.forward):
        return None
    weight, bias = _member(layer, "weight"), _member(layer, "bias")
    out = weight.shape[0] if isinstance(weight, torch.Tensor) and weight.ndim == 2 else 0
    if out > 0 and _dense_float32(weight, (out, n_in)) and (
            bias is None or _dense_float32(bias, (out,))):
        return weight, bias
    return None


def _split_tensors(layer: Any, widths: tuple[int, int]
                   ) -> tuple[torch.Tensor, torch.Tensor, Any] | None:
    """``(w0 [out, widths[0]], w1 [out, widths[1]], bias or None)`` of a float32
    ``SplitInputLinear`` computed by its own forward; ``None`` otherwise."""
    if not (isinstance(layer, SplitInputLinear) and type(layer).forward is SplitInputLinear.forward
            and _float32_matmul(layer)):
        return None
    listed = _member(layer, "weights")
    # ParameterList itself: the forward iterates it, through its __getitem__
    if type(listed) is not nn.ParameterList or len(listed) != 2 or not _plain_modules([listed]):
        return None
    weights = [_member(listed, str(i)) for i in range(2)]  # ParameterList's own items
    bias = _member(layer, "bias")
    out = weights[0].shape[0] if isinstance(weights[0], torch.Tensor) and weights[0].ndim == 2 else 0
    if out > 0 and all(_dense_float32(w, (out, f)) for w, f in zip(weights, widths)) and (
            bias is None or _dense_float32(bias, (out,))):
        return weights[0], weights[1], bias
    return None


def _pointer(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


_OWN_METHODS = ("forward", *DECODING_METHODS)


def _parametrized(module: nn.Module) -> bool:
    """``parametrize.is_parametrized(module)``, without its ``getattr`` (which raises inside
    ``nn.Module.__getattr__`` for a plain module: microseconds) where the module has no member
    of that name."""
    name = "parametrizations"
    if _lookup_ends_in_dicts(module, name) and not any(
            name in module.__dict__[store] for store in _STORES):
        return False  # its getattr would raise: no parametrizations
    return parametrize.is_parametrized(module)


def _plain_modules(modules: list[nn.Module]) -> bool:
    """No module of the chain computes otherwise than its class says: no forward hooks (its
    own or global), no instance attribute replacing a method, no parametrized weights (whose
    every read builds a new tensor)."""
    if (torch_module._global_forward_hooks or torch_module._global_forward_pre_hooks
            or torch_module._global_forward_hooks_always_called):
        return False
    for module in modules:
        if (module._forward_hooks or module._forward_pre_hooks
                or any(name in module.__dict__ for name in _OWN_METHODS)
                or _parametrized(module)):
            return False
    return True


def _kernel_tensors(vae: Any, perturbation: Any, obs_dim: int, latent_dim: int
                    ) -> tuple | None:
    """The tensors the kernel reads, each read once: ``(decoder first layer (w0, w1, bias),
    hidden (w, b), head (w, b), perturbation first layer (w0, w1, bias), hidden layers [(w, b)],
    output (w, b))``, where ``vae`` and ``perturbation`` are a ConditionalVAE decoder and a
    BCQPerturbation (their own forward, not a subclass's) whose float32 layers chain as the
    kernel computes them; ``None`` otherwise."""
    if not (isinstance(vae, ConditionalVAE) and isinstance(perturbation, BCQPerturbation)):
        return None
    if (vae.observation_dim != obs_dim or vae.latent_dim != latent_dim
            or perturbation.observation_dim != obs_dim):
        return None  # the forward raises its own clear error
    # a subclass that computes its actions otherwise is left to its own forward
    if not (own_methods(vae, ConditionalVAE, DECODING_METHODS)
            and own_methods(perturbation, BCQPerturbation, ("forward",))):
        return None
    if not (_float32_matmul(vae) and _float32_matmul(perturbation)
            and perturbation.activation in ("tanh", "relu")):
        return None
    dec_in, hidden, head = (_member(vae, name) for name in
                            ("decoder_input", "decoder_hidden", "decoder_head"))
    per_in, per_hidden, out = (_member(perturbation, name) for name in
                               ("input_layer", "hidden_layers", "output_layer"))
    layers = list(per_hidden) if type(per_hidden) is nn.ModuleList else None  # its own iteration
    if layers is None or not _plain_modules([vae, perturbation, dec_in, hidden, head, per_in,
                                             per_hidden, *layers, out]):
        return None
    first = _split_tensors(dec_in, (obs_dim, latent_dim))
    if first is None:
        return None
    middle = _linear_tensors(hidden, first[0].shape[0])
    top = None if middle is None else _linear_tensors(head, middle[0].shape[0])
    if top is None:
        return None
    action_dim = top[0].shape[0]
    moved = _split_tensors(per_in, (obs_dim, action_dim))
    if moved is None:
        return None
    width, steps = moved[0].shape[0], []
    for layer in layers:
        step = _linear_tensors(layer, width)
        if step is None:
            return None
        steps.append(step)
        width = step[0].shape[0]
    last = _linear_tensors(out, width)
    if last is None or last[0].shape[0] != action_dim or perturbation.action_dim != action_dim:
        return None
    return first, middle, top, moved, steps, last


def native_candidate_actions(vae: Any, perturbation: Any, observation: torch.Tensor,
                             points: torch.Tensor) -> torch.Tensor | None:
    """``perturbation(s, vae.decode(s, z))`` ``[R, k, A]`` for latent points ``points``
    ``[R, k, L]`` at ``observation`` ``[R, O]``, by the native kernel; ``None`` where it does
    not apply: no kernel, other shapes or dtypes than float32, tensors off the CPU, networks
    other than a float32 ``ConditionalVAE`` and ``BCQPerturbation`` computed by their own
    classes (reduced-precision products, subclasses, forward hooks, methods replaced on an
    instance and parametrized weights are left to the forward), autograd, or under
    ``torch.compile``, ``torch.jit`` tracing or functorch transforms."""
    from torchrl_cpf.modules.native_first_round import native_library, native_threads

    if (torch.compiler.is_compiling() or torch.jit.is_tracing() or torch.jit.is_scripting()
            or observation.ndim != 2 or points.ndim != 3
            or points.shape[0] != observation.shape[0] or observation.dtype != _F32
            or points.dtype != _F32 or not _plain_tensor(observation)
            or not _plain_tensor(points) or torch.is_grad_enabled()):
        return None
    R, k, L = points.shape
    if R == 0 or k == 0:
        return None
    tensors = _kernel_tensors(vae, perturbation, observation.shape[1], L)
    if tensors is None:
        return None
    library = native_library()
    if library is None:
        return None
    # the tensors read once above are the ones the kernel reads (and they live through it)
    (w0, w1, b0), (hw, hb), (aw, ab), (p0, p1, c0), steps, (ow, ob) = tensors
    A = aw.shape[0]
    widths = (ctypes.c_int64 * max(len(steps), 1))(*[w.shape[0] for w, _ in steps])
    pointers = ctypes.c_void_p * max(len(steps), 1)
    per_w = pointers(*[w.data_ptr() for w, _ in steps])
    per_b = pointers(*[_pointer(b) for _, b in steps])
    s = observation.contiguous()
    z = points.contiguous()
    actions = torch.empty(R, k, A, dtype=_F32)
    status = library.cpf_bcq_candidate_actions(
        R, k, s.shape[1], L, A, s.data_ptr(), z.data_ptr(),
        w0.shape[0], w0.data_ptr(), w1.data_ptr(), _pointer(b0), hw.shape[0], hw.data_ptr(),
        _pointer(hb), aw.data_ptr(), _pointer(ab),
        p0.shape[0], p0.data_ptr(), p1.data_ptr(), _pointer(c0), len(steps), widths, per_w,
        per_b, ow.data_ptr(), _pointer(ob), int(perturbation.activation == "relu"),
        float(perturbation.phi * perturbation.max_action), float(perturbation.max_action),
        native_threads(), actions.data_ptr())
    if status != 0:
        raise MemoryError("the native BCQ candidate kernel could not allocate its buffers")
    return actions


def native_tanh(x: torch.Tensor) -> torch.Tensor | None:
    """The kernel's float32 tanh of ``x`` (within two ulps of tanh), or ``None`` without a
    kernel; for checking it against a reference.

    Examples:
        >>> y = native_tanh(torch.tensor([0.0, 1.0, -20.0]))
        >>> y is None or (y[0].item(), y[2].item()) == (0.0, -1.0) and abs(
        ...     y[1].item() - 0.7615941559557649) <= 2 * 2.0**-24  # tanh(1), two ulps
        True
    """
    from torchrl_cpf.modules.native_first_round import native_library

    library = native_library()
    if library is None:
        return None
    source = x.detach().to(device="cpu", dtype=_F32).contiguous()
    result = torch.empty_like(source)
    library.cpf_tanh_float(source.numel(), source.data_ptr(), result.data_ptr())
    return result
