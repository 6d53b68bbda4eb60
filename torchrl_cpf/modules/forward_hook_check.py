"""Which of a filter's networks would compute otherwise than their layers say.

:class:`~torchrl_cpf.modules.cpf_filter.CPFFilter` evaluates its estimator and a latent grid's
BCQ decoder and perturbation through their layers' arithmetic: the per-state part of a first
layer applied once to many candidates, interval and linear-relaxation bounds from the weights,
and native kernels that read the weights directly. None of these runs a forward hook, a forward
pre-hook or an instance attribute that replaces one of the methods they stand for, while the
calibration (``predict_margins``) and training call the modules and run some of them. A hook
that changes an output would then make the filter's decisions differ from the network that was
calibrated, and its paths (native, eager, full grid) differ from each other.
:func:`filter_network_parts` lists what the filter evaluates (the VAE's encoder, which it never
runs, is left out), and :func:`first_hooked_module` finds a module among them that has such a
hook. Global module hooks (``register_module_forward_hook``: profilers and trackers such as
``FlopCounterMode``) are not counted: they observe every module.

Examples:
    >>> import torch
    >>> from torch import nn
    >>> net = nn.Sequential(nn.Linear(2, 3), nn.ReLU(), nn.Linear(3, 1))
    >>> parts = [(("net",), net, frozenset({"forward"}), True)]
    >>> first_hooked_module(parts) is None
    True
    >>> handle = net[2].register_forward_hook(lambda module, args, output: output * 2)
    >>> hooked_module_names(parts)
    ['net.2']
    >>> handle.remove()
"""
from __future__ import annotations

from collections.abc import Iterable

from torch import nn

from torchrl_cpf.modules.conditional_vae import DECODING_METHODS

__all__ = ["DECODER_METHODS", "ESTIMATOR_METHODS", "PERTURBATION_METHODS", "filter_network_parts",
           "first_hooked_module", "hooked_module_names", "layer_class_departs"]

#: The estimator network's methods the filter's paths stand for (``_SplitInputMLP``).
ESTIMATOR_METHODS = frozenset({"forward", "forward_candidates", "state_part",
                               "candidates_from_state_part", "normalize"})
#: The latent grid's VAE methods the decoding stands for (the VAE itself is not walked: the
#: filter never runs its encoder).
DECODER_METHODS = frozenset({*DECODING_METHODS, "decode_bounds"})
DECODER_LAYERS = ("decoder_input", "decoder_hidden", "decoder_head")
#: The perturbation's methods (its candidates and its bounds).
PERTURBATION_METHODS = frozenset({"forward", "bounds"})
_FORWARD_ONLY = frozenset({"forward"})
_NO_CHILDREN: dict = {}
_MAX_MODULES = 100_000

#: ``(name, module, methods, walk)``: the name as a tuple of its dotted parts. The instance
#: attributes named ``methods`` are checked on ``module``; with ``walk`` also its hooks, and
#: every module below it (its hooks, an instance ``forward``, a layer class with its own
#: forward); without, ``module``'s own forward is never called by the filter (the VAE).
Part = tuple[tuple[str, ...], nn.Module, frozenset, bool]


def filter_network_parts(estimator: nn.Module | None, candidates: nn.Module | None
                         ) -> list[Part]:
    """What a filter with this estimator and grid evaluates through its layers: the
    estimator's network (its ``module``; the estimator's own children for other estimators)
    and the grid's networks (a BCQ VAE's decoder layers and the VAE's decoding methods, the
    perturbation; every child for other grids)."""
    parts: list[Part] = []
    if estimator is not None:
        children = estimator.__dict__.get("_modules", _NO_CHILDREN)
        network = children.get("module")
        if network is not None:
            parts.append((("estimator", "module"), network, ESTIMATOR_METHODS, True))
        else:
            parts.extend((("estimator", name), child, _FORWARD_ONLY, True)
                         for name, child in children.items() if child is not None)
    if candidates is not None:
        for name, child in candidates.__dict__.get("_modules", _NO_CHILDREN).items():
            if child is None:
                continue
            layers = child.__dict__.get("_modules", _NO_CHILDREN)
            if name == "vae" and all(layers.get(layer) is not None for layer in DECODER_LAYERS):
                parts.append((("candidates", "vae"), child, DECODER_METHODS, False))
                parts.extend((("candidates", "vae", layer), layers[layer], _FORWARD_ONLY, True)
                             for layer in DECODER_LAYERS)
            elif name == "perturbation":
                parts.append((("candidates", "perturbation"), child, PERTURBATION_METHODS, True))
            else:
                parts.append((("candidates", name), child, _FORWARD_ONLY, True))
    return parts


# the layer classes whose arithmetic the filter's bounds and kernels reproduce; a subclass
# with another ``forward`` computes something they do not see (a verdict per class)
_LAYER_CLASSES: tuple[type, ...] | None = None
_CLASS_DEPARTS: dict[type, bool] = {}


def _layer_classes() -> tuple[type, ...]:
    global _LAYER_CLASSES
    if _LAYER_CLASSES is None:  # imported here: those modules import the filter's helpers
        from torchrl_cpf.modules.safety_margin_estimator import _MONOTONE_ACTIVATIONS
        from torchrl_cpf.modules.split_input_linear import SplitInputLinear

        _LAYER_CLASSES = (nn.Linear, SplitInputLinear, nn.Sequential, *_MONOTONE_ACTIVATIONS)
    return _LAYER_CLASSES


def layer_class_departs(cls: type) -> bool:
    """``cls`` derives from a layer class whose arithmetic the filter reproduces (``Linear``,
    ``SplitInputLinear``, ``Sequential``, the monotone activations) with another ``forward``
    (e.g. a LoRA- or QAT-style ``Linear``).

    Examples:
        >>> class Shifted(nn.Linear):
        ...     def forward(self, x):
        ...         return super().forward(x) - 1.0
        >>> layer_class_departs(Shifted), layer_class_departs(nn.Linear)
        (True, False)
    """
    verdict = _CLASS_DEPARTS.get(cls)
    if verdict is None:
        verdict = any(issubclass(cls, base) and cls.forward is not base.forward
                      for base in _layer_classes())
        _CLASS_DEPARTS[cls] = verdict
    return verdict


def _hooked(state: dict, methods: frozenset, hooks: bool = True) -> bool:
    return bool((hooks and (state.get("_forward_hooks") or state.get("_forward_pre_hooks")))
                or not methods.isdisjoint(state))


def first_hooked_module(parts: Iterable[Part]) -> nn.Module | None:
    """The first module of ``parts`` (see :data:`Part`) with a forward hook, a forward
    pre-hook or an instance attribute replacing one of the part's ``methods`` (``forward``
    below a part), or ``None``. Read from the instance dicts: an ``nn.Module`` attribute
    lookup costs about a microsecond, and the filter checks at every call."""
    budget = _MAX_MODULES  # a module graph with a cycle ends the walk instead of hanging
    for _, module, methods, walk in parts:
        if _hooked(module.__dict__, methods, hooks=walk):
            return module
        if not walk:
            continue
        stack = list(module.__dict__.get("_modules", _NO_CHILDREN).values())
        pop, extend = stack.pop, stack.extend
        while stack and budget:
            budget -= 1
            child = pop()
            if child is None:  # a child registered as None
                continue
            state = child.__dict__
            if (state.get("_forward_hooks") or state.get("_forward_pre_hooks")
                    or "forward" in state or _CLASS_DEPARTS.get(type(child)) is not False
                    and layer_class_departs(type(child))):
                return child
            extend(state.get("_modules", _NO_CHILDREN).values())
    return None


def hooked_module_names(parts: Iterable[Part]) -> list[str]:
    """The dotted names of every module that :func:`first_hooked_module` would report."""
    names = []
    for prefix, module, methods, walk in parts:
        for name, child in module.named_modules() if walk else [("", module)]:
            if _hooked(child.__dict__, methods if child is module else _FORWARD_ONLY, walk) or (
                    child is not module and layer_class_departs(type(child))):
                names.append(".".join(piece for piece in (*prefix, name) if piece))
    return names
