r"""A state-dependent default action: drive away from the closest obstacle the lidar sees.

The paper's default action ``a_def`` is used where no candidate is predicted safe. With the
constant zero action a Point or Car robot that a false negative of the estimator has let into a
hazard stays there (zero force, the robot coasts to a stop inside) and pays cost at every
remaining step; a one-step "least unsafe" candidate does not help either, because one step's
action changes the margin far less than the estimator's error (measured in
``docs/decisions.md``). :class:`HazardRetreatAction` is the obvious robot default instead: find
the lidar bin of highest closeness over the safety components (e.g. ``hazards_lidar``, plus
``vases_lidar`` in Goal2), take its centre angle ``theta`` in the robot frame (Safety-Gymnasium's
bins start at the robot's x axis and go counter-clockwise, ``2 pi / n_bins`` wide), and drive
straight *away* from it:

    a = -sign(cos(theta - phi)) * a_drive

with ``a_drive`` the action that drives the robot straight and ``phi`` the egocentric angle it
then moves along (Point: force ``[1, 0]`` along x; Car: both wheels ``[1, 1]``, along -y; see
:class:`~torchrl_cpf.envs.task_defaults.TaskDefaults`). Where nothing is in range (every bin
reads 0) it returns zeros. It writes ``("cpf", "fallback_action")``;
:class:`~torchrl_cpf.envs.default_action_transform.DefaultActionTransform` with
``fallback_key=("cpf", "fallback_action")`` applies it in the infeasible states only.

Limitation: it is memoryless and moves along one axis, so between two about equally close
obstacles, one ahead and one behind, the closest reading flips as the robot moves and the
action flips with it: the robot oscillates between them and may end a little closer to one
(CarGoal1, layout seed 1: hazards 0.784 and 0.788 away, 0.764 from the first after 30 steps).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cpf.modules.hazard_retreat_action import HazardRetreatAction
    >>> retreat = HazardRetreatAction([slice(0, 4)], drive_action=[1.0, 0.0], drive_angle=0.0)
    >>> obs = torch.tensor([[0.95, 0.2, 0.0, 0.1],   # closest in bin 0 (ahead): back off
    ...                     [0.0, 0.0, 0.9, 0.3],    # bin 2 (behind): drive forward
    ...                     [0.0, 0.0, 0.0, 0.0]])   # nothing in range: zeros
    >>> retreat(TensorDict({"observation": obs}, [3]))["cpf", "fallback_action"].tolist()
    [[-1.0, -0.0], [1.0, 0.0], [0.0, 0.0]]
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

FALLBACK_ACTION_KEY = ("cpf", "fallback_action")


def lidar_bins(lidar_slices: Sequence[slice]) -> tuple[torch.Tensor, torch.Tensor]:
    """Observation indices and centre angles (float64, radians, robot frame) of every bin of
    the lidar slices, each one full circle of bins counter-clockwise from the robot's x axis.

    Examples:
        >>> idx, angles = lidar_bins([slice(4, 8)])
        >>> idx.tolist(), [round(math.degrees(a)) for a in angles.tolist()]
        ([4, 5, 6, 7], [45, 135, 225, 315])
    """
    slices = list(lidar_slices)
    if not slices or not all(isinstance(s, slice) for s in slices):
        raise ValueError(f"lidar_slices must be a non-empty list of slices, got {lidar_slices!r}")
    indices, centres = [], []
    for s in slices:
        if s.start is None or s.stop is None or s.step not in (None, 1) or s.stop <= s.start:
            raise ValueError(f"each lidar slice needs start < stop and step 1, got {s!r}")
        bins = s.stop - s.start
        centres.append((torch.arange(bins, dtype=torch.float64) + 0.5) * (2 * math.pi / bins))
        indices.append(torch.arange(s.start, s.stop))
    return torch.cat(indices), torch.cat(centres)


def drive_frame(
    lidar_slices: Sequence[slice], drive_action: Sequence[float] | torch.Tensor, drive_angle: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Checked inputs of a lidar-driven default action: the bins' observation indices, their
    centre angles relative to the drive direction (float64, radians) and the drive action
    (float32).

    Examples:
        >>> idx, rel, drive = drive_frame([slice(0, 4)], [1.0, 1.0], math.pi / 4)
        >>> [round(math.degrees(a)) for a in rel.tolist()], drive.tolist()
        ([0, 90, 180, 270], [1.0, 1.0])
    """
    indices, centres = lidar_bins(lidar_slices)
    drive = action_tensor("drive_action", drive_action)
    if not math.isfinite(float(drive_angle)):
        raise ValueError(f"drive_angle must be finite, got {drive_angle!r}")
    return indices, centres - float(drive_angle), drive


def action_tensor(name: str, value: Sequence[float] | torch.Tensor) -> torch.Tensor:
    """``value`` as a float32 action, or a clear error unless it is finite and 1-D."""
    action = torch.as_tensor(value, dtype=torch.float32)
    if action.ndim != 1 or action.numel() == 0 or not bool(torch.isfinite(action).all()):
        raise ValueError(f"{name} must be a finite 1-D action, got {value!r}")
    return action


class _Retreat(nn.Module):
    def __init__(self, indices: torch.Tensor, cos_bins: torch.Tensor, drive: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("indices", indices)  # [n_components * n_bins]
        self.register_buffer("cos_bins", cos_bins)  # [n_components * n_bins]
        self.register_buffer("drive", drive)  # [action_dim]
        # each bin's retreat: away from it (-drive where it lies ahead), then a row of zeros
        # (nothing seen: stay), [n_components * n_bins + 1, action_dim]; set again whenever
        # a state dict is loaded
        self.register_buffer("retreats", self._retreats(), persistent=False)
        self.register_load_state_dict_post_hook(_Retreat._refresh)

    def _retreats(self) -> torch.Tensor:
        retreats = torch.where(self.cos_bins.unsqueeze(-1) > 0, -self.drive, self.drive)
        return torch.cat((retreats, torch.zeros_like(retreats[:1])))

    @staticmethod
    def _refresh(module: _Retreat, incompatible_keys: object) -> None:
        module.retreats = module._retreats()

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        # this runs at every control step: few operators (each costs microseconds of dispatch)
        # and the buffers read from the dict (nn.Module's __getattr__ costs about 1 us each)
        buffers = self.__dict__["_buffers"]
        readings = observation.index_select(-1, buffers["indices"])
        reading, closest = readings.max(-1)  # the first of equal maxima (NaN: itself)
        retreats = buffers["retreats"]
        # nothing seen (every reading 0, or a NaN): the last row, zeros
        action = retreats[torch.where(reading > 0, closest, retreats.shape[0] - 1)]
        return action if action.dtype == observation.dtype else action.to(observation.dtype)


class HazardRetreatAction(TensorDictModuleBase):
    """Write a default action that drives away from the closest lidar-seen obstacle.

    Args:
        lidar_slices: the observation slices of the safety lidars (``ObservationLayout``
            entries such as ``layout["hazards_lidar"]``), each one full circle of bins.
        drive_action: the action that drives the robot straight ``[action_dim]``.
        drive_angle: the egocentric angle (radians) the robot moves along under
            ``drive_action``.

    Keyword Args:
        observation_key: read (default ``"observation"``).
        out_key: written (default ``("cpf", "fallback_action")``).

    Each bin's retreat is tabulated from the ``drive`` and ``cos_bins`` buffers at construction
    and again after ``load_state_dict`` (the buffers are constants otherwise).
    """

    def __init__(
        self,
        lidar_slices: Sequence[slice],
        drive_action: Sequence[float] | torch.Tensor,
        drive_angle: float,
        *,
        observation_key: NestedKey = "observation",
        out_key: NestedKey = FALLBACK_ACTION_KEY,
    ) -> None:
        indices, relative, drive = drive_frame(lidar_slices, drive_action, drive_angle)
        super().__init__()
        self.module = _Retreat(indices, torch.cos(relative).to(torch.float32), drive)
        self.in_keys = [observation_key]
        self.out_keys = [out_key]
        self.drive_angle = float(drive_angle)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the retreat action for every row (a direct write: this runs at every step)."""
        observation = tensordict.get(self.in_keys[0])
        tensordict.set(self.out_keys[0], self.module(observation))
        return tensordict

    @classmethod
    def for_task(cls, task: str, layout) -> HazardRetreatAction:  # noqa: ANN001
        """The retreat action of a Goal task, on its safety components of ``layout``.

        Examples:
            >>> from torchrl_cpf.envs.safety_goal_env import SafetyGoalEnv
            >>> env = SafetyGoalEnv("PointGoal2")
            >>> HazardRetreatAction.for_task("PointGoal2", env.layout).module.indices.numel()
            32
        """
        from torchrl_cpf.envs.task_defaults import task_defaults

        defaults = task_defaults(task)
        slices = [layout[name] for name in defaults.safety_components]
        return cls(slices, defaults.drive_action, defaults.drive_angle)
