"""BCQ's latent-box action bounds in one native call (``cpf_latent_action_boxes``).

The infeasibility proof of :class:`~torchrl_cpf.modules.latent_grid_candidates.LatentGridCandidates`
bounds every candidate's action over boxes of the latent space: the decoder by linear
relaxation (:meth:`ConditionalVAE.decode_bounds`), then the perturbation by intervals
(:meth:`BCQPerturbation.bounds`). Both already run in the native kernels; between and around
them about thirty small PyTorch operations, two parameter lookups and two argument
conversions cost more than the kernels themselves for the few boxes of a proof.
:func:`native_latent_action_boxes` makes the same computation in one call: the same kernels,
and the operations between them in C in the same float64 order, so the boxes are those of the
two methods (up to the last bit of tanh: libm's against torch's) and hold the float32
networks' actions the same way.

Examples:
    >>> import torch
    >>> from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
    >>> from torchrl_cpf.modules.conditional_vae import ConditionalVAE
    >>> vae, xi = ConditionalVAE(3, 2, hidden_size=16), BCQPerturbation(3, 2, hidden_sizes=[8])
    >>> obs = torch.randn(2, 3)
    >>> z_low = torch.full((4, 4), -0.5, dtype=torch.float64)
    >>> z_high = torch.zeros(4, 4, dtype=torch.float64)
    >>> boxes = native_latent_action_boxes(vae, xi, obs, z_low, z_high)
    >>> o = obs.unsqueeze(-2)
    >>> a = xi(o, vae.decode(o, -0.5 * torch.rand(2, 100, 4))).double()
    >>> boxes is None or bool(((a >= boxes[0][:, :1]) & (a <= boxes[1][:, :1])).all())
    True
"""
from __future__ import annotations

import ctypes
from typing import Any

import torch
from torch import nn

from torchrl_cpf.modules.interval_bounds import ELEMENTWISE_ULPS, unit_roundoff
from torchrl_cpf.modules.native_first_round import native_threads
from torchrl_cpf.modules.linear_relaxation_bounds import (_F32_MAX, _F32_TINY, _F32_TINY_EPS,
                                                          _F32_U, _float64_parameters,
                                                          _native_box_inputs, _native_network,
                                                          _network_struct, own_methods)

__all__ = ["native_latent_action_boxes"]

F64 = torch.float64


def _split_first(layer: Any) -> bool:
    """A two-input first layer with a bias, multiplied in its own dtype (both kernels' form)."""
    weights = getattr(layer, "weights", None)
    return (weights is not None and len(weights) == 2 and getattr(layer, "bias", None) is not None
            and getattr(layer, "matmul_dtype", None) is None)


def native_latent_action_boxes(vae: Any, perturbation: Any, observation: torch.Tensor,
                               z_low: torch.Tensor, z_high: torch.Tensor,
                               ) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Float64 action boxes ``[R, m, A]`` of ``perturbation(s, vae.decode(s, z))`` over the
    latent boxes ``[z_low, z_high]`` (``[m, L]``, the same for every state) at
    ``observation [R, obs]``: the boxes of ``vae.decode_bounds`` then ``perturbation.bounds``
    in one native call; ``None`` where either method's native kernel would not run (then
    the two methods compute them), or where a subclass or an instance replaces either method.
    """
    from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
    from torchrl_cpf.modules.conditional_vae import ConditionalVAE

    if not (isinstance(vae, ConditionalVAE) and isinstance(perturbation, BCQPerturbation)
            and own_methods(vae, ConditionalVAE, ("decode_bounds",))
            and own_methods(perturbation, BCQPerturbation, ("bounds",))
            and vae.supports_interval_bounds and perturbation.supports_interval_bounds
            and observation.ndim == 2 and z_low.ndim == 2 and z_high.shape == z_low.shape):
        return None
    R, (m, L) = observation.shape[0], z_low.shape
    fixed = observation.unsqueeze(-2)
    lower, upper = z_low.expand(R, m, L), z_high.expand(R, m, L)
    library, _ = _native_box_inputs(fixed, lower, upper)
    first, hidden, head = vae.decoder_input, vae.decoder_hidden, vae.decoder_head
    layers = [*perturbation.hidden_layers, perturbation.output_layer]
    if (library is None or not _split_first(first) or not _split_first(perturbation.input_layer)
            or not all(isinstance(layer, nn.Linear) for layer in (hidden, head, *layers))):
        return None
    d0 = observation.shape[-1]
    ops = (0, hidden.weight.shape[0], 0, head.weight.shape[0])
    decoder = _native_network(first, [hidden, head], [_float64_parameters(layer) for layer in
                                                      (first, hidden, head)], ops, d0, L)
    A = head.weight.shape[0]
    widths = tuple(layer.weight.shape[0] for layer in layers)
    moved = _native_network(perturbation.input_layer, layers, [
        _float64_parameters(layer) for layer in (perturbation.input_layer, *layers)],
        widths, d0, A)
    if decoder is None or moved is None or widths[-1] != A:
        return None
    # named, so that they live through the call (the structs too: the cache holds one per
    # first layer, and the two networks may share theirs)
    decoder_struct = _network_struct(first, decoder)
    moved_struct = _network_struct(perturbation.input_layer, moved)
    fixed64 = observation.to(F64).contiguous()
    lower64, upper64 = lower.to(F64).contiguous(), upper.to(F64).contiguous()
    low = torch.empty(R, m, A, dtype=F64)
    high = torch.empty_like(low)
    status = library.cpf_latent_action_boxes(
        R, m, d0, L, A, fixed64.data_ptr(), lower64.data_ptr(), upper64.data_ptr(),
        ctypes.addressof(decoder_struct), ctypes.addressof(moved_struct),
        int(perturbation.activation == "relu"), unit_roundoff(torch.float32, matmul=True),
        _F32_U, ELEMENTWISE_ULPS, _F32_TINY, _F32_TINY_EPS, _F32_MAX,
        perturbation.phi * perturbation.max_action, perturbation.max_action, native_threads(),
        low.data_ptr(), high.data_ptr())
    if status != 0:
        raise MemoryError("the native latent action boxes could not allocate their buffers")
    return low, high
