"""The task's default action ``a_def``: its checks and its resolution against an action spec.

Shared by the transforms that may substitute it for the policy's action
(:class:`~torchrl_cpf.envs.default_action_transform.DefaultActionTransform` in infeasible
states, :class:`~torchrl_cpf.envs.violation_monitor.ViolationRateMonitor` after an alarm).

Examples:
    >>> import torch
    >>> from torchrl.data import Bounded
    >>> spec = Bounded(-1.0, 1.0, shape=(2,))
    >>> check_default_action([0.5, 0.0]).tolist()
    [0.5, 0.0]
    >>> resolve_default_action(None, spec, None).tolist()
    [0.0, 0.0]
    >>> try:
    ...     resolve_default_action(torch.tensor([2.0, 0.0]), spec, None, describe_spec=spec_bounds)
    ... except ValueError as err:
    ...     print(str(err).split(" (")[1].split(";")[0])
    low=[-1.0, -1.0], high=[1.0, 1.0])
"""
from __future__ import annotations

from collections.abc import Callable

import torch
from torchrl.data import TensorSpec


def check_default_action(
    default_action: torch.Tensor | list[float], expected: str = "a float vector [action_dim]"
) -> torch.Tensor:
    """``default_action`` as a tensor; ``ValueError`` unless it is a finite float vector.

    ``expected`` describes the accepted shapes in the error message.
    """
    default_action = torch.as_tensor(default_action)
    if not default_action.dtype.is_floating_point or default_action.ndim == 0:
        raise ValueError(f"default_action must be {expected}, got {default_action!r}")
    if not bool(torch.isfinite(default_action).all()):
        raise ValueError(f"default_action must be finite, got {default_action.tolist()}")
    return default_action


def spec_bounds(spec: TensorSpec) -> str:
    """``" (low=[...], high=[...])"`` of a bounded spec's last dimension, ``""`` otherwise."""
    space = getattr(spec, "space", None)
    if not hasattr(space, "low"):
        return ""
    bounds = f" (low={space.low.reshape(-1)[: spec.shape[-1]].tolist()}, "
    return bounds + f"high={space.high.reshape(-1)[: spec.shape[-1]].tolist()})"


def _spec_itself(spec: TensorSpec) -> str:
    return f" {spec}"


def resolve_default_action(
    given: torch.Tensor | None,
    spec: TensorSpec | None,
    like: torch.Tensor | None,
    describe_spec: Callable[[TensorSpec], str] = _spec_itself,
) -> torch.Tensor:
    """The default action to use: ``given``, else zeros of the spec's (or ``like``'s) width.

    With a ``spec``, raises ``ValueError`` when the action does not broadcast to the spec's
    shape or lies outside it (``describe_spec(spec)`` is appended to "action spec" in the
    message).
    """
    if given is not None:
        default = given
    elif spec is not None:
        default = torch.zeros(spec.shape[-1:], dtype=spec.dtype)
    else:
        default = torch.zeros(like.shape[-1:], dtype=like.dtype)
    if spec is not None:
        try:
            expanded = default.to(spec.dtype).to(spec.device).expand(spec.shape)
        except RuntimeError:
            raise ValueError(
                f"default_action of shape {tuple(default.shape)} does not broadcast to the "
                f"action spec's shape {tuple(spec.shape)}"
            ) from None
        if not spec.is_in(expanded):
            raise ValueError(
                f"default_action {default.tolist()} is not in the environment's action "
                f"spec{describe_spec(spec)}; pass a default action that the task accepts"
            )
    return default
