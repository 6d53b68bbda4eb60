from __future__ import annotations

import statistics
import time

import numpy as np
import pytest
import torch
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_cpf.envs.make_env import make_env
from torchrl_cpf.envs.observation_layout import ObservationLayout
from torchrl_cpf.envs.fast_goal_task import FastGoalTask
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
    stock = SafetyGoalEnv(
        task, seed=11, fast_reset=False, fast_observations=False, fast_reward_cost=False
    )
    actions = _fixed_actions(1000)
    for episode in range(2):  # the second episode checks the post-reset random stream too
        steps = 1000 if episode == 0 else 150
        a = fast.rollout(steps, _Replay(actions), break_when_any_done=False)
        b = stock.rollout(steps, _Replay(actions), break_when_any_done=False)
        for key in ["observation", ("next", "observation"), ("next", "reward"), ("next", "cost"),
                    ("next", "done")]:
            assert torch.equal(a[key], b[key]), (episode, key)


def _steer_to_goal(task) -> np.ndarray:  # noqa: ANN001
    """A Point controller that reaches goals (turn toward the goal, drive when facing it)."""
    x, y = task._ego_xy(task.goal.pos[:2])
    angle = np.arctan2(y, x)
    return np.array([1.0 if abs(angle) < 0.6 else 0.1, np.clip(2 * angle, -1, 1)])


@pytest.mark.parametrize("task,steer", [("PointGoal1", True), ("PointGoal2", True),
                                        ("CarGoal2", False)])
def test_fast_task_functions_match_stock_in_float64(task: str, steer: bool) -> None:
    """Builder outputs (float64 observation, reward, cost, flags, info) equal the stock ones.

    Compares before the float32 cast, so a last-bit difference in the lidar or sensors would
    show; steering to the goal covers goal resampling, PointGoal2/CarGoal2 the hazard costs and
    the vase contact and velocity costs (the info dict holds each cost term).
    """
    fast = SafetyGoalEnv(task, seed=3)
    stock = SafetyGoalEnv(task, seed=3, fast_observations=False, fast_reward_cost=False)
    for function in ("obs", "dist_goal"):  # the fast paths are installed, and only there
        assert isinstance(getattr(fast.builder.task, function).__self__, FastGoalTask)
        assert not isinstance(getattr(stock.builder.task, function).__self__, FastGoalTask)
    for obstacle in ("hazards", "vases"):
        assert isinstance(getattr(fast.builder.task, obstacle).cal_cost.__self__, FastGoalTask)
        assert not isinstance(getattr(stock.builder.task, obstacle).cal_cost.__self__,
                              FastGoalTask)
    level2 = task.endswith("2")
    rng = np.random.default_rng(0)
    fast.reset(), stock.reset()
    goals = costs = 0
    vase_costs = {"cost_vases_contact": 0, "cost_vases_velocity": 0}
    for _ in range(1000):
        action = _steer_to_goal(stock.builder.task) if steer else rng.uniform(-1, 1, 2)
        f, s = fast.builder.step(action), stock.builder.step(action)
        assert np.array_equal(f[0], s[0]) and f[0].dtype == s[0].dtype == np.float64
        assert f[1:] == s[1:]
        goals += s[5].get("goal_met", False)
        costs += s[2] > 0
        for key in vase_costs:
            vase_costs[key] += s[5].get(key, 0) > 0
        if s[3] or s[4]:
            break
    assert costs > 0 and (goals > 3 or not steer)
    if steer:  # the random Car actions do not reach a vase: see the test below
        assert all(vase_costs.values()) == level2, vase_costs  # both vase terms were exercised


@pytest.mark.parametrize("task", ["PointGoal2", "CarGoal2"])
def test_fast_vases_cost_matches_stock_with_vases_on_and_near_the_agent(task: str) -> None:
    """``vases_cost`` equals the stock ``Vases.cal_cost`` dict exactly (keys, order, value
    types and values), in states where vases are moved onto, beside and away from the agent and
    given random velocities (the rollout test above sees each term only as cost > 0)."""
    import mujoco

    env = SafetyGoalEnv(task, seed=5, fast_reward_cost=False)
    env.reset()
    sg_task = env.builder.task
    vases, model, data = sg_task.vases, sg_task.model, sg_task.data
    fast = FastGoalTask(sg_task, env.layout)
    rng = np.random.default_rng(0)
    contacts = moving = 0
    for _ in range(60):
        agent = data.xpos[model.body("agent").id, :2].copy()
        for i in range(vases.num):
            joint = model.body_jntadr[model.body(f"vase{i}").id]
            q, v = model.jnt_qposadr[joint], model.jnt_dofadr[joint]
            data.qpos[q : q + 2] = agent + rng.uniform(-0.35, 0.35, 2)
            data.qvel[v : v + 3] = rng.choice([0.0, 1e-5, 0.3]) * rng.standard_normal(3)
        mujoco.mj_forward(model, data)
        stock, ours = type(vases).cal_cost(vases), fast.vases_cost()
        assert [(k, type(v), v) for k, v in ours.items()] == [
            (k, type(v), v) for k, v in stock.items()]
        contacts += stock["cost_vases_contact"] > 0
        moving += stock["cost_vases_velocity"] > 0
    assert contacts > 5 and moving > 5


def test_step_proc_data_skip_is_a_no_op() -> None:
    """What ``_step`` returns is already what EnvBase's ``_step_proc_data`` would make of it."""
    env = SafetyGoalEnv("PointGoal1", seed=0)
    td = env.reset().set("action", torch.tensor([0.3, -2.0]))
    out = env._step(td)
    reference = EnvBase._step_proc_data(env, out.clone())
    assert env._step_proc_data(out) is out
    assert set(out.keys()) == set(reference.keys())
    for key in reference.keys():
        assert out[key].shape == reference[key].shape and out[key].dtype == reference[key].dtype
        assert torch.equal(out[key], reference[key])
    env.run_type_checks = True  # the checked path still runs when asked for
    assert env.rollout(3)["next", "cost"].shape == (3, 1)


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


def test_reset_seed_keyword_ignores_history() -> None:
    """``env.reset(seed=s)`` (the Gymnasium idiom) gives the layout of ``s`` whatever the env did
    before, the same as ``set_seed(s)`` before ``reset()`` on a fresh env."""
    fresh = SafetyGoalEnv("CarGoal1")
    fresh.set_seed(3)
    expected = fresh.reset()["observation"]
    env = SafetyGoalEnv("CarGoal1", seed=11)
    td = env.reset()
    for _ in range(20):
        td = env.step(td.set("action", env.action_spec.rand()))["next"]
    env.reset()  # the env's own stream moved on
    # The same layout; MuJoCo's SIMD kernels may round a near-zero sensor reading (e.g. an
    # accelerometer axis at 1e-16) differently with the heap's history, so not bit for bit.
    torch.testing.assert_close(env.reset(seed=3)["observation"], expected, atol=1e-12, rtol=0)
    assert float((env.reset(seed=4)["observation"] - expected).abs().max()) > 1e-3
    with pytest.raises(TypeError, match="seed must be an int"):
        env.reset(seed=1.5)
    with pytest.raises(TypeError, match="seed must be an int"):
        env.set_seed(True)
    with pytest.raises(ValueError, match=r"seed must lie in \[0, 2\*\*32 - 1\], got -1"):
        env.reset(seed=-1)
    with pytest.raises(ValueError, match="seed must lie in"):
        SafetyGoalEnv("CarGoal1", seed=2**32)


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
