"""HazardEscapeAction against a brute-force angle computation, and on the simulator."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_cpf.modules.hazard_escape_action import HazardEscapeAction

DRIVE, TURN = torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0])


def brute_force(readings: list[float], drive_angle: float, sharpness: float,
                align: float) -> torch.Tensor:
    """The module docstring's rule, with explicit angles."""
    n = len(readings)
    vx = -sum(c**sharpness * math.cos((b + 0.5) * 2 * math.pi / n) for b, c in enumerate(readings))
    vy = -sum(c**sharpness * math.sin((b + 0.5) * 2 * math.pi / n) for b, c in enumerate(readings))
    if max(readings) <= 0 or math.hypot(vx, vy) == 0:
        return torch.zeros(2)
    delta = math.atan2(vy, vx) - drive_angle
    delta = math.atan2(math.sin(delta), math.cos(delta))  # wrapped to (-pi, pi]
    if abs(delta) <= align:
        return DRIVE
    if abs(delta) >= math.pi - align:
        return -DRIVE
    rotation = delta if abs(delta) < math.pi / 2 else delta - math.copysign(math.pi, delta)
    closest = max(range(n), key=lambda b: readings[b])  # first maximal bin, as argmax
    ahead = math.cos((closest + 0.5) * 2 * math.pi / n - drive_angle) > 0
    return ((-DRIVE if ahead else DRIVE) + (TURN if rotation > 0 else -TURN)).clamp(-1, 1)


@pytest.mark.parametrize("drive_angle", [0.0, -math.pi / 2, 1.0])
@pytest.mark.parametrize("sharpness, align", [(8.0, math.pi / 4), (2.0, 0.3)])
def test_matches_the_brute_force(drive_angle, sharpness, align):
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(300, 16, generator=g) * (torch.rand(300, 16, generator=g) < 0.2)
    escape = HazardEscapeAction([slice(0, 16)], DRIVE, drive_angle, TURN, sharpness=sharpness,
                                align=align)
    out = escape(TensorDict({"observation": obs}, [300]))["cpf", "fallback_action"]
    expected = torch.stack([brute_force(row.tolist(), drive_angle, sharpness, align)
                            for row in obs])
    assert torch.equal(out.abs(), expected.abs()) and torch.equal(out.sign(), expected.sign())
    kinds = {tuple(a.tolist()) for a in expected}
    assert len(kinds) == 7  # forward, reverse, four back-or-forward-and-turn, zeros


def test_two_components_are_one_circle_each():
    escape = HazardEscapeAction([slice(0, 8), slice(8, 16)], DRIVE, 0.0, TURN)
    obs = torch.zeros(1, 16)
    obs[0, 8] = 0.9  # the second component's bin 0 (ahead): reverse
    out = escape(TensorDict({"observation": obs}, [1]))["cpf", "fallback_action"]
    assert out.tolist() == [[-1.0, -0.0]]


def test_clear_errors():
    with pytest.raises(ValueError, match="non-empty list of slices"):
        HazardEscapeAction([], DRIVE, 0.0, TURN)
    with pytest.raises(ValueError, match="start < stop"):
        HazardEscapeAction([slice(4, 2)], DRIVE, 0.0, TURN)
    with pytest.raises(ValueError, match="turn_action must be a finite 1-D action"):
        HazardEscapeAction([slice(0, 4)], DRIVE, 0.0, [float("nan"), 1.0])
    with pytest.raises(ValueError, match="same width"):
        HazardEscapeAction([slice(0, 4)], DRIVE, 0.0, [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="sharpness must be a positive number"):
        HazardEscapeAction([slice(0, 4)], DRIVE, 0.0, TURN, sharpness=0)
    with pytest.raises(ValueError, match=r"align must be in \(0, pi/2\)"):
        HazardEscapeAction([slice(0, 4)], DRIVE, 0.0, TURN, align=2.0)
    with pytest.raises(ValueError, match="drive_angle must be finite"):
        HazardEscapeAction([slice(0, 4)], DRIVE, math.inf, TURN)


@pytest.mark.parametrize("task", ["PointGoal1", "CarGoal1"])
def test_turn_action_turns_counter_clockwise_on_the_simulator(task):
    """The measured convention: under turn_action the goal's lidar peak moves to lower bins."""
    from torchrl_cpf.envs.safety_goal_env import SafetyGoalEnv
    from torchrl_cpf.envs.task_defaults import task_defaults

    env = SafetyGoalEnv(task)
    goal = env.layout["goal_lidar"]
    td = env.reset()
    start = int(td["observation"][goal].argmax())
    turn = torch.tensor(task_defaults(task).turn_action)
    for _ in range(20):
        td = env.step(td.set("action", turn))["next"]
    moved = (int(td["observation"][goal].argmax()) - start) % 16
    assert 8 < moved < 16  # the peak went clockwise in the robot frame: the robot turned CCW
    assert float(td["observation"][env.layout["gyro"]][2]) > 0  # positive yaw rate
