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
    >>> from torchrl_cpf.modules.conditional_vae import ConditionalVAE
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

_F32 = torch.float32


def _float32_matmul(module: nn.Module) -> bool:
    """The module multiplies in float32 (no reduced-precision products)."""
    return getattr(module, "matmul_dtype", None) in (None, _F32)


def _dense_float32(t: torch.Tensor | None, shape: tuple[int, ...]) -> bool:
    """``t`` is a contiguous float32 tensor of ``shape`` (the kernel reads it as such)."""
    return (t is not None and t.dtype == _F32 and tuple(t.shape) == shape
            and t.is_contiguous())


def _linear_fits(layer: Any, n_in: int) -> bool:
    if not (isinstance(layer, nn.Linear) and type(layer).forward is nn.Linear.forward):
        return False
    out = layer.weight.shape[0] if layer.weight.ndim == 2 else 0
    return (out > 0 and _dense_float32(layer.weight, (out, n_in))
            and (layer.bias is None or _dense_float32(layer.bias, (out,))))


def _split_fits(layer: Any, widths: tuple[int, int]) -> bool:
    from torchrl_cpf.modules.split_input_linear import SplitInputLinear

    if not (isinstance(layer, SplitInputLinear) and type(layer).forward is SplitInputLinear.forward):
        return False
    weights = layer.weights
    if len(weights) != 2 or not _float32_matmul(layer):
        return False
    out = weights[0].shape[0] if weights[0].ndim == 2 else 0
    return (out > 0 and all(_dense_float32(w, (out, f)) for w, f in zip(weights, widths))
            and (layer.bias is None or _dense_float32(layer.bias, (out,))))


def _pointer(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


_OWN_METHODS = ("forward", "decode", "decode_pre_tanh", "_mlp")


def _plain_modules(modules: list[nn.Module]) -> bool:
    """No module of the chain computes otherwise than its class says: no forward hooks (its
    own or global), no instance attribute replacing a method, no parametrized weights (whose
    every read builds a new tensor)."""
    from torch.nn.modules import module as torch_module
    from torch.nn.utils import parametrize

    if (torch_module._global_forward_hooks or torch_module._global_forward_pre_hooks
            or torch_module._global_forward_hooks_always_called):
        return False
    for module in modules:
        if (module._forward_hooks or module._forward_pre_hooks
                or any(name in module.__dict__ for name in _OWN_METHODS)
                or parametrize.is_parametrized(module)):
            return False
    return True


def _plain_tensor(t: torch.Tensor) -> bool:
    """A dense CPU tensor whose memory holds its values (not a functorch wrapper, no lazy
    negation or conjugation bit)."""
    return (t.device.type == "cpu" and t.layout == torch.strided
            and not torch._C._functorch.is_functorch_wrapped_tensor(t)
            and not t.is_neg() and not t.is_conj())


def _networks_fit(vae: Any, perturbation: Any, obs_dim: int, latent_dim: int) -> bool:
    """``vae`` and ``perturbation`` are a ConditionalVAE decoder and a BCQPerturbation (their
    own forward, not a subclass's) whose float32 layers chain as the kernel computes them."""
    from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
    from torchrl_cpf.modules.conditional_vae import ConditionalVAE

    if not (isinstance(vae, ConditionalVAE) and isinstance(perturbation, BCQPerturbation)):
        return False
    if (vae.observation_dim != obs_dim or vae.latent_dim != latent_dim
            or perturbation.observation_dim != obs_dim):
        return False  # the forward raises its own clear error
    # a subclass that computes its actions otherwise is left to its own forward
    if any(getattr(type(vae), name) is not getattr(ConditionalVAE, name)
           for name in ("decode", "decode_pre_tanh", "_mlp")) or (
            type(perturbation).forward is not BCQPerturbation.forward):
        return False
    if not (_float32_matmul(vae) and _float32_matmul(perturbation)
            and perturbation.activation in ("tanh", "relu")):
        return False
    if not _split_fits(vae.decoder_input, (obs_dim, latent_dim)):
        return False
    hidden = vae.decoder_input.weights[0].shape[0]
    if not (_linear_fits(vae.decoder_hidden, hidden)
            and _linear_fits(vae.decoder_head, vae.decoder_hidden.weight.shape[0])):
        return False
    action_dim = vae.decoder_head.weight.shape[0]
    if not _split_fits(perturbation.input_layer, (obs_dim, action_dim)):
        return False
    width = perturbation.input_layer.weights[0].shape[0]
    for layer in perturbation.hidden_layers:
        if not _linear_fits(layer, width):
            return False
        width = layer.weight.shape[0]
    out = perturbation.output_layer
    if not (_linear_fits(out, width) and out.weight.shape[0] == action_dim
            and perturbation.action_dim == action_dim):
        return False
    return _plain_modules([vae, perturbation, vae.decoder_input, vae.decoder_hidden,
                           vae.decoder_head, perturbation.input_layer,
                           *perturbation.hidden_layers, out])


def native_candidate_actions(vae: Any, perturbation: Any, observation: torch.Tensor,
                             points: torch.Tensor) -> torch.Tensor | None:
    """``perturbation(s, vae.decode(s, z))`` ``[R, k, A]`` for latent points ``points``
    ``[R, k, L]`` at ``observation`` ``[R, O]``, by the native kernel; ``None`` where it does
    not apply: no kernel, other shapes or dtypes than float32, tensors off the CPU, networks
    other than a float32 ``ConditionalVAE`` and ``BCQPerturbation`` computed by their own
    classes (reduced-precision products, subclasses, forward hooks, methods replaced on an
    instance and parametrized weights are left to the forward), autograd, or under
    ``torch.compile``, ``torch.jit`` tracing or functorch transforms."""
    from torchrl_cpf.modules.native_first_round import native_library

    if (torch.compiler.is_compiling() or torch.jit.is_tracing() or torch.jit.is_scripting()
            or observation.ndim != 2 or points.ndim != 3
            or points.shape[0] != observation.shape[0] or observation.dtype != _F32
            or points.dtype != _F32 or not _plain_tensor(observation)
            or not _plain_tensor(points) or torch.is_grad_enabled()):
        return None
    R, k, L = points.shape
    if R == 0 or k == 0 or not _networks_fit(vae, perturbation, observation.shape[1], L):
        return None
    library = native_library()
    if library is None:
        return None
    for module in (vae, perturbation):
        if not all(_plain_tensor(p) for p in module.parameters()):
            return None
    dec_in, hidden, head = vae.decoder_input, vae.decoder_hidden, vae.decoder_head
    per_in, out = perturbation.input_layer, perturbation.output_layer
    layers = list(perturbation.hidden_layers)
    A = head.weight.shape[0]
    widths = (ctypes.c_int64 * max(len(layers), 1))(*[layer.weight.shape[0] for layer in layers])
    pointers = ctypes.c_void_p * max(len(layers), 1)
    per_w = pointers(*[layer.weight.data_ptr() for layer in layers])
    per_b = pointers(*[_pointer(layer.bias) for layer in layers])
    s = observation.contiguous()
    z = points.contiguous()
    actions = torch.empty(R, k, A, dtype=_F32)
    status = library.cpf_bcq_candidate_actions(
        R, k, s.shape[1], L, A, s.data_ptr(), z.data_ptr(),
        dec_in.weights[0].shape[0], dec_in.weights[0].data_ptr(), dec_in.weights[1].data_ptr(),
        _pointer(dec_in.bias), hidden.weight.shape[0], hidden.weight.data_ptr(),
        _pointer(hidden.bias), head.weight.data_ptr(), _pointer(head.bias),
        per_in.weights[0].shape[0], per_in.weights[0].data_ptr(), per_in.weights[1].data_ptr(),
        _pointer(per_in.bias), len(layers), widths, per_w, per_b, out.weight.data_ptr(),
        _pointer(out.bias), int(perturbation.activation == "relu"),
        float(perturbation.phi * perturbation.max_action), float(perturbation.max_action),
        actions.data_ptr())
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
