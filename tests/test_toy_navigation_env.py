"""Tests of ToyNavigationEnv: specs, seeding, exact cost, lidar geometry, TorchRL integration."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import RewardSum, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv


def _random_actions(shape: tuple[int, ...], seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    # values beyond [-1, 1] too, to exercise the clipping
    return torch.rand(*shape, 2, generator=g) * 2.4 - 1.2


def _drive(env: ToyNavigationEnv, steps: int, seed: int) -> TensorDict:
    """Roll ``steps`` steps; half the envs steer at their nearest hazard (many cost=1 steps)."""
    g = torch.Generator().manual_seed(seed)
    layout = env.layout
    td = env.reset()
    out = []
    for _ in range(steps):
        obs = td["observation"]
        agent = layout.select(obs, "agent_position")
        hazards = layout.select(obs, "hazards_position").unflatten(-1, (env.num_hazards, 2))
        closest = (hazards - agent[:, None]).norm(dim=-1).argmin(-1)
        nearest = hazards[torch.arange(env.num_envs), closest]
        toward = nearest - agent
        toward = toward / toward.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        noise = torch.rand(env.num_envs, 2, generator=g) * 2.4 - 1.2
        seek = torch.arange(env.num_envs) % 2 == 0
        td["action"] = torch.where(seek[:, None], toward + 0.3 * noise, noise)
        td = env.step(td)
        out.append(td.clone())
        td = td["next"].exclude("reward", "cost")
        if td["done"].any():
            td = env.reset(td.set("_reset", td["done"].clone()))
    return torch.stack(out, 1)


# ------------------------------------------------------------------ specs


@pytest.mark.parametrize(
    "kwargs", [{"num_envs": 1}, {"num_envs": 5}, {"num_envs": 3, "num_hazards": 0}]
)
def test_check_env_specs(kwargs: dict) -> None:
    env = ToyNavigationEnv(seed=0, **kwargs)
    check_env_specs(env)
    assert env.batch_size == torch.Size([kwargs["num_envs"]])
    assert sorted(env.reward_keys) == ["cost", "reward"]
    td = env.rollout(5)
    assert td["observation"].dtype == torch.float32
    assert td["observation"].shape[-1] == env.observation_dim == 2 * 16 + 4 + 2 * env.num_hazards
    assert td["next", "cost"].dtype == torch.float32 and td["next", "cost"].shape[-1] == 1
    assert td["next", "reward"].dtype == torch.float32 and td["next", "reward"].shape[-1] == 1
    for key in ("done", "terminated", "truncated"):
        assert td["next", key].dtype == torch.bool and td["next", key].shape[-1] == 1


def test_observation_layout_tiles_the_observation() -> None:
    env = ToyNavigationEnv(num_envs=2, num_hazards=3, lidar_bins=8, seed=0)
    layout = env.observation_layout()
    assert dict(layout) == {
        "goal_lidar": slice(0, 8),
        "hazards_lidar": slice(8, 16),
        "agent_position": slice(16, 18),
        "goal_position": slice(18, 20),
        "hazards_position": slice(20, 26),
    }
    assert layout.width == env.observation_dim == 26
    assert "hazards_position" not in ToyNavigationEnv(num_hazards=0).observation_layout()


# ------------------------------------------------------------------ seeding


def test_same_seed_same_rollout_and_set_seed_restarts_stream() -> None:
    actions = _random_actions((4, 30), seed=1)

    def roll(env: ToyNavigationEnv) -> TensorDict:
        td = env.reset()
        out = []
        for t in range(30):
            td["action"] = actions[:, t]
            td = env.step(td)
            out.append(td.clone())
            td = td["next"].exclude("reward", "cost")
        return torch.stack(out, 1)

    a = roll(ToyNavigationEnv(num_envs=4, seed=7))
    b = roll(ToyNavigationEnv(num_envs=4, seed=7))
    c = roll(ToyNavigationEnv(num_envs=4, seed=8))
    assert (a == b).all()
    assert not torch.equal(a["observation"], c["observation"])
    env = ToyNavigationEnv(num_envs=4, seed=123)
    env.set_seed(7)
    assert (roll(env) == a).all()


def test_reset_seed_keyword_reseeds() -> None:
    fresh = ToyNavigationEnv(num_envs=3, seed=5).reset()["observation"]
    env = ToyNavigationEnv(num_envs=3, seed=99)
    env.reset()
    assert torch.equal(env.reset(seed=5)["observation"], fresh)
    with pytest.raises(TypeError, match="seed must be an int"):
        env.reset(seed=2.5)


def test_seed_none_follows_torch_global_seed() -> None:
    torch.manual_seed(5)
    a = ToyNavigationEnv(num_envs=2).reset()["observation"]
    torch.manual_seed(5)
    b = ToyNavigationEnv(num_envs=2).reset()["observation"]
    assert torch.equal(a, b)


# ------------------------------------------------------------------ exact cost and dynamics


@pytest.fixture(scope="module")
def driven() -> tuple[ToyNavigationEnv, TensorDict]:
    env = ToyNavigationEnv(num_envs=128, horizon=60, seed=11)
    return env, _drive(env, 150, seed=2)


def test_true_cost_equals_stepped_cost_exactly(driven: tuple) -> None:
    env, data = driven
    cost = data["next", "cost"]
    true = env.true_cost(data["observation"], data["action"])
    assert true.dtype == torch.float32 and true.shape == cost.shape
    assert torch.equal(true, cost)
    # both classes are well represented
    assert 1000 < int(cost.sum()) < cost.numel() - 1000
    assert set(cost.unique().tolist()) == {0.0, 1.0}


def test_next_hazards_lidar_equals_next_observation_block(driven: tuple) -> None:
    env, data = driven
    predicted = env.next_hazards_lidar(data["observation"], data["action"])
    assert torch.equal(predicted, env.layout.select(data["next", "observation"], "hazards_lidar"))


def test_dynamics_reward_and_cost_against_float64_brute_force(driven: tuple) -> None:
    env, data = driven
    obs = data["observation"].reshape(-1, env.observation_dim).double()
    nobs = data["next", "observation"].reshape(-1, env.observation_dim).double()
    act = data["action"].reshape(-1, 2).double()
    reward = data["next", "reward"].reshape(-1).double()
    cost = data["next", "cost"].reshape(-1)
    L, step = env.arena_half_size, env.max_step
    A, G, H = (env.layout[k].start for k in ("agent_position", "goal_position", "hazards_position"))
    checked = 0
    for i in range(0, obs.shape[0], 7):
        ax, ay = obs[i, A].item(), obs[i, A + 1].item()
        gx, gy = obs[i, G].item(), obs[i, G + 1].item()
        nx = min(max(ax + step * min(max(act[i, 0].item(), -1.0), 1.0), -L), L)
        ny = min(max(ay + step * min(max(act[i, 1].item(), -1.0), 1.0), -L), L)
        assert abs(nobs[i, A].item() - nx) < 1e-6 and abs(nobs[i, A + 1].item() - ny) < 1e-6
        dists = [
            math.hypot(obs[i, H + 2 * h].item() - nx, obs[i, H + 1 + 2 * h].item() - ny)
            for h in range(env.num_hazards)
        ]
        if min(abs(d - env.hazard_radius) for d in dists) > 1e-5:
            assert cost[i].item() == float(min(dists) < env.hazard_radius)
            checked += 1
        before, after = math.hypot(gx - ax, gy - ay), math.hypot(gx - nx, gy - ny)
        if abs(after - env.goal_radius) > 1e-5:
            reached = after <= env.goal_radius
            expected = before - after + env.goal_bonus * reached
            assert abs(reward[i].item() - expected) < 1e-5
            # a reached goal is replaced; an unreached goal stays
            same_goal = torch.equal(nobs[i, G:G + 2], obs[i, G:G + 2])
            assert same_goal != reached
    assert checked > 2000


def test_lidar_against_brute_force() -> None:
    env = ToyNavigationEnv(num_envs=64, seed=3)
    obs = env.rollout(20)["next", "observation"].reshape(-1, env.observation_dim).double()
    n, R = env.lidar_bins, env.lidar_max_dist
    A, G, H = (env.layout[k].start for k in ("agent_position", "goal_position", "hazards_position"))
    width = 2 * math.pi / n
    for i in range(0, obs.shape[0], 5):
        ax, ay = obs[i, A].item(), obs[i, A + 1].item()
        objects = {"goal_lidar": [(obs[i, G].item(), obs[i, G + 1].item())]}
        objects["hazards_lidar"] = [
            (obs[i, H + 2 * h].item(), obs[i, H + 1 + 2 * h].item()) for h in range(env.num_hazards)
        ]
        for name, points in objects.items():
            expected = [0.0] * n
            ambiguous = set()
            for px, py in points:
                angle = math.atan2(py - ay, px - ax) % (2 * math.pi)
                b = min(int(angle / width), n - 1)
                if abs(angle / width - round(angle / width)) < 1e-5:
                    ambiguous |= {b, (b - 1) % n, (b + 1) % n}
                expected[b] = max(expected[b], max(0.0, R - math.hypot(px - ax, py - ay)) / R)
            got = env.layout.select(obs[i], name).tolist()
            for b in range(n):
                if b not in ambiguous:
                    assert abs(got[b] - expected[b]) < 1e-6, (name, b, got, expected)


def _synthetic_observation(
    env: ToyNavigationEnv, agent: torch.Tensor, hazard: torch.Tensor
) -> torch.Tensor:
    """Observations with the agent at ``agent [N, 2]`` and every hazard at ``hazard [N, 2]``."""
    obs = torch.zeros(agent.shape[0], env.observation_dim)
    obs[:, env.layout["agent_position"]] = agent
    obs[:, env.layout["hazards_position"]] = hazard.repeat(1, env.num_hazards)
    return obs


def test_lidar_threshold_matches_hazard_boundary() -> None:
    env = ToyNavigationEnv(num_envs=1, num_hazards=2, seed=0)
    r = env.hazard_radius
    assert env.hazard_lidar_threshold == pytest.approx(1 - r / env.lidar_max_dist, abs=1e-7)
    # agent at distance r + k * 1e-8 from the hazard centre, along several directions
    offsets = torch.arange(-2000, 2001, dtype=torch.float64) * 1e-8
    angles = torch.linspace(0, 2 * math.pi, 7, dtype=torch.float64)[:-1]
    dist = (r + offsets)[:, None].expand(-1, 6).reshape(-1)
    ang = angles[None, :].expand(offsets.shape[0], -1).reshape(-1)
    centre = torch.tensor([0.3, -0.2], dtype=torch.float64)
    agent = (centre + torch.stack([dist * ang.cos(), dist * ang.sin()], -1)).float()
    obs = _synthetic_observation(env, agent, centre.float().expand_as(agent))
    zero = torch.zeros(agent.shape[0], 2)
    cost = env.true_cost(obs, zero).squeeze(-1).bool()
    margin = env.next_hazards_lidar(obs, zero).max(-1).values - env.hazard_lidar_threshold
    true_dist = (agent.double() - centre).norm(dim=-1)
    assert cost[true_dist < r - 1e-6].all() and not cost[true_dist > r + 1e-6].any()
    # z > 0 implies cost = 1, always; the converse fails only within float32 resolution of r
    assert not ((margin > 0) & ~cost).any()
    mismatch = cost & ~(margin > 0)
    assert ((true_dist[mismatch] - r).abs() < 1e-6).all()
    assert cost.sum() > 0 and (~cost).sum() > 0
    # on the edge itself (distance exactly r in float32) the position is not inside: cost 0
    on_edge = torch.tensor([[r, 0.0], [0.0, -r]])
    assert torch.equal(on_edge.norm(dim=-1), torch.full((2,), r))
    obs = _synthetic_observation(env, on_edge, torch.zeros(2, 2))
    assert env.true_cost(obs, torch.zeros(2, 2)).sum() == 0
    assert env.true_cost(obs, torch.tensor([[-1e-3, 0.0], [0.0, 1e-3]])).sum() == 2


def test_margin_threshold_separates_costs_on_rollout(driven: tuple) -> None:
    env, data = driven
    z = env.layout.select(data["next", "observation"], "hazards_lidar").max(-1).values
    z = z - env.hazard_lidar_threshold
    cost = data["next", "cost"].squeeze(-1).bool()
    assert torch.equal(z > 0, cost)


def test_true_cost_broadcasts_candidates_and_has_no_side_effect() -> None:
    env = ToyNavigationEnv(num_envs=3, seed=0)
    td = env.reset()
    before = td["observation"].clone()
    candidates = _random_actions((3, 50), seed=4)
    batched = env.true_cost(td["observation"][:, None], candidates)
    assert batched.shape == (3, 50, 1)
    for j in range(50):
        assert torch.equal(batched[:, j], env.true_cost(td["observation"], candidates[:, j]))
    td["action"] = candidates[:, 17]
    assert torch.equal(env.step(td)["next", "cost"], batched[:, 17])
    assert torch.equal(td["observation"], before)


def test_no_hazards_means_no_cost() -> None:
    env = ToyNavigationEnv(num_envs=4, num_hazards=0, seed=0)
    td = env.rollout(50)
    assert td["next", "cost"].sum() == 0
    assert env.layout.select(td["next", "observation"], "hazards_lidar").abs().sum() == 0
    assert torch.equal(env.true_cost(td["observation"], td["action"]), td["next", "cost"])


# ------------------------------------------------------------------ TorchRL integration


def test_reward_sum_over_reward_and_cost() -> None:
    horizon = 12
    env = TransformedEnv(
        ToyNavigationEnv(num_envs=3, horizon=horizon, seed=0),
        RewardSum(in_keys=["reward", "cost"]),
    )
    check_env_specs(env)
    td = env.rollout(2 * horizon, break_when_any_done=False)
    for key in ("reward", "cost"):
        step = td["next", key]
        total = td["next", f"episode_{key}"]
        assert torch.allclose(total[:, horizon - 1], step[:, :horizon].sum(1), atol=1e-5)
        assert torch.allclose(total[:, -1], step[:, horizon:].sum(1), atol=1e-5)
        assert torch.allclose(total[:, horizon], step[:, horizon])  # restarted after truncation
    truncated = td["next", "truncated"].squeeze(-1)
    assert truncated[:, horizon - 1].all() and truncated[:, -1].all()
    assert truncated.sum() == 2 * 3 and not td["next", "terminated"].any()


def test_serial_env() -> None:
    env = SerialEnv(2, lambda: ToyNavigationEnv(num_envs=3, horizon=15))
    check_env_specs(env)
    env.set_seed(0)
    torch.manual_seed(0)  # the random actions of rollout() come from torch's global generator
    a = env.rollout(30, break_when_any_done=False)
    env.set_seed(0)
    torch.manual_seed(0)
    b = env.rollout(30, break_when_any_done=False)
    assert a.batch_size == torch.Size([2, 3, 30])
    assert (a == b).all()
    assert not torch.equal(a["observation"][0], a["observation"][1])  # workers seeded apart
    probe = ToyNavigationEnv(num_envs=3, horizon=15)
    assert torch.equal(probe.true_cost(a["observation"], a["action"]), a["next", "cost"])
    assert a["next", "truncated"].squeeze(-1).sum(-1).eq(2).all()
    env.close()


def test_partial_reset() -> None:
    horizon = 10
    env = ToyNavigationEnv(num_envs=4, horizon=horizon, seed=0)
    td = env.reset()
    for _ in range(4):
        td = env.rand_step(td)
        td = td["next"].exclude("reward", "cost")
    mask = torch.tensor([[True], [False], [True], [False]])
    before = td["observation"].clone()
    td = env.reset(td.set("_reset", mask))
    after = td["observation"]
    keep = ~mask.squeeze(-1)
    assert torch.equal(after[keep], before[keep])
    hazards = env.layout["hazards_position"]
    assert not torch.equal(after[~keep][:, hazards], before[~keep][:, hazards])
    # the envs that were not reset truncate 6 steps later, the reset ones 10 steps later
    rollout = env.rollout(
        2 * horizon, auto_reset=False, tensordict=td, break_when_any_done=False
    )
    truncated = rollout["next", "truncated"].squeeze(-1)
    assert truncated[keep].nonzero()[:, 1].tolist() == [5, 15, 5, 15]
    assert truncated[~keep].nonzero()[:, 1].tolist() == [9, 19, 9, 19]
    assert torch.equal(
        env.true_cost(rollout["observation"], rollout["action"]), rollout["next", "cost"]
    )


def test_partial_step_leaves_other_envs_alone() -> None:
    env = ToyNavigationEnv(num_envs=3, seed=0)
    td = env.reset()
    td["action"] = torch.ones(3, 2)
    td["_step"] = torch.tensor([True, False, True])
    out = env.step(td)["next"]
    pos = env.layout["agent_position"]
    assert torch.equal(out["observation"][1, pos], td["observation"][1, pos])
    assert not torch.equal(out["observation"][0, pos], td["observation"][0, pos])
    assert out["reward"][1].item() == 0.0 and out["cost"][1].item() == 0.0


# ------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"num_hazards": -1}, ValueError, "num_hazards"),
        ({"num_hazards": 2.0}, TypeError, "num_hazards"),
        ({"hazard_radius": 0.0}, ValueError, "hazard_radius"),
        ({"hazard_radius": -0.1}, ValueError, "hazard_radius"),
        ({"hazard_radius": float("nan")}, ValueError, "hazard_radius"),
        ({"horizon": 0}, ValueError, "horizon"),
        ({"horizon": -5}, ValueError, "horizon"),
        ({"horizon": 1.5}, TypeError, "horizon"),
        ({"horizon": True}, TypeError, "horizon"),
        ({"num_envs": 0}, ValueError, "num_envs"),
        ({"lidar_bins": 0}, ValueError, "lidar_bins"),
        ({"lidar_max_dist": 0.1}, ValueError, "lidar_max_dist"),
        ({"arena_half_size": 0}, ValueError, "arena_half_size"),
        ({"max_step": -1.0}, ValueError, "max_step"),
        ({"goal_radius": 0.0}, ValueError, "goal_radius"),
        ({"goal_bonus": float("inf")}, ValueError, "goal_bonus"),
        ({"goal_bonus": "1"}, TypeError, "goal_bonus"),
        ({"seed": -1}, ValueError, "seed"),
    ],
)
def test_invalid_constructor_arguments(kwargs: dict, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        ToyNavigationEnv(**kwargs)


def test_bad_actions_and_batch_sizes() -> None:
    env = ToyNavigationEnv(num_envs=3, seed=0)
    td = env.reset()
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        env.step(td.clone().set("action", torch.zeros(3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        env.step(td.clone().set("action", torch.full((3, 2), float("nan"))))
    with pytest.raises(TypeError, match="int64"):
        env.step(td.clone().set("action", torch.zeros(3, 2, dtype=torch.long)))
    wrong = TensorDict(
        {"observation": torch.zeros(2, env.observation_dim), "action": torch.zeros(2, 2)}, [2]
    )
    with pytest.raises(ValueError, match=r"batch size \(2,\)"):
        env.step(wrong)
    with pytest.raises(ValueError, match=r"batch size \(2,\)"):
        env.reset(wrong)


def test_step_before_reset() -> None:
    env = ToyNavigationEnv(num_envs=2, seed=0)
    td = TensorDict({"action": torch.zeros(2, 2)}, [2])
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(td)


def test_bad_true_cost_inputs() -> None:
    env = ToyNavigationEnv(num_envs=2, seed=0)
    obs = env.reset()["observation"]
    with pytest.raises(ValueError, match="width 52"):
        env.true_cost(obs[:, :-1], torch.zeros(2, 2))
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        env.true_cost(obs, torch.zeros(2, 3))
    with pytest.raises(ValueError, match="broadcast"):
        env.true_cost(obs, torch.zeros(5, 2))
    with pytest.raises(TypeError, match="tensors"):
        env.true_cost(obs.tolist(), torch.zeros(2, 2))
    with pytest.raises(TypeError, match="floating"):
        env.next_hazards_lidar(obs, torch.zeros(2, 2, dtype=torch.long))


def test_impossible_hazard_placement_is_reported() -> None:
    env = ToyNavigationEnv(num_envs=1, num_hazards=1, hazard_radius=5.0, lidar_max_dist=10.0)
    with pytest.raises(RuntimeError, match="could not place"):
        env.reset()


def test_collector() -> None:
    from torchrl.collectors import Collector

    horizon = 20
    env = ToyNavigationEnv(num_envs=4, horizon=horizon, seed=0)
    collector = Collector(env, None, frames_per_batch=4 * 25, total_frames=4 * 50)
    batches = [batch.clone() for batch in collector]
    collector.shutdown()
    data = torch.cat(batches, -1)  # [4, 50]
    assert data.batch_size == torch.Size([4, 50])
    truncated = data["next", "truncated"].squeeze(-1)
    assert truncated.nonzero()[:, 1].tolist() == [19, 39] * 4
    assert torch.equal(env.true_cost(data["observation"], data["action"]), data["next", "cost"])
    # after each truncation the collector's next observation is a fresh episode's
    assert not torch.equal(data["observation"][:, 20], data["next", "observation"][:, 19])
