"""Swap in the task's default action where the filter found no predicted-safe candidate.

In an infeasible state (``A_safe(s)`` empty) the deployed policy of eq. (3) takes the default
action ``a_def`` (e.g. braking). :class:`~torchrl_cpf.modules.cpf_filter.CPFFilter` only flags
such states with ``("cpf", "infeasible")``; the default action belongs to the task, so it is
applied by this environment transform: before each step, every row whose flag is set gets
``"action" = a_def``. The transform counts the replacements (:attr:`default_action_count`, over
all rows and steps, next to :attr:`step_count`) and writes ``("next", "cpf",
"default_action_used")`` (bool ``[*B, 1]``) so rollouts record which actions were replaced (the
rollout's own ``"action"`` entry keeps the policy's output, as TorchRL keeps inverse-transformed
inputs out of the stored tensordict).

With ``fallback_key`` (e.g. ``("cpf", "least_unsafe_action")``, written by
``CPFFilter(least_unsafe_fallback=True)``) the replacement is that entry instead of the constant
``a_def`` wherever the tensordict holds it: a state-dependent default action, the candidate the
estimator expects to leave the unsafe region fastest (``docs/decisions.md`` says why).

A tensordict without ``("cpf", "infeasible")`` (an unfiltered policy, ``env.rand_step``) is left
unchanged. The default action is zeros unless given and must lie in the environment's action
spec: checked when the transform is attached (and again at the first step).

Examples:
    >>> import torch
    >>> from torchrl.envs import TransformedEnv
    >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
    >>> from torchrl_cpf.envs.default_action_transform import DefaultActionTransform
    >>> env = TransformedEnv(ContinuousActionVecMockEnv(), DefaultActionTransform())
    >>> td = env.reset()
    >>> td["action"] = torch.ones(7) * 0.5
    >>> td["cpf", "infeasible"] = torch.ones(1, dtype=torch.bool)
    >>> td = env.step(td)
    >>> env.transform.default_action_count, bool(td["next", "cpf", "default_action_used"])
    (1, True)
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, TensorSpec
from torchrl.envs import EnvBase, Transform

from torchrl_cpf.envs.default_action import (
    check_default_action,
    resolve_default_action,
    spec_bounds,
)

INFEASIBLE_KEY = ("cpf", "infeasible")
DEFAULT_ACTION_USED_KEY = ("cpf", "default_action_used")


def _structure_copy(tensordict: TensorDictBase) -> TensorDictBase:
    """A copy of every level of ``tensordict``'s structure sharing its tensors (what
    ``clone(recurse=False)`` makes), from ``select``."""
    copy = tensordict.select(*tensordict.keys())
    nested = [(key, value) for key, value in copy.items()  # (a tensor: the cheap test first)
              if not isinstance(value, torch.Tensor) and isinstance(value, TensorDictBase)]
    for key, value in nested:
        copy.set(key, _structure_copy(value))
    return copy


class DefaultActionTransform(Transform):
    """Replace ``"action"`` by ``default_action`` in the rows flagged ``("cpf", "infeasible")``.

    Args:
        default_action: the task's default action ``[action_dim]`` (or broadcastable to the
            action spec's shape); ``None`` means zeros.

    Keyword Args:
        action_key: the action entry (default ``"action"``).
        infeasible_key: the filter's flag (default ``("cpf", "infeasible")``).
        flag_key: where to write, under ``"next"``, whether the default action was used
            (default ``("cpf", "default_action_used")``; ``None`` writes nothing).
        fallback_key: an entry holding a per-row default action to use instead of
            ``default_action`` when present (default ``None``: always ``default_action``).

    Attributes:
        default_action_count: rows (environment steps) whose action was replaced.
        step_count: rows (environment steps) seen.
    """

    def __init__(
        self,
        default_action: torch.Tensor | list[float] | None = None,
        *,
        action_key: NestedKey = "action",
        infeasible_key: NestedKey = INFEASIBLE_KEY,
        flag_key: NestedKey | None = DEFAULT_ACTION_USED_KEY,
        fallback_key: NestedKey | None = None,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[])
        if default_action is not None:
            default_action = check_default_action(
                default_action, "a float vector [action_dim] (or broadcastable to the action spec)"
            )
        self._given_default = default_action
        self.action_key = action_key
        self.infeasible_key = infeasible_key
        self.flag_key = flag_key
        self.fallback_key = fallback_key
        self.__dict__["_default_action_count"] = 0
        self.__dict__["_step_count"] = 0
        self._checked_default: torch.Tensor | None = None

    # ------------------------------------------------------------------ the default action
    def _action_spec(self) -> TensorSpec | None:
        parent = self.parent
        if parent is None:
            return None
        return parent.full_action_spec[self.action_key]

    def _resolve_default(self, spec: TensorSpec | None, like: torch.Tensor | None) -> torch.Tensor:
        return resolve_default_action(self._given_default, spec, like, spec_bounds)

    def set_container(self, container: Transform | EnvBase) -> None:
        super().set_container(container)
        try:
            spec = self._action_spec()
        except (AttributeError, KeyError):  # container not fully built yet: check at first step
            return
        if spec is not None:
            self._checked_default = self._resolve_default(spec, None)

    @property
    def default_action(self) -> torch.Tensor | None:
        """The default action in use (``None`` before the transform is attached or used)."""
        return self._checked_default

    # ------------------------------------------------------------------ env hooks
    # the counters are plain ints in the instance dict: nn.Module's __setattr__ costs
    # microseconds a step, and a shallow copy (Transform.clone) gets its own
    @property
    def default_action_count(self) -> int:
        """Rows (environment steps) whose action was replaced."""
        return self.__dict__["_default_action_count"]

    @default_action_count.setter
    def default_action_count(self, value: int) -> None:
        self.__dict__["_default_action_count"] = int(value)

    @property
    def step_count(self) -> int:
        """Rows (environment steps) seen."""
        return self.__dict__["_step_count"]

    @step_count.setter
    def step_count(self, value: int) -> None:
        self.__dict__["_step_count"] = int(value)

    def _replaced_action(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """A new action tensor, the flagged rows replaced (counted); ``None`` without an
        action or without the flag (nothing to replace)."""
        infeasible = tensordict.get(self.infeasible_key, None)
        action = tensordict.get(self.action_key, None)
        if action is None:
            return None
        counts = self.__dict__
        counts["_step_count"] += action.shape[:-1].numel()
        if infeasible is None:
            return None
        if self._checked_default is None:
            self._checked_default = self._resolve_default(self._action_spec(), action)
        mask = infeasible.to(torch.bool)
        if mask.shape != action.shape[:-1] + (1,):
            raise ValueError(
                f"DefaultActionTransform: {self.infeasible_key!r} has shape "
                f"{tuple(infeasible.shape)}, expected {tuple(action.shape[:-1]) + (1,)} "
                f"to match {self.action_key!r} of shape {tuple(action.shape)}"
            )
        fallback = None if self.fallback_key is None else tensordict.get(self.fallback_key, None)
        if fallback is not None and fallback.shape != action.shape:
            raise ValueError(
                f"DefaultActionTransform: {self.fallback_key!r} has shape "
                f"{tuple(fallback.shape)}, expected the action's {tuple(action.shape)}"
            )
        if not bool(mask.any()):  # a copy all the same: the env never gets the policy's tensor
            return action.clone()
        if fallback is not None:
            default = fallback.to(device=action.device, dtype=action.dtype)
        else:
            default = self._checked_default.to(device=action.device, dtype=action.dtype)
            default = default.expand_as(action)
        counts["_default_action_count"] += int(mask.sum())
        return torch.where(mask, default, action)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._replaced_action(tensordict)
        if action is not None:
            tensordict.set(self.action_key, action)
        return tensordict

    def inv(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The step's input with the flagged rows' actions replaced, the caller's tensordict
        left unchanged: as :meth:`Transform.inv`, on a copy of the tensordict's structure (every
        level; the tensors shared), made by ``select`` (this runs at every step, and TorchRL's
        ``clone(recurse=False)`` cost about 40 us of a 10-env step against 25 us)."""
        if not isinstance(tensordict, TensorDictBase):
            return super().inv(tensordict)
        return self._inv_call(_structure_copy(tensordict))

    def _step(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> TensorDictBase:
        if self.flag_key is not None:
            infeasible = tensordict.get(self.infeasible_key, None)
            if infeasible is None:
                infeasible = torch.zeros(
                    (*next_tensordict.batch_size, 1),
                    dtype=torch.bool,
                    device=next_tensordict.device,
                )
            next_tensordict.set(self.flag_key, infeasible.to(torch.bool).clone())
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        if self.flag_key is not None:
            tensordict_reset.set(
                self.flag_key,
                torch.zeros(
                    (*tensordict_reset.batch_size, 1),
                    dtype=torch.bool,
                    device=tensordict_reset.device,
                ),
            )
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.flag_key is not None:
            observation_spec[self.flag_key] = Categorical(
                2,
                shape=(*observation_spec.shape, 1),
                dtype=torch.bool,
                device=observation_spec.device,
            )
        return observation_spec

    def reset_counters(self) -> None:
        """Set :attr:`default_action_count` and :attr:`step_count` back to 0."""
        self.default_action_count = 0
        self.step_count = 0

    def __repr__(self) -> str:
        default = None if self._checked_default is None else self._checked_default.tolist()
        return (
            f"{type(self).__name__}(default_action={default}, "
            f"default_action_count={self.default_action_count}, step_count={self.step_count})"
        )
