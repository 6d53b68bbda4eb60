"""close_env: closing a batched env keeps torch's thread count (TorchRL's close resets it)."""
from __future__ import annotations

import pytest
import torch
import torchrl
from torchrl.envs import SerialEnv

from torchrl_cpf.envs import ToyNavigationEnv, close_env


@pytest.fixture
def one_thread(monkeypatch):
    """One intra-op thread, with torchrl believing it was imported with two."""
    before = torch.get_num_threads()
    monkeypatch.setattr(torchrl, "_THREAD_POOL_INIT", 2)
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _started_env() -> SerialEnv:
    env = SerialEnv(2, ToyNavigationEnv)
    env.reset()
    return env


def test_torchrl_close_raises_the_thread_count(one_thread):
    """The behaviour close_env exists for (if TorchRL stops doing this, close_env is moot)."""
    env = _started_env()
    env.close()
    assert torch.get_num_threads() == 2


def test_close_env_keeps_the_thread_count(one_thread):
    env = _started_env()
    close_env(env)
    assert env.is_closed
    assert torch.get_num_threads() == 1


def test_close_env_passes_raise_if_closed_and_still_restores(one_thread):
    env = _started_env()
    close_env(env)
    close_env(env, raise_if_closed=False)  # a second close is allowed when asked
    with pytest.raises(RuntimeError):
        close_env(env)  # and refused by default, as TorchRL's close
    assert torch.get_num_threads() == 1
