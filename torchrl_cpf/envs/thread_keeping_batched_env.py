"""Batched envs whose ``close()`` keeps torch's intra-op thread count.

TorchRL's batched envs (``SerialEnv``, ``ParallelEnv``) reset the thread count when they close,
to ``min(torchrl._THREAD_POOL_INIT, torch.get_num_threads() + num_workers)``, where the first
term is the thread count when ``torchrl`` was imported (the number of cores). A recipe that
imported torchrl and then asked for ``threads=1`` ran on every core after its first evaluation
env closed: two sweeps on a 2-core machine then oversubscribed it with 4 threads.
:func:`~torchrl_cpf.envs.make_env.make_env` builds these instead, so every env it returns, and
a ``TransformedEnv`` around one, closes without touching the thread count.

Examples:
    >>> import torch
    >>> from torchrl_cpf.envs.make_env import make_env
    >>> before = torch.get_num_threads()
    >>> env = make_env("PointGoal1", seed=0, num_envs=2)
    >>> type(env).__name__
    'ThreadKeepingSerialEnv'
    >>> _ = env.reset()
    >>> env.close()
    >>> torch.get_num_threads() == before
    True
"""
from __future__ import annotations

import torch
from torchrl.envs import ParallelEnv, SerialEnv

from torchrl_cpf.envs.sub_env_input_selection import SubEnvInputSelection

__all__ = ["ThreadKeepingParallelEnv", "ThreadKeepingSerialEnv"]


class _KeepThreadsOnClose:
    """``close()`` of the batched env, then the thread count it had before."""

    def close(self, *, raise_if_closed: bool = True) -> None:
        threads = torch.get_num_threads()
        try:
            super().close(raise_if_closed=raise_if_closed)
        finally:
            if torch.get_num_threads() != threads:
                torch.set_num_threads(threads)


class ThreadKeepingSerialEnv(_KeepThreadsOnClose, SubEnvInputSelection, SerialEnv):
    """A ``SerialEnv`` whose ``close()`` leaves ``torch.get_num_threads()`` as it was (and
    whose step hands its sub-envs only their input keys:
    :mod:`~torchrl_cpf.envs.sub_env_input_selection`)."""


class ThreadKeepingParallelEnv(_KeepThreadsOnClose, ParallelEnv):
    """A ``ParallelEnv`` whose ``close()`` leaves ``torch.get_num_threads()`` as it was."""
