"""Batched envs of make_env close without changing torch's thread count (TorchRL's reset it)."""
from __future__ import annotations

import pytest
import torch
import torchrl
from torchrl.envs import SerialEnv

from torchrl_cpf.envs import ThreadKeepingSerialEnv, ToyNavigationEnv, make_env


@pytest.fixture
def one_thread(monkeypatch):
    """One intra-op thread, with torchrl believing it was imported with two."""
    before = torch.get_num_threads()
    monkeypatch.setattr(torchrl, "_THREAD_POOL_INIT", 2)
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _started(cls: type) -> SerialEnv:
    env = cls(2, ToyNavigationEnv)
    env.reset()
    return env


def test_torchrl_close_raises_the_thread_count(one_thread):
    """The behaviour these envs exist for (if TorchRL stops doing this, they are moot)."""
    env = _started(SerialEnv)
    env.close()
    assert torch.get_num_threads() == 2


def test_thread_keeping_close_keeps_the_thread_count(one_thread):
    env = _started(ThreadKeepingSerialEnv)
    env.close()
    assert env.is_closed
    assert torch.get_num_threads() == 1


def test_raise_if_closed_is_passed_on_and_the_count_still_restored(one_thread):
    env = _started(ThreadKeepingSerialEnv)
    env.close()
    env.close(raise_if_closed=False)  # a second close is allowed when asked
    with pytest.raises(RuntimeError):
        env.close()  # and refused by default, as TorchRL's close
    assert torch.get_num_threads() == 1


def test_make_env_batches_keep_the_count_also_inside_a_transformed_env(one_thread):
    env = make_env("PointGoal1", seed=0, num_envs=2, episode_returns=True)  # TransformedEnv
    assert isinstance(env.base_env, ThreadKeepingSerialEnv)
    env.reset()
    env.close()
    assert torch.get_num_threads() == 1
