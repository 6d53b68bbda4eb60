from __future__ import annotations

import statistics
import time

import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_cpf.envs.make_env import make_env
from torchrl_cpf.envs.observation_layout import ObservationLayout
from torchrl_cpf.envs.safety_goal_env import SafetyGoalEnv


def _fixed_actions(n: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(n, 2, generator=torch.Generator().manual_seed(seed)) * 2 - 1


class _Replay:
    def __init__(self, actions: torch.Tensor) -> None:
        self.actions, self.i = actions, 0

    def __call__(self, td):  # noqa: ANN001, ANN204
        td.set("action", self.actions[self.i % len(self.actions)])
        self.i += 1
        return td


@pytest.mark.parametrize(
    "task,obs_dim", [("PointGoal1", 60), ("PointGoal2", 60), ("CarGoal1", 72), ("CarGoal2", 72)]
)
def test_specs_and_keys(task: str, obs_dim: int) -> None:
    env = make_env(task, seed=0)
    check_env_specs(env)
    td = env.rollout(20)
    assert td["observation"].shape == (20, obs_dim) and td["observation"].dtype == torch.float32
    assert td["action"].shape == (20, 2)
    assert env.action_spec.space.low.eq(-1).all() and env.action_spec.space.high.eq(1).all()
    cost = td["next", "cost"]
    assert cost.shape == (20, 1) and cost.dtype == torch.float32
    assert set(cost.unique().tolist()) <= {0.0, 1.0}
    assert env.max_episode_steps == 1000


def test_layout_read_from_env_matches_dict_observation() -> None:
    env = SafetyGoalEnv("PointGoal2", seed=3)
    flat = env.reset()["observation"]
    task = env.builder.task
    task.observation_flatten = False
    try:
        parts = type(task).obs(task)  # the stock method, unflattened
    finally:
        task.observation_flatten = True
    assert set(parts) == set(env.layout)
    for name, value in parts.items():
        torch.testing.assert_close(
            env.layout.select(flat, name), torch.as_tensor(value, dtype=torch.float32).flatten()
        )
    assert env.layout["hazards_lidar"].stop - env.layout["hazards_lidar"].start == 16
    assert "vases_lidar" in env.layout


@pytest.mark.parametrize("task", ["PointGoal1", "CarGoal2"])
def test_fast_env_reproduces_stock_configuration(task: str) -> None:
    """Same seed and actions: identical observations, rewards, costs across resets."""
    fast = SafetyGoalEnv(task, seed=11)
    stock = SafetyGoalEnv(task, seed=11, fast_reset=False, fast_observations=False)
    actions = _fixed_actions(1000)
    for episode in range(2):  # the second episode checks the post-reset random stream too
        steps = 1000 if episode == 0 else 150
        a = fast.rollout(steps, _Replay(actions), break_when_any_done=False)
        b = stock.rollout(steps, _Replay(actions), break_when_any_done=False)
        for key in ["observation", ("next", "observation"), ("next", "reward"), ("next", "cost"),
                    ("next", "done")]:
            assert torch.equal(a[key], b[key]), (episode, key)


def test_fast_reset_is_fast_and_stock_is_not() -> None:
    env = SafetyGoalEnv("PointGoal1", seed=0)
    env.reset()
    times = []
    for _ in range(7):
        start = time.perf_counter()
        env.reset()
        times.append(time.perf_counter() - start)
    # the benchmark measures ~8 ms here; 100 ms catches a regression to the 1.2 s stock reset
    assert statistics.median(times) < 0.1


def test_reward_sum_and_serial_env() -> None:
    env = make_env("PointGoal1", seed=0, num_envs=2, episode_returns=True)
    assert isinstance(env.base_env, SerialEnv)
    td = env.rollout(30)
    assert td.shape == (2, 30)
    torch.testing.assert_close(td["next", "episode_cost"][:, -1], td["next", "cost"].sum(1))
    torch.testing.assert_close(td["next", "episode_reward"][:, -1], td["next", "reward"].sum(1))
    # worker i is seeded with seed + i: different layouts
    assert not torch.equal(td["observation"][0, 0], td["observation"][1, 0])


def test_parallel_env() -> None:
    env = make_env("CarGoal1", seed=0, num_envs=2, parallel=True)
    try:
        assert isinstance(env, ParallelEnv)
        check_env_specs(env)
        td = env.rollout(10)
        assert td["next", "cost"].shape == (2, 10, 1)
    finally:
        env.close()


def test_seeded_reset_is_deterministic() -> None:
    a = SafetyGoalEnv("CarGoal1", seed=5).reset()["observation"]
    b = SafetyGoalEnv("CarGoal1", seed=5).reset()["observation"]
    c = SafetyGoalEnv("CarGoal1", seed=6).reset()["observation"]
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_bad_input_errors() -> None:
    with pytest.raises(ValueError, match="unknown task 'PointGoal3'"):
        make_env("PointGoal3")
    with pytest.raises(ValueError, match="num_envs must be >= 1, got 0"):
        make_env("PointGoal1", num_envs=0)
    env = SafetyGoalEnv("PointGoal1", seed=0)
    env.reset()
    with pytest.raises(ValueError, match=r"action has shape \(3,\)"):
        env._step(env.reset().set("action", torch.zeros(3)))


def test_observation_layout_errors() -> None:
    with pytest.raises(ValueError, match="contiguous"):
        ObservationLayout({"a": slice(0, 3), "b": slice(4, 6)})
    layout = ObservationLayout({"a": slice(0, 3)})
    with pytest.raises(KeyError, match="no observation component named 'hazards_lidar'"):
        layout["hazards_lidar"]
    with pytest.raises(ValueError, match="width 5"):
        layout.select(torch.zeros(5), "a")
