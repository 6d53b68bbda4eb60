"""Tests of :func:`torchrl_cpf.evaluation.evaluate_policy.evaluate_policy`.

Independent references: a counting environment whose returns are known in closed form (episode
``k`` of row ``i`` lasts ``3 + i + 2 k`` steps, reward ``t`` at step ``t``, cost 1 every third
step), and, on the toy navigation env, a hand-made ``env.rollout`` sliced into episodes.
"""
from __future__ import annotations

import functools
import math

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType, exploration_type, set_exploration_type

from torchrl_cpf.data.toy_navigation_behaviour_policy import ToyNavigationBehaviourPolicy
from torchrl_cpf.envs.default_action_transform import DefaultActionTransform
from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
from torchrl_cpf.evaluation.dsrl_normalization import normalized_reward
from torchrl_cpf.evaluation.evaluate_policy import EpisodeResults, evaluate_policy


def episode_length(row: int, episode: int) -> int:
    return 3 + row + 2 * episode


class CountingEnv(EnvBase):
    """Observation ``[t, row, episode]``; reward ``t``, cost ``t % 3 == 0`` at the t-th step."""

    batch_locked = True

    def __init__(self, batch_size: tuple[int, ...] = (), lengths=episode_length) -> None:
        super().__init__(batch_size=torch.Size(batch_size))
        shape = self.batch_size
        self.lengths = lengths
        self.observation_spec = Composite(
            observation=Unbounded((*shape, 3), dtype=torch.float32), shape=shape
        )
        self.action_spec = Bounded(-1.0, 1.0, (*shape, 1), dtype=torch.float32)
        self.reward_spec = Composite(
            reward=Unbounded((*shape, 1), dtype=torch.float32),
            cost=Unbounded((*shape, 1), dtype=torch.float32),
            shape=shape,
        )
        self.done_spec = Composite(
            done=Categorical(2, (*shape, 1), dtype=torch.bool),
            terminated=Categorical(2, (*shape, 1), dtype=torch.bool),
            truncated=Categorical(2, (*shape, 1), dtype=torch.bool),
            shape=shape,
        )
        rows = max(1, shape.numel())
        self.t = torch.zeros(rows, dtype=torch.long)
        self.episode = torch.full((rows,), -1, dtype=torch.long)

    def _obs(self) -> torch.Tensor:
        rows = torch.arange(self.t.numel())
        return torch.stack([self.t, rows, self.episode], -1).float().reshape(
            *self.batch_size, 3
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = torch.ones_like(self.t, dtype=torch.bool) if mask is None else mask.reshape(-1)
        self.t[mask] = 0
        self.episode[mask] += 1
        false = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            {"observation": self._obs(), "done": false, "terminated": false.clone(),
             "truncated": false.clone()}, batch_size=self.batch_size
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.t += 1
        length = torch.tensor(
            [self.lengths(i, int(e)) for i, e in enumerate(self.episode)], dtype=torch.long
        )
        done = (self.t >= length).reshape(*self.batch_size, 1)
        shape = (*self.batch_size, 1)
        return TensorDict(
            {"observation": self._obs(), "reward": self.t.float().reshape(shape),
             "cost": (self.t % 3 == 0).float().reshape(shape), "done": done,
             "terminated": done.clone(), "truncated": torch.zeros_like(done)},
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed: int | None) -> None:
        pass


def zeros_policy(action_dim: int) -> TensorDictModule:
    return TensorDictModule(
        lambda obs: torch.zeros(*obs.shape[:-1], action_dim),
        in_keys=["observation"], out_keys=["action"],
    )


class FakeFilterOutputs(torch.nn.Module):
    """Writes filter diagnostics that are functions of the step index ``t``."""

    def forward(self, observation: torch.Tensor):
        t = observation[..., :1]
        accept = torch.where(t % 2 == 1, torch.full_like(t, math.nan), t / 10)
        infeasible = t % 4 == 2
        return torch.zeros_like(t), accept, infeasible


def expected_row(row: int, episode: int, max_steps: int = 10**9) -> dict:
    length = min(episode_length(row, episode), max_steps)
    ts = range(length)  # decision times; the reward of step t + 1 is t + 1
    finite = [t / 10 for t in ts if t % 2 == 0]
    return dict(
        reward=sum(t + 1 for t in ts), cost=sum((t + 1) % 3 == 0 for t in ts), length=length,
        accept=sum(finite) / len(finite), accept_steps=len(finite),
        infeasible=sum(t % 4 == 2 for t in ts) / length,
        infeasible_cost=sum(t % 4 == 2 and (t + 1) % 3 == 0 for t in ts),
        cut=episode_length(row, episode) > max_steps,
    )


@pytest.mark.parametrize("batch_size", [(), (3,), (2, 2)])
def test_counting_env_closed_form_and_quota(batch_size):
    env = CountingEnv(batch_size)
    rows = max(1, math.prod(batch_size))
    num_episodes = 7
    res = evaluate_policy(env, zeros_policy(1), num_episodes, progress=False)
    assert len(res) == num_episodes
    quota = [num_episodes // rows + (i < num_episodes % rows) for i in range(rows)]
    keys = [(i, k) for i in range(rows) for k in range(quota[i])]
    assert list(zip(res.env_index.tolist(), res.episode_in_env.tolist())) == keys
    for j, (i, k) in enumerate(keys):
        exp = expected_row(i, k)
        assert res.reward_return[j].item() == exp["reward"]
        assert res.cost_return[j].item() == exp["cost"]
        assert res.length[j].item() == exp["length"]
    assert not res.cut_at_max_steps.any()
    assert res.accept_rate is None and res.infeasible_fraction is None
    assert res.infeasible_cost_return is None and res.summary()["infeasible_cost_return"] is None
    assert res.default_action_count is None


def test_max_steps_cuts_and_resets():
    env = CountingEnv((2,))
    res = evaluate_policy(env, zeros_policy(1), 6, max_steps=5, progress=False)
    for j, (i, k) in enumerate(zip(res.env_index.tolist(), res.episode_in_env.tolist())):
        exp = expected_row(i, k, max_steps=5)
        assert (res.length[j].item(), res.reward_return[j].item()) == (exp["length"],
                                                                       exp["reward"])
        assert res.cut_at_max_steps[j].item() == exp["cut"]
    assert res.cut_at_max_steps.any() and not res.cut_at_max_steps.all()


def test_filter_diagnostics_and_default_action_count():
    env = TransformedEnv(CountingEnv((2,)), DefaultActionTransform())
    policy = TensorDictModule(
        FakeFilterOutputs(), in_keys=["observation"],
        out_keys=["action", ("cpf", "accept_rate"), ("cpf", "infeasible")],
    )
    res = evaluate_policy(env, policy, 4, progress=False)
    for j, (i, k) in enumerate(zip(res.env_index.tolist(), res.episode_in_env.tolist())):
        exp = expected_row(i, k)
        assert res.accept_rate[j].item() == pytest.approx(exp["accept"])
        assert res.accept_rate_steps[j].item() == exp["accept_steps"]
        assert res.infeasible_fraction[j].item() == pytest.approx(exp["infeasible"])
        assert res.default_action_count[j].item() == round(exp["infeasible"] * exp["length"])
        assert res.infeasible_cost_return[j].item() == exp["infeasible_cost"]
    assert res.accepted_mass_fraction is None
    summary = res.summary()
    flagged = sum(round(expected_row(i, k)["infeasible"] * expected_row(i, k)["length"])
                  for i in range(2) for k in range(2))
    steps = sum(expected_row(i, k)["length"] for i in range(2) for k in range(2))
    assert summary["infeasible_fraction"] == pytest.approx(flagged / steps)
    assert summary["default_action_fraction"] == pytest.approx(flagged / steps)
    assert summary["accepted_fraction"] == pytest.approx(res.accept_rate.mean().item())
    # the check can tell the flagged steps' cost from the whole cost
    assert 0 < res.infeasible_cost_return.sum() < res.cost_return.sum()
    assert summary["infeasible_cost_return"] == pytest.approx(
        sum(expected_row(i, k)["infeasible_cost"] for i in range(2) for k in range(2)) / 4)


def _toy_pair(num_envs: int, horizon: int):
    base = ToyNavigationEnv(num_envs=num_envs, horizon=horizon, seed=5)
    env = TransformedEnv(base, InitTracker())
    # No hazard avoidance, so that episodes do collect cost.
    return env, ToyNavigationBehaviourPolicy(base, seed=7, avoidance_range=(0.0, 0.0))


def test_toy_env_matches_hand_made_rollout():
    horizon, num_envs, num_episodes = 50, 3, 5
    env, policy = _toy_pair(num_envs, horizon)
    res = evaluate_policy(env, policy, num_episodes, seed=1, progress=False)

    env, policy = _toy_pair(num_envs, horizon)
    with torch.random.fork_rng(devices=[]), torch.no_grad(), set_exploration_type(
        ExplorationType.RANDOM
    ):
        torch.manual_seed(1)
        env.set_seed(1)
        td = env.rollout(2 * horizon, policy, break_when_any_done=False)
    reward = td["next", "reward"].squeeze(-1).double()
    cost = td["next", "cost"].squeeze(-1).double()
    assert bool(td["next", "done"][:, horizon - 1].all())  # episodes end together
    keys = [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)]
    for j, (i, k) in enumerate(keys):
        sl = slice(k * horizon, (k + 1) * horizon)
        assert res.reward_return[j].item() == pytest.approx(reward[i, sl].sum().item(), abs=1e-9)
        assert res.cost_return[j].item() == cost[i, sl].sum().item()
    assert res.length.tolist() == [horizon] * num_episodes
    assert res.cost_return.sum() > 0  # the careless episodes do enter hazards

    # The seed makes the call reproducible, and leaves the global generator untouched.
    state = torch.get_rng_state()
    env, policy = _toy_pair(num_envs, horizon)
    again = evaluate_policy(env, policy, num_episodes, seed=1, progress=False)
    assert torch.equal(again.reward_return, res.reward_return)
    assert torch.equal(torch.get_rng_state(), state)


def _goal_seeking(obs: torch.Tensor) -> torch.Tensor:
    layout = ToyNavigationEnv(num_envs=1).observation_layout()
    direction = layout.select(obs, "goal_position") - layout.select(obs, "agent_position")
    return direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-6)


@pytest.mark.skipif(
    "fork" not in __import__("multiprocessing").get_all_start_methods(), reason="needs fork"
)
def test_parallel_env_matches_serial_env():
    make = functools.partial(ToyNavigationEnv, num_envs=1, horizon=12)
    policy = TensorDictModule(_goal_seeking, in_keys=["observation"], out_keys=["action"])
    serial = evaluate_policy(SerialEnv(2, make), policy, 4, seed=11, progress=False)
    # fork: workers start in ~1 s instead of ~15 s for spawn on this shared machine.
    parallel_env = ParallelEnv(2, make, mp_start_method="fork")
    try:
        parallel = evaluate_policy(parallel_env, policy, 4, seed=11, progress=False)
    finally:
        parallel_env.close()
    assert torch.allclose(serial.reward_return, parallel.reward_return)
    assert torch.equal(serial.cost_return, parallel.cost_return)
    assert serial.reward_return.gt(0).all()  # goal seeking makes progress


@pytest.mark.parametrize("mode", [ExplorationType.RANDOM, ExplorationType.DETERMINISTIC])
def test_exploration_type_and_no_grad(mode):
    seen = []

    def act(obs):
        seen.append((exploration_type(), torch.is_grad_enabled()))
        return torch.zeros(*obs.shape[:-1], 1)

    policy = TensorDictModule(act, in_keys=["observation"], out_keys=["action"])
    evaluate_policy(CountingEnv((2,)), policy, 2, exploration_type=mode, progress=False)
    assert seen and set(seen) == {(mode, False)}


def test_default_exploration_is_random():
    seen = []

    def act(obs):
        seen.append(exploration_type())
        return torch.zeros(*obs.shape[:-1], 1)

    policy = TensorDictModule(act, in_keys=["observation"], out_keys=["action"])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        evaluate_policy(CountingEnv(), policy, 1, progress=False)
    assert set(seen) == {ExplorationType.RANDOM}


def test_summary_against_hand_computation():
    rewards = torch.tensor([3.0, 9.0, 12.0], dtype=torch.float64)
    costs = torch.tensor([0.0, 40.0, 50.0], dtype=torch.float64)
    res = EpisodeResults(rewards, costs, torch.tensor([1000, 1000, 1000]))
    s = res.summary(task="CarGoal2", delta=0.04)
    assert s["num_episodes"] == 3
    assert s["reward_return"] == pytest.approx(8.0)
    assert s["reward_return_std"] == pytest.approx(math.sqrt((25 + 1 + 16) / 3))
    assert s["cost_return"] == pytest.approx(30.0)
    assert s["normalized_cost"] == pytest.approx(30.0 / 40.0)
    assert s["cost_limit"] == pytest.approx(40.0) and s["satisfied"] is True
    assert s["normalized_reward"] == pytest.approx(
        sum(normalized_reward("CarGoal2", float(r)) for r in rewards) / 3
    )
    assert res.summary(delta=0.02)["satisfied"] is False
    none = res.summary()
    assert none["normalized_reward"] is None and none["satisfied"] is None
    assert none["accepted_fraction"] is None


def test_bad_inputs():
    env, policy = CountingEnv((2,)), zeros_policy(1)
    with pytest.raises(TypeError, match="EnvBase"):
        evaluate_policy("env", policy, 1)
    with pytest.raises(TypeError, match="callable"):
        evaluate_policy(env, 3, 1)
    with pytest.raises(ValueError, match="num_episodes must be >= 1, got 0"):
        evaluate_policy(env, policy, 0)
    with pytest.raises(TypeError, match="num_episodes must be an int"):
        evaluate_policy(env, policy, True)
    with pytest.raises(ValueError, match="max_steps must be >= 1, got -2"):
        evaluate_policy(env, policy, 1, max_steps=-2)
    with pytest.raises(TypeError, match="exploration_type"):
        evaluate_policy(env, policy, 1, exploration_type="random")
    with pytest.raises(TypeError, match="seed"):
        evaluate_policy(env, policy, 1, seed=1.5)
    with pytest.raises(ValueError, match="'penalty'"):
        evaluate_policy(env, policy, 1, cost_key="penalty", progress=False)
    with pytest.raises(ValueError, match="cost_return has 1 entries, reward_return has 2"):
        EpisodeResults(torch.zeros(2), torch.zeros(1), torch.zeros(2))
    with pytest.raises(ValueError, match="at least one episode"):
        EpisodeResults(torch.zeros(0), torch.zeros(0), torch.zeros(0))
    res = EpisodeResults(torch.zeros(1), torch.zeros(1), torch.ones(1))
    with pytest.raises(ValueError, match="Goal9"):
        res.summary(task="Goal9")
    with pytest.raises(ValueError, match="delta"):
        res.summary(delta=1.5)


def test_progress_bar_counts_completed_episodes(capsys):
    evaluate_policy(CountingEnv((2,)), zeros_policy(1), 5, progress=True)
    err = capsys.readouterr().err
    assert "5/5" in err and "episode" in err


@pytest.mark.parametrize("bias, accept, infeasible", [(math.inf, 0.0, 1.0), (-math.inf, 1.0, 0.0)])
def test_with_cpf_filter_and_default_action_transform(bias, accept, infeasible):
    from tensordict.nn import TensorDictSequential

    from torchrl_cpf.modules.cpf_filter import CPFFilter
    from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
    from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator

    base = ToyNavigationEnv(num_envs=2, horizon=6, seed=0)
    env = TransformedEnv(base, DefaultActionTransform())
    hazards = base.observation_layout()["hazards_lidar"]

    def head(obs):
        loc = torch.zeros(*obs.shape[:-1], 2)
        return loc, torch.full_like(loc, 0.3), torch.tanh(loc)

    torch.manual_seed(0)
    actor = TensorDictModule(head, ["observation"], ["loc", "scale", "action"])
    estimator = SafetyMarginEstimator(
        base.observation_dim, 2, safety_indices=list(range(hazards.start, hazards.stop)),
        hidden_sizes=[16],
    )
    estimator.set_calibration_bias(bias)
    policy = TensorDictSequential(
        actor, CPFFilter(GaussianGridCandidates(2, step=0.4), estimator, fast=False)
    )
    res = evaluate_policy(env, policy, 2, seed=0, progress=False)
    assert res.length.tolist() == [6, 6]
    assert res.accept_rate.tolist() == [accept, accept]
    assert res.accept_rate_steps.tolist() == [6, 6]
    assert res.infeasible_fraction.tolist() == [infeasible, infeasible]
    assert res.default_action_count.tolist() == [round(6 * infeasible)] * 2
    assert env.transform.default_action_count == round(12 * infeasible)
    s = res.summary(delta=0.5, horizon=6)
    assert s["accepted_fraction"] == accept and s["default_action_fraction"] == infeasible


@pytest.mark.parametrize("where", ["next", "root"])
def test_the_one_update_path_adds_as_the_per_quantity_path(where):
    """A filtered rollout's five diagnostics (one column each) go into the accumulator in one
    update: the same sums, counts and ``seen`` flags as adding each quantity on its own,
    NaN accept rates (no uniform draws) and infinite ones included."""
    from torchrl_cpf.evaluation.evaluate_policy import (
        _Accumulator,
        _add_diagnostics,
        _add_filter_columns,
    )

    generator = torch.Generator().manual_seed(0)
    one, other = _Accumulator(6, 5), _Accumulator(6, 5)
    for step in range(20):
        accept = torch.rand(6, 1, generator=generator)
        accept[torch.rand(6, 1, generator=generator) < 0.3] = math.nan
        accept[step % 6] = math.inf if step == 7 else accept[step % 6]
        used = torch.rand(3, 2, 1, generator=generator) < 0.5  # any shape of 6 rows
        td = TensorDict({
            "cpf": {"accept_rate": accept,
                    "accepted_mass_fraction": torch.rand(6, 1, generator=generator),
                    "infeasible": torch.rand(6, 1, generator=generator) < 0.2},
        }, [6])
        if where == "next":
            td["next", "cpf", "default_action_used"] = used.reshape(6, 1)
        else:
            td["cpf", "default_action_used"] = used.reshape(6, 1)
        cost = (torch.rand(6, generator=generator) < 0.5).double()
        assert _add_filter_columns(one, td, 6, cost)
        _add_diagnostics(other, td, 6, cost)
    assert not one.seen[0] and one.sum.abs().sum() == 0  # deferred until read
    one.flush()
    assert torch.equal(one.sum, other.sum) and torch.equal(one.count, other.count)
    assert one.seen == other.seen == [True] * 5
    partial = TensorDict({"cpf": {"accept_rate": torch.rand(6, 1)}}, [6])
    assert not _add_filter_columns(one, partial, 6, cost)  # the per-quantity path's
