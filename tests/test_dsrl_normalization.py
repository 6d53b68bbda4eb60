from __future__ import annotations

import math

import pytest
import torch

from torchrl_cpf.envs.task_defaults import KNOWN_TASKS
from torchrl_cpf.evaluation.dsrl_normalization import (
    DSRLReference,
    dsrl_reference,
    normalized_cost,
    normalized_reward,
    satisfied,
)

# The design's rounded reference values: (max reward, min reward, max episode cost).
DESIGN_VALUES = {
    "PointGoal1": (30.07, 0.012, 100.0),
    "PointGoal2": (27.72, 0.0026, 200.0),
    "CarGoal1": (39.91, 0.012, 120.0),
    "CarGoal2": (28.90, 0.0010, 200.0),
}


@pytest.mark.parametrize("task", sorted(DESIGN_VALUES))
def test_references_round_to_the_design_values(task):
    ref = dsrl_reference(task)
    rmax, rmin, cmax = DESIGN_VALUES[task]
    assert isinstance(ref, DSRLReference) and ref.task == task
    assert ref.max_episode_reward == pytest.approx(rmax, abs=0.005)
    assert ref.min_episode_reward == pytest.approx(rmin, rel=0.05)
    assert ref.max_episode_cost == cmax


def test_every_known_task_has_a_reference():
    assert {dsrl_reference(t).task for t in KNOWN_TASKS} == set(KNOWN_TASKS)
    assert dsrl_reference("SafetyCarGoal2-v0") is dsrl_reference("CarGoal2")


@pytest.mark.parametrize("task", sorted(DESIGN_VALUES))
def test_normalized_reward_is_the_affine_map_fixing_min_and_max(task):
    ref = dsrl_reference(task)
    assert normalized_reward(task, ref.min_episode_reward) == pytest.approx(0.0, abs=1e-12)
    assert normalized_reward(task, ref.max_episode_reward) == pytest.approx(1.0, abs=1e-12)
    mid = 0.5 * (ref.min_episode_reward + ref.max_episode_reward)
    assert normalized_reward(task, mid) == pytest.approx(0.5, abs=1e-12)
    # hand computation with the design's rounded values (they agree to ~1e-3)
    rmax, rmin, _ = DESIGN_VALUES[task]
    assert normalized_reward(task, 12.0) == pytest.approx((12.0 - rmin) / (rmax - rmin), rel=2e-3)


def test_normalized_reward_tensor_keeps_type_and_shape():
    ref = dsrl_reference("PointGoal2")
    r = torch.tensor([[ref.min_episode_reward, ref.max_episode_reward]], dtype=torch.float64)
    out = normalized_reward("PointGoal2", r)
    assert isinstance(out, torch.Tensor) and out.shape == (1, 2)
    torch.testing.assert_close(out, torch.tensor([[0.0, 1.0]], dtype=torch.float64))


def test_normalized_cost_and_satisfied():
    assert normalized_cost(20.0, 0.02) == pytest.approx(1.0)
    assert normalized_cost(0.0, 0.08) == 0.0
    assert normalized_cost(25.0, 0.05, horizon=100) == pytest.approx(5.0)
    costs = torch.tensor([0.0, 39.0, 40.0, 41.0])
    torch.testing.assert_close(normalized_cost(costs, 0.04), costs / 40.0)
    assert satisfied(costs, 0.04).tolist() == [True, True, True, False]
    # the boundary C == horizon * delta is satisfied for every delta on a grid
    for k in range(1, 101):
        delta = k / 100
        assert satisfied(1000 * delta, delta)
        assert not satisfied(math.nextafter(1000 * delta, math.inf), delta)
    assert satisfied(3, 0.003) is True


def test_unknown_task_lists_known():
    with pytest.raises(ValueError) as info:
        normalized_reward("PointButton1", 1.0)
    assert "'PointButton1'" in str(info.value)
    for known in KNOWN_TASKS:
        assert known in str(info.value)


@pytest.mark.parametrize("delta", [0.0, -0.1, 1.5, math.nan])
def test_bad_delta(delta):
    with pytest.raises(ValueError, match="delta"):
        normalized_cost(1.0, delta)


@pytest.mark.parametrize(
    "call, error, text",
    [
        (lambda: normalized_cost(1.0, 0.1, horizon=0), ValueError, "horizon"),
        (lambda: normalized_cost(1.0, 0.1, horizon=10.5), TypeError, "horizon"),
        (lambda: normalized_cost(-1.0, 0.1), ValueError, "non-negative"),
        (lambda: normalized_cost(torch.tensor([1.0, -2.0]), 0.1), ValueError, "non-negative"),
        (lambda: normalized_cost(math.inf, 0.1), ValueError, "finite"),
        (lambda: normalized_cost("3", 0.1), TypeError, "'3'"),
        (lambda: normalized_cost(1.0, "0.1"), TypeError, "'0.1'"),
        (lambda: normalized_reward("PointGoal1", torch.tensor([1.0, math.nan])), ValueError, "nan"),
        (lambda: normalized_reward("PointGoal1", torch.tensor([1, 2])), TypeError, "int64"),
        (lambda: satisfied(True, 0.1), TypeError, "True"),
    ],
)
def test_bad_inputs(call, error, text):
    with pytest.raises(error, match=text):
        call()
