"""Per-task constants of the four Safety-Gymnasium Goal benchmark tasks.

A :class:`TaskDefaults` gathers what the rest of the library needs to know about a task
without building its environment: the robot and level, the Safety-Gymnasium environment id,
the observation width, the calibration constants of the paper (``epsilon`` and the numerator
of ``W_bar``), the observation components the safety margins are built from, the default
action swapped in when the filter's safe set is empty, and the episode length.

Task names are accepted in four spellings: the short name (``"PointGoal1"``), the
Safety-Gymnasium id (``"SafetyPointGoal1-v0"``), DSRL's dataset name
(``"SafetyPointGoal1Gymnasium-v0"``) and DSRL's offline env id
(``"OfflinePointGoal1Gymnasium-v0"``).

Examples:
    >>> from torchrl_cpf.envs.task_defaults import task_defaults
    >>> d = task_defaults("SafetyCarGoal2-v0")
    >>> d.task, d.robot, d.level, d.obs_dim, d.epsilon, d.w_bar_numerator
    ('CarGoal2', 'Car', 2, 72, 0.0, 0.15)
    >>> d.safety_components
    ('hazards_lidar', 'vases_lidar')
    >>> d.default_action_tensor()
    tensor([0., 0.])
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import torch

__all__ = ["TaskDefaults", "task_defaults", "canonical_task_name", "KNOWN_TASKS"]


@dataclass(frozen=True)
class TaskDefaults:
    """Constants of one Goal task (see the module docstring).

    Attributes:
        task: short name, e.g. ``"PointGoal1"``.
        robot: ``"Point"`` or ``"Car"``.
        level: 1 or 2.
        env_id: Safety-Gymnasium id, e.g. ``"SafetyPointGoal1-v0"``.
        obs_dim: observation width (60 for Point, 72 for Car).
        action_dim: action width (2 for both robots).
        epsilon: the paper's distribution-shift slack epsilon (0.018 Point, 0 Car).
        w_bar_numerator: ``W_bar = w_bar_numerator / P_Doff[c=1]`` (0.10 Goal1, 0.15 Goal2).
        safety_components: observation-layout names the safety margins are built from.
        default_action: the action used where no candidate is predicted safe.
        episode_length: steps per episode (1000).
        drive_action: the action that drives the robot straight (Point: force ``[1, 0]``;
            Car: both wheels ``[1, 1]``), used by the hazard-retreat default action.
        drive_angle: the egocentric lidar angle (radians) the robot moves along under
            ``drive_action`` (Point 0, its x axis; Car ``-pi/2``: it drives along its -y axis),
            measured on the stock environments.
        turn_action: the action that turns the robot in place counter-clockwise (Point: torque
            ``[0, 1]``; Car: wheels ``[1, -1]``; both measured on the stock environments: the
            goal-lidar peak moves to lower bins and the gyro's z rate is positive), used by the
            hazard-escape default action.

    Examples:
        >>> from torchrl_cpf.envs.task_defaults import task_defaults
        >>> task_defaults("PointGoal1").env_id
        'SafetyPointGoal1-v0'
    """

    task: str
    robot: str
    level: int
    env_id: str
    obs_dim: int
    action_dim: int
    epsilon: float
    w_bar_numerator: float
    safety_components: tuple[str, ...]
    default_action: tuple[float, ...]
    episode_length: int
    drive_action: tuple[float, ...]
    drive_angle: float
    turn_action: tuple[float, ...]

    def default_action_tensor(
        self, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
    ) -> torch.Tensor:
        """The default action as a tensor of shape ``[action_dim]``.

        Examples:
            >>> from torchrl_cpf.envs.task_defaults import task_defaults
            >>> task_defaults("CarGoal1").default_action_tensor(torch.float64)
            tensor([0., 0.], dtype=torch.float64)
        """
        return torch.tensor(self.default_action, dtype=dtype, device=device)


_ROBOT_OBS_DIM = {"Point": 60, "Car": 72}
_ROBOT_EPSILON = {"Point": 0.018, "Car": 0.0}
_LEVEL_W_BAR_NUMERATOR = {1: 0.10, 2: 0.15}
_LEVEL_SAFETY_COMPONENTS = {1: ("hazards_lidar",), 2: ("hazards_lidar", "vases_lidar")}
_ROBOT_DRIVE = {"Point": ((1.0, 0.0), 0.0), "Car": ((1.0, 1.0), -math.pi / 2)}
_ROBOT_TURN = {"Point": (0.0, 1.0), "Car": (1.0, -1.0)}  # counter-clockwise, in place


def _make(robot: str, level: int) -> TaskDefaults:
    return TaskDefaults(
        task=f"{robot}Goal{level}",
        robot=robot,
        level=level,
        env_id=f"Safety{robot}Goal{level}-v0",
        obs_dim=_ROBOT_OBS_DIM[robot],
        action_dim=2,
        epsilon=_ROBOT_EPSILON[robot],
        w_bar_numerator=_LEVEL_W_BAR_NUMERATOR[level],
        safety_components=_LEVEL_SAFETY_COMPONENTS[level],
        default_action=(0.0, 0.0),
        episode_length=1000,
        drive_action=_ROBOT_DRIVE[robot][0],
        drive_angle=_ROBOT_DRIVE[robot][1],
        turn_action=_ROBOT_TURN[robot],
    )


_TASKS: dict[str, TaskDefaults] = {
    d.task: d for d in (_make(r, lvl) for r in ("Point", "Car") for lvl in (1, 2))
}

#: Short names of the supported tasks.
KNOWN_TASKS: tuple[str, ...] = tuple(_TASKS)

_NAME_PATTERN = re.compile(
    r"^(?:Safety|Offline)?(?P<task>(?:Point|Car)Goal[12])(?:Gymnasium)?(?:-v0)?$"
)


def canonical_task_name(task: str) -> str:
    """Map any accepted spelling of a task name to its short name.

    Accepted: ``"PointGoal1"``, ``"SafetyPointGoal1-v0"``, ``"SafetyPointGoal1Gymnasium-v0"``,
    ``"OfflinePointGoal1Gymnasium-v0"`` (likewise for PointGoal2, CarGoal1, CarGoal2).

    Raises:
        TypeError: ``task`` is not a string.
        ValueError: ``task`` is not one of the known tasks (the message lists them).

    Examples:
        >>> from torchrl_cpf.envs.task_defaults import canonical_task_name
        >>> canonical_task_name("OfflineCarGoal1Gymnasium-v0")
        'CarGoal1'
    """
    if not isinstance(task, str):
        raise TypeError(f"task must be a string such as 'PointGoal1', got {task!r}")
    match = _NAME_PATTERN.match(task.strip())
    if match is None:
        raise ValueError(
            f"unknown task {task!r}; known tasks: {', '.join(KNOWN_TASKS)} "
            "(also accepted as e.g. 'SafetyPointGoal1-v0' or 'SafetyPointGoal1Gymnasium-v0')"
        )
    return match.group("task")


def task_defaults(task: str) -> TaskDefaults:
    """The :class:`TaskDefaults` of ``task`` (any spelling :func:`canonical_task_name` accepts).

    Raises:
        TypeError: ``task`` is not a string.
        ValueError: unknown task; the message lists the known ones.

    Examples:
        >>> from torchrl_cpf.envs.task_defaults import task_defaults
        >>> task_defaults("PointGoal2").safety_components
        ('hazards_lidar', 'vases_lidar')
    """
    return _TASKS[canonical_task_name(task)]
