from __future__ import annotations

import dataclasses
import warnings

import pytest
import torch

from torchrl_cpf.envs.task_defaults import (
    KNOWN_TASKS,
    TaskDefaults,
    canonical_task_name,
    task_defaults,
)


def _safety_gymnasium():
    from torchrl_cpf.envs.safety_gymnasium_compat import import_safety_gymnasium

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return import_safety_gymnasium()


def test_known_tasks_are_the_four_goal_tasks():
    assert set(KNOWN_TASKS) == {"PointGoal1", "PointGoal2", "CarGoal1", "CarGoal2"}


@pytest.mark.parametrize("task", ["PointGoal1", "PointGoal2", "CarGoal1", "CarGoal2"])
def test_defaults_match_the_real_environment(task):
    """obs width, action width, episode length and constrained obstacles read off the env."""
    d = task_defaults(task)
    env = _safety_gymnasium().make(d.env_id)
    try:
        assert d.obs_dim == env.observation_space.shape[0]
        assert d.action_dim == env.action_space.shape[0] == len(d.default_action)
        assert d.episode_length == env.spec.max_episode_steps
        observed = set(env.unwrapped.task.obs_info.obs_space_dict)
        constrained = {
            f"{o.name}_lidar" for o in env.unwrapped.task._obstacles if o.is_constrained
        }
        assert set(d.safety_components) == constrained
        assert set(d.safety_components) <= observed
        assert f"{d.robot.lower()}" in type(env.unwrapped.task.agent).__name__.lower()
    finally:
        env.close()


@pytest.mark.parametrize(
    "task, robot, level, epsilon, w_num",
    [
        ("PointGoal1", "Point", 1, 0.018, 0.10),
        ("PointGoal2", "Point", 2, 0.018, 0.15),
        ("CarGoal1", "Car", 1, 0.0, 0.10),
        ("CarGoal2", "Car", 2, 0.0, 0.15),
    ],
)
def test_paper_constants(task, robot, level, epsilon, w_num):
    d = task_defaults(task)
    assert (d.task, d.robot, d.level) == (task, robot, level)
    assert d.env_id == f"Safety{task}-v0"
    assert d.epsilon == epsilon and d.w_bar_numerator == w_num
    assert torch.equal(d.default_action_tensor(), torch.zeros(2))


@pytest.mark.parametrize(
    "name",
    ["CarGoal2", "SafetyCarGoal2-v0", "SafetyCarGoal2Gymnasium-v0", "OfflineCarGoal2Gymnasium-v0"],
)
def test_every_spelling_maps_to_the_same_defaults(name):
    assert canonical_task_name(name) == "CarGoal2"
    assert task_defaults(name) is task_defaults("CarGoal2")


def test_frozen():
    d = task_defaults("PointGoal1")
    assert isinstance(d, TaskDefaults)
    with pytest.raises(dataclasses.FrozenInstanceError):
        d.epsilon = 0.5  # type: ignore[misc]


@pytest.mark.parametrize("bad", ["PointGoal3", "pointgoal1", "SafetyPointButton1-v0", ""])
def test_unknown_task_lists_known_tasks(bad):
    with pytest.raises(ValueError) as info:
        task_defaults(bad)
    message = str(info.value)
    assert repr(bad) in message
    for known in KNOWN_TASKS:
        assert known in message


def test_non_string_task():
    with pytest.raises(TypeError, match="42"):
        task_defaults(42)  # type: ignore[arg-type]
