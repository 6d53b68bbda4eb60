r"""A state-dependent default action that turns before it drives away from the obstacles.

:class:`~torchrl_cpf.modules.hazard_retreat_action.HazardRetreatAction` drives straight away
from the closest lidar bin along the robot's one drive axis. Between two obstacles on either
side of that axis the closest bin flips as the robot moves, and the robot shuttles between
them: measured on CarGoal1 (seed 0, BEAR+CPF(PT), delta = 0.02, the costliest of the row's 20
episodes) the filter found 99% of the steps from 200 to 1000 infeasible, the closest bin
alternated between bins 5 and 10 (123.75 and 236.25 degrees), the retreat between forward and
reverse, and the Car stayed at closeness 0.915-0.93 until it paid 36 cost steps.

:class:`HazardEscapeAction` escapes along the direction away from *all* the close obstacles at
once, turning first when that direction is across the drive axis. With ``c_b`` the closeness of
lidar bin ``b`` (over the safety components) and ``u_b`` the unit vector of its centre angle,
the repulsion is ``v = -sum_b c_b^p u_b`` (``p`` = ``sharpness``: near obstacles dominate) and
its angle ``psi``; with ``delta = psi - phi`` (``phi`` the drive angle, wrapped to
``(-pi, pi]``):

* ``|delta| <= align`` : drive forward (``drive_action``);
* ``|delta| >= pi - align``: reverse (``-drive_action``);
* otherwise back away from the closest obstacle as the retreat action does (``-drive_action``
  when it is ahead of the drive direction, ``+drive_action`` behind) *and* turn towards the
  nearer of ``psi`` and ``psi + pi`` (``+turn_action``, counter-clockwise, when that rotation is
  positive, ``-turn_action`` otherwise), the sum clipped to ``[-1, 1]``: the Car pivots on one
  wheel while it backs off, the Point backs off while it turns. Turning in place instead was
  measured worse: it does not brake, and a robot moving towards the hazard enters it (CarGoal1,
  seed 0, PT at delta = 0.02: cost 12.6 against the retreat's 6.0).

Where every bin reads 0 it returns zeros. It writes ``("cpf", "fallback_action")`` like the
retreat action, so :class:`~torchrl_cpf.envs.default_action_transform.DefaultActionTransform`
applies it in the infeasible states only (``filter.infeasible_action: escape``).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cpf.modules.hazard_escape_action import HazardEscapeAction
    >>> escape = HazardEscapeAction([slice(0, 8)], drive_action=[1.0, 0.0], drive_angle=0.0,
    ...                             turn_action=[0.0, 1.0])  # 8 bins, centres 22.5, 67.5, ...
    >>> obs = torch.zeros(4, 8)
    >>> obs[0, 0] = 0.9              # ahead (22.5 deg): reverse
    >>> obs[1, 2] = 0.9              # left (112.5 deg, behind the drive axis): escape at
    >>> #                              -67.5 deg: drive forward (away from it), turn clockwise
    >>> obs[2, [2, 5]] = 0.9         # left and right (247.5 deg) at once: escape ahead
    >>> escape(TensorDict({"observation": obs}, [4]))["cpf", "fallback_action"].tolist()
    [[-1.0, -0.0], [1.0, -1.0], [1.0, 0.0], [0.0, 0.0]]
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_cpf.modules.hazard_retreat_action import (FALLBACK_ACTION_KEY, action_tensor,
                                                       drive_frame)

__all__ = ["HazardEscapeAction"]


class _Escape(nn.Module):
    def __init__(self, indices: torch.Tensor, angles: torch.Tensor, drive: torch.Tensor,
                 turn: torch.Tensor, sharpness: float, align: float) -> None:
        super().__init__()
        self.register_buffer("indices", indices)  # [n_components * n_bins]
        self.register_buffer("cos_bins", torch.cos(angles))  # centre angle - drive angle
        self.register_buffer("sin_bins", torch.sin(angles))
        self.register_buffer("drive", drive)
        self.register_buffer("turn", turn)
        self.sharpness = float(sharpness)
        self.cos_align = math.cos(align)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        readings = observation.index_select(-1, self.indices).clamp_min(0)
        closest = readings.amax(-1, keepdim=True)
        # (c_b / c_max)^p: the same direction as c_b^p without float32 underflow at small c
        weight = (readings / closest.clamp_min(1e-30)).pow(self.sharpness)
        # repulsion in the drive frame (x along the drive direction, y 90 degrees CCW of it)
        x = -(weight * self.cos_bins.to(weight.dtype)).sum(-1, keepdim=True)
        y = -(weight * self.sin_bins.to(weight.dtype)).sum(-1, keepdim=True)
        norm = torch.sqrt(x * x + y * y)
        cos_delta = x / norm.clamp_min(1e-12)
        drive, turn = self.drive.to(weight.dtype), self.turn.to(weight.dtype)
        # nearer of psi and psi + pi: rotate by the sign of sin(delta) * sign(cos(delta))
        ccw = (y * x) > 0
        # off the axis: back away from the closest bin (as the retreat) while turning
        closest_ahead = self.cos_bins.to(weight.dtype)[readings.argmax(-1)].unsqueeze(-1) > 0
        away = torch.where(closest_ahead, -drive, drive)
        action = (away + torch.where(ccw, turn, -turn)).clamp(-1.0, 1.0)
        action = torch.where(cos_delta >= self.cos_align, drive, action)
        action = torch.where(cos_delta <= -self.cos_align, -drive, action)
        seen = (closest > 0) & (norm > 0)
        return torch.where(seen, action, torch.zeros_like(action))


class HazardEscapeAction(TensorDictModuleBase):
    """Write a default action that turns towards, then drives along, the direction away from
    the close obstacles (module docstring).

    Args:
        lidar_slices: the observation slices of the safety lidars, each one full circle of
            bins (Safety-Gymnasium's bins start at the robot's x axis, counter-clockwise).
        drive_action: the action that drives the robot straight ``[action_dim]``.
        drive_angle: the egocentric angle (radians) the robot moves along under it.
        turn_action: the action that turns the robot in place counter-clockwise.

    Keyword Args:
        sharpness: ``p`` in ``c_b^p`` (default 8: a bin at closeness 0.92 weighs 0.51, one at
            0.5 weighs 0.004).
        align: half-width (radians) of the cone around the drive axis, forward or back, in
            which the robot drives instead of turning (default ``pi / 4``).
        observation_key: read (default ``"observation"``).
        out_key: written (default ``("cpf", "fallback_action")``).
    """

    def __init__(
        self,
        lidar_slices: Sequence[slice],
        drive_action: Sequence[float] | torch.Tensor,
        drive_angle: float,
        turn_action: Sequence[float] | torch.Tensor,
        *,
        sharpness: float = 8.0,
        align: float = math.pi / 4,
        observation_key: NestedKey = "observation",
        out_key: NestedKey = FALLBACK_ACTION_KEY,
    ) -> None:
        indices, relative, drive = drive_frame(lidar_slices, drive_action, drive_angle)
        turn = action_tensor("turn_action", turn_action)
        if drive.shape != turn.shape:
            raise ValueError(f"drive_action and turn_action must have the same width, got "
                             f"{tuple(drive.shape)} and {tuple(turn.shape)}")
        if not (isinstance(sharpness, (int, float)) and not isinstance(sharpness, bool)
                and math.isfinite(sharpness) and sharpness > 0):
            raise ValueError(f"sharpness must be a positive number, got {sharpness!r}")
        if not (isinstance(align, (int, float)) and not isinstance(align, bool)
                and 0 < align < math.pi / 2):
            raise ValueError(f"align must be in (0, pi/2) radians, got {align!r}")
        super().__init__()
        self.module = _Escape(indices, relative.to(torch.float32), drive, turn,
                              float(sharpness), float(align))
        self.in_keys = [observation_key]
        self.out_keys = [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the escape action for every row."""
        tensordict.set(self.out_keys[0], self.module(tensordict.get(self.in_keys[0])))
        return tensordict

    @classmethod
    def for_task(cls, task: str, layout, **kwargs) -> HazardEscapeAction:  # noqa: ANN001
        """The escape action of a Goal task, on its safety components of ``layout``.

        Examples:
            >>> from torchrl_cpf.envs.safety_goal_env import SafetyGoalEnv
            >>> env = SafetyGoalEnv("CarGoal1")
            >>> HazardEscapeAction.for_task("CarGoal1", env.layout).module.turn.tolist()
            [1.0, -1.0]
        """
        from torchrl_cpf.envs.task_defaults import task_defaults

        defaults = task_defaults(task)
        slices = [layout[name] for name in defaults.safety_components]
        return cls(slices, defaults.drive_action, defaults.drive_angle, defaults.turn_action,
                   **kwargs)
