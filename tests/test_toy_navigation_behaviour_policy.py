"""Tests of ToyNavigationBehaviourPolicy: closed-form control, per-episode randomness, avoidance."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cpf.data.toy_navigation_behaviour_policy import ToyNavigationBehaviourPolicy
from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv


def _input(env: ToyNavigationEnv, init: bool) -> TensorDict:
    td = env.reset()
    td["is_init"] = torch.full((env.num_envs, 1), init)
    return td


def test_without_avoidance_or_noise_the_action_points_at_the_goal() -> None:
    env = ToyNavigationEnv(num_envs=16, seed=0)
    policy = ToyNavigationBehaviourPolicy(
        env, avoidance_range=(0.0, 0.0), speed_range=(0.7, 0.7), noise_range=(0.0, 0.0), seed=0
    )
    td = policy(_input(env, True))
    obs = td["observation"]
    to_goal = env.layout.select(obs, "goal_position") - env.layout.select(obs, "agent_position")
    expected = 0.7 * to_goal / to_goal.norm(dim=-1, keepdim=True)
    assert torch.allclose(td["action"], expected, atol=1e-6)


def test_avoidance_pushes_away_from_a_hazard_ahead() -> None:
    env = ToyNavigationEnv(num_envs=1, num_hazards=1, seed=0)
    layout = env.layout
    # agent at the origin, goal along +x, one hazard 0.3 away in lidar bin 0 (11.25 deg, left)
    obs = torch.zeros(1, env.observation_dim)
    obs[0, layout["goal_position"]] = torch.tensor([1.0, 0.0])
    obs[0, layout["hazards_lidar"].start] = 1.0 - 0.3 / env.lidar_max_dist
    td = TensorDict({"observation": obs, "is_init": torch.ones(1, 1, dtype=torch.bool)}, [1])
    fixed = {"speed_range": (1.0, 1.0), "noise_range": (0.0, 0.0), "seed": 0}
    careful = ToyNavigationBehaviourPolicy(env, avoidance_range=(1.0, 1.0), **fixed)(td.clone())
    careless = ToyNavigationBehaviourPolicy(env, avoidance_range=(0.0, 0.0), **fixed)(td.clone())
    hazard_direction = torch.tensor([0.98079, 0.19509])  # centre of bin 0
    toward_careful = (careful["action"][0] * hazard_direction).sum()
    toward_careless = (careless["action"][0] * hazard_direction).sum()
    assert toward_careless > 0.95 and toward_careful < 0.6
    assert careful["action"][0, 1] < -0.3  # it turns right, away from the hazard on the left
    assert careful["action"][0, 0] > 0.3  # and still makes progress toward the goal


def test_episode_parameters_change_only_at_is_init() -> None:
    env = ToyNavigationEnv(num_envs=8, seed=0)
    policy = ToyNavigationBehaviourPolicy(env, noise_range=(0.0, 0.0), seed=1)
    first = policy(_input(env, True))
    obs = first["observation"].clone()
    not_init = torch.zeros(8, 1, dtype=torch.bool)
    again = policy(TensorDict({"observation": obs, "is_init": not_init}, [8]))
    assert torch.equal(again["action"], first["action"])
    fresh = policy(TensorDict({"observation": obs, "is_init": ~not_init}, [8]))
    assert not torch.allclose(fresh["action"].norm(dim=-1), first["action"].norm(dim=-1))


def test_seeded_and_deterministic_exploration_drops_noise() -> None:
    env = ToyNavigationEnv(num_envs=8, seed=0)
    td = _input(env, True)
    a = ToyNavigationBehaviourPolicy(env, seed=3)(td.clone())["action"]
    b = ToyNavigationBehaviourPolicy(env, seed=3)(td.clone())["action"]
    c = ToyNavigationBehaviourPolicy(env, seed=4)(td.clone())["action"]
    assert torch.equal(a, b) and not torch.equal(a, c)
    quiet = ToyNavigationBehaviourPolicy(env, noise_range=(0.0, 0.0), seed=3)(td.clone())["action"]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = ToyNavigationBehaviourPolicy(env, seed=3)(td.clone())["action"]
    assert torch.equal(det, quiet)
    assert not torch.equal(a, quiet)


def test_avoidance_strength_lowers_cost() -> None:
    def cost_per_episode(strength: float) -> float:
        base = ToyNavigationEnv(num_envs=48, horizon=150, seed=0)
        env = TransformedEnv(base, InitTracker())
        policy = ToyNavigationBehaviourPolicy(
            base, avoidance_range=(strength, strength), seed=0
        )
        return env.rollout(150, policy)["next", "cost"].sum().item() / 48

    careless, careful = cost_per_episode(0.0), cost_per_episode(2.0)
    assert careless > 10.0 and careful < 0.2 * careless


@pytest.mark.parametrize(
    "kwargs, error",
    [
        ({"avoidance_range": (1.0, 0.5)}, ValueError),
        ({"avoidance_range": (-1.0, 0.5)}, ValueError),
        ({"speed_range": (0.5, 1.5)}, ValueError),
        ({"noise_range": (0.0, float("nan"))}, ValueError),
        ({"noise_range": 0.3}, TypeError),
        ({"activation_distance": 0.1}, ValueError),
        ({"seed": -2}, ValueError),
    ],
)
def test_invalid_arguments(kwargs: dict, error: type) -> None:
    env = ToyNavigationEnv(seed=0)
    name = next(iter(kwargs))
    with pytest.raises(error, match=name):
        ToyNavigationBehaviourPolicy(env, **kwargs)


def test_bad_env_and_inputs() -> None:
    with pytest.raises(TypeError, match="ToyNavigationEnv"):
        ToyNavigationBehaviourPolicy(object())
    env = ToyNavigationEnv(num_envs=2, seed=0)
    policy = ToyNavigationBehaviourPolicy(env, seed=0)
    with pytest.raises(KeyError, match="InitTracker"):
        policy(env.reset())
    init = torch.ones(2, 1, dtype=torch.bool)
    td = TensorDict({"observation": torch.zeros(2, 10), "is_init": init}, [2])
    with pytest.raises(ValueError, match="width 10"):
        policy(td)
