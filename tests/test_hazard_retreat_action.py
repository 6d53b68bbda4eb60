from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_cpf.envs.safety_goal_env import SafetyGoalEnv
from torchrl_cpf.envs.task_defaults import task_defaults
from torchrl_cpf.modules.hazard_retreat_action import FALLBACK_ACTION_KEY, HazardRetreatAction


def retreat_of(observation: torch.Tensor, module: HazardRetreatAction) -> torch.Tensor:
    return module(TensorDict({"observation": observation}, observation.shape[:-1]))[
        FALLBACK_ACTION_KEY
    ]


@pytest.mark.parametrize("drive_angle", [0.0, -math.pi / 2, 1.0])
def test_every_bin_against_the_bin_centre_geometry(drive_angle):
    bins = 16
    module = HazardRetreatAction([slice(2, 2 + bins)], [1.0, 0.5], drive_angle)
    for b in range(bins):
        obs = torch.zeros(2 + bins)
        obs[2 + b] = 0.9
        obs[2 + (b + 1) % bins] = 0.4  # an alias reading next to it does not change the bin
        centre = (b + 0.5) * 2 * math.pi / bins
        ahead = math.cos(centre - drive_angle) > 0
        expected = torch.tensor([1.0, 0.5]) * (-1.0 if ahead else 1.0)
        assert torch.equal(retreat_of(obs, module), expected), b


def test_closest_reading_over_several_lidars_and_nothing_seen():
    module = HazardRetreatAction([slice(0, 4), slice(4, 8)], [1.0, 1.0], 0.0)
    obs = torch.zeros(3, 8)
    obs[0, 0], obs[0, 6] = 0.5, 0.8  # the vase lidar's bin 2 (behind) is closer
    obs[1, 0], obs[1, 6] = 0.9, 0.8  # the hazard ahead is closer
    actions = retreat_of(obs, module)
    assert actions.tolist() == [[1.0, 1.0], [-1.0, -1.0], [0.0, 0.0]]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ties_and_nan_readings_against_a_row_by_row_rule(dtype):
    """Equal closest readings take the first bin; a NaN reading is the closest (as argmax) and
    gives no retreat (NaN > 0 is false); no reading: stay. Checked against the rule applied
    bin by bin in Python, on readings rounded to quarters (many ties)."""
    bins, drive = 8, torch.tensor([1.0, -0.5])
    module = HazardRetreatAction([slice(1, 1 + bins)], drive, 0.3)
    generator = torch.Generator().manual_seed(4)
    obs = (torch.rand(400, 1 + bins, generator=generator) * 4).round() / 4
    obs[torch.rand(obs.shape, generator=generator) < 0.3] = 0.0
    obs[::37, 3] = math.nan
    obs = obs.to(dtype)
    actions = retreat_of(obs, module)
    assert actions.dtype == dtype
    for row, observation in enumerate(obs.tolist()):
        readings = observation[1:]
        nan = [b for b, r in enumerate(readings) if math.isnan(r)]
        closest = nan[0] if nan else max(range(bins), key=lambda b: (readings[b], -b))
        reading = readings[closest]
        ahead = math.cos((closest + 0.5) * 2 * math.pi / bins - 0.3) > 0
        expected = ([0.0, 0.0] if not reading > 0
                    else (-drive if ahead else drive).tolist())
        assert actions[row].tolist() == expected, row


@pytest.mark.parametrize("task", ["PointGoal1", "CarGoal1"])
def test_retreat_moves_away_from_the_closest_hazard_on_the_real_env(task):
    """Drive with the retreat action for 30 steps: the distance to the hazard that was closest at
    the start grows (geometry from the simulator itself, independent of the lidar).

    Layouts where a second hazard is about as close (within 5 cm) are left out: there the
    closest one flips between the two as the agent moves along its one drive axis, and the
    action retreats from whichever is closer now (CarGoal1 seed 1: hazards at 0.784 and 0.788
    ahead and behind; the agent oscillates between them and ends 0.764 from the first)."""
    env = SafetyGoalEnv(task)
    module = HazardRetreatAction.for_task(task, env.layout)
    grown = tested = 0
    for seed in range(8):
        td = env.reset(seed=seed)
        inner = env._env.unwrapped.task
        hazards = np.asarray(inner.hazards.pos)[:, :2]
        start = np.linalg.norm(hazards - inner.agent.pos[:2], axis=1)
        nearest = int(start.argmin())
        if td["observation"][env.layout["hazards_lidar"]].max() == 0:
            continue
        if np.sort(start)[1] - start[nearest] < 0.05:
            continue
        tested += 1
        for _ in range(30):
            td["action"] = retreat_of(td["observation"], module)
            td = env.step(td)["next"]
        end = np.linalg.norm(hazards[nearest] - inner.agent.pos[:2])
        grown += int(end > start[nearest])
        assert end > start[nearest] - 1e-3, (seed, start[nearest], end)
    assert tested >= 6 and grown == tested, (tested, grown)


def test_task_defaults_drive_geometry():
    assert task_defaults("PointGoal2").drive_action == (1.0, 0.0)
    assert task_defaults("PointGoal2").drive_angle == 0.0
    assert task_defaults("CarGoal1").drive_action == (1.0, 1.0)
    assert task_defaults("CarGoal1").drive_angle == pytest.approx(-math.pi / 2)


@pytest.mark.parametrize(
    "args, match",
    [
        (([], [1.0, 0.0], 0.0), "non-empty list of slices"),
        (([slice(3, 1)], [1.0, 0.0], 0.0), "start < stop"),
        (([slice(0, 4, 2)], [1.0, 0.0], 0.0), "step 1"),
        (([slice(0, 4)], [float("nan"), 0.0], 0.0), "drive_action must be a finite"),
        (([slice(0, 4)], [1.0, 0.0], float("inf")), "drive_angle must be finite"),
    ],
)
def test_constructor_errors(args, match):
    with pytest.raises(ValueError, match=match):
        HazardRetreatAction(*args)


def test_a_loaded_state_dict_sets_the_retreat_table_again():
    """The per-bin retreats are tabulated from the buffers: loading another module's state
    (here another drive action, inside a parent module) retreats as that module does (found
    by the session-28 review: the table kept the constructor's drive)."""
    a = HazardRetreatAction([slice(0, 4)], [1.0, 0.0], 0.0)
    b = HazardRetreatAction([slice(0, 4)], [0.5, 0.5], 0.0)
    parent_a, parent_b = torch.nn.ModuleList([a]), torch.nn.ModuleList([b])
    parent_a.load_state_dict(parent_b.state_dict())
    obs = torch.tensor([[0.9, 0.0, 0.0, 0.0], [0.0, 0.0, 0.7, 0.0]])
    assert torch.equal(retreat_of(obs, a), retreat_of(obs, b))
    assert retreat_of(obs, a).tolist() == [[-0.5, -0.5], [0.5, 0.5]]
