"""Which of a filter's networks would compute otherwise than their layers say.

:class:`~torchrl_cpf.modules.cpf_filter.CPFFilter` evaluates its estimator and a latent grid's
BCQ networks through their layers' arithmetic: the per-state part of a first layer applied
once to many candidates, interval and linear-relaxation bounds from the weights, and the
native kernels that read the weights directly. None of these runs a forward hook, a forward
pre-hook or an instance attribute that replaces a module's ``forward``, while the calibration
(``predict_margins``) and training call the modules and run some of them. A hook that changes an
output would then make the filter's decisions differ from the network that was calibrated, and
its paths (native, eager, full grid) differ from each other. :func:`first_hooked_module` finds
such a module (or a global hook of ``torch.nn.modules.module``) so that the filter can say so.

Examples:
    >>> import torch
    >>> from torch import nn
    >>> net = nn.Sequential(nn.Linear(2, 3), nn.ReLU(), nn.Linear(3, 1))
    >>> first_hooked_module([net]) is None
    True
    >>> handle = net[2].register_forward_hook(lambda module, args, output: output * 2)
    >>> hooked_module_names([("net", net)])
    ['net.2']
    >>> handle.remove()
"""
from __future__ import annotations

from collections.abc import Iterable

from torch import nn
from torch.nn.modules import module as _torch_module

__all__ = ["GLOBAL_HOOKS", "first_hooked_module", "global_forward_hooks", "hooked_module_names"]

#: What :func:`hooked_module_names` reports for a hook registered for every module.
GLOBAL_HOOKS = "a global module forward hook (torch.nn.modules.module.register_module_forward_hook)"


def global_forward_hooks() -> bool:
    """A forward hook or pre-hook is registered for every module (torch's global hooks)."""
    return bool(_torch_module._global_forward_hooks or _torch_module._global_forward_pre_hooks
                or _torch_module._global_forward_hooks_always_called)


_NO_CHILDREN: dict = {}


def _own_hooks(module: nn.Module) -> bool:
    state = module.__dict__
    return bool(state.get("_forward_hooks") or state.get("_forward_pre_hooks")
                or "forward" in state or "__call__" in state)


def first_hooked_module(roots: Iterable[nn.Module]) -> nn.Module | bool | None:
    """The first module in the trees under ``roots`` (the roots included) with a forward hook,
    a forward pre-hook or an instance attribute ``forward``/``__call__``; ``True`` where a
    global module hook is registered; ``None`` where every module computes as its class.
    (Read from the instance dicts: an ``nn.Module`` attribute lookup costs about a microsecond,
    and the filter walks its networks at every call.)"""
    if (_torch_module._global_forward_hooks or _torch_module._global_forward_pre_hooks
            or _torch_module._global_forward_hooks_always_called):
        return True
    stack = list(roots)
    pop, extend = stack.pop, stack.extend
    while stack:
        module = pop()
        if module is None:  # a child registered as None
            continue
        state = module.__dict__
        if (state.get("_forward_hooks") or state.get("_forward_pre_hooks")
                or "forward" in state or "__call__" in state):
            return module
        extend(state.get("_modules", _NO_CHILDREN).values())
    return None


def hooked_module_names(named_roots: Iterable[tuple[str, nn.Module]]) -> list[str]:
    """The dotted names of every module that :func:`first_hooked_module` would report, under
    ``(name, root)`` pairs, and :data:`GLOBAL_HOOKS` first where a global hook is registered."""
    names = [GLOBAL_HOOKS] if global_forward_hooks() else []
    for prefix, root in named_roots:
        for name, module in root.named_modules():
            if _own_hooks(module):
                names.append(".".join(part for part in (prefix, name) if part))
    return names
