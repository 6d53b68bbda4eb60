"""Tests of collect_toy_dataset: layout of the buffer, determinism, reward-cost spread."""
from __future__ import annotations

import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_cpf.data.toy_dataset import collect_toy_dataset
from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv


@pytest.fixture(scope="module")
def dataset() -> TensorDictReplayBuffer:
    return collect_toy_dataset(48, seed=0, num_envs=20)


def test_buffer_layout(dataset: TensorDictReplayBuffer) -> None:
    assert isinstance(dataset, TensorDictReplayBuffer)
    assert isinstance(dataset.storage, LazyTensorStorage)
    data = dataset[:]
    assert len(dataset) == 48 * 200
    for key in ["observation", "action", ("next", "observation"), ("next", "reward"),
                ("next", "cost"), ("next", "done"), ("next", "terminated"), ("next", "truncated")]:
        assert key in data.keys(True), key
    assert "is_init" not in data.keys() and ("next", "is_init") not in data.keys(True)
    assert data["next", "cost"].dtype == torch.float32 and data["next", "cost"].shape == (9600, 1)
    assert set(data["next", "cost"].unique().tolist()) <= {0.0, 1.0}
    episode = data["episode"].reshape(48, 200)
    assert torch.equal(episode, torch.arange(48)[:, None].expand(48, 200))
    truncated = data["next", "truncated"].reshape(48, 200)
    assert truncated[:, -1].all() and not truncated[:, :-1].any()
    # consecutive transitions within an episode chain: next observation -> observation
    obs = data["observation"].reshape(48, 200, -1)
    nobs = data["next", "observation"].reshape(48, 200, -1)
    assert torch.equal(obs[:, 1:], nobs[:, :-1])


def test_costs_are_the_true_costs(dataset: TensorDictReplayBuffer) -> None:
    data = dataset[:]
    env = ToyNavigationEnv()
    assert torch.equal(env.true_cost(data["observation"], data["action"]), data["next", "cost"])


def test_dataset_spans_safe_and_unsafe_episodes(dataset: TensorDictReplayBuffer) -> None:
    data = dataset[:]
    cost = torch.zeros(48).index_add_(0, data["episode"], data["next", "cost"].squeeze(-1))
    reward = torch.zeros(48).index_add_(0, data["episode"], data["next", "reward"].squeeze(-1))
    assert (cost == 0).sum() >= 8  # safe episodes
    assert (cost >= 20).sum() >= 4  # clearly unsafe ones
    assert reward.max() > 10.0 and reward.std() > 1.0


def test_deterministic_by_seed() -> None:
    kwargs = {"env_kwargs": {"horizon": 30}, "num_envs": 3}
    a = collect_toy_dataset(5, seed=9, **kwargs)[:]
    b = collect_toy_dataset(5, seed=9, **kwargs)[:]
    c = collect_toy_dataset(5, seed=10, **kwargs)[:]
    assert (a == b).all()
    assert not torch.equal(a["observation"], c["observation"])
    assert a.batch_size == torch.Size([150])
    assert sorted(a["episode"].unique().tolist()) == [0, 1, 2, 3, 4]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_episodes": 0}, "num_episodes"),
        ({"num_episodes": 2, "seed": -1}, "seed"),
        ({"num_episodes": 2, "num_envs": 0}, "num_envs"),
        ({"num_episodes": 2, "env_kwargs": {"seed": 3}}, "seed"),
        ({"num_episodes": 2, "env_kwargs": {"num_envs": 3}}, "num_envs"),
        ({"num_episodes": 2, "policy_kwargs": {"seed": 3}}, "seed"),
        ({"num_episodes": 2, "env_kwargs": {"horizon": 0}}, "horizon"),
    ],
)
def test_invalid_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        collect_toy_dataset(**kwargs)
