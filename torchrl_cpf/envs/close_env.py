"""Close a TorchRL environment without changing torch's intra-op thread count.

TorchRL's batched envs (``SerialEnv``, ``ParallelEnv``) reset the thread count when they close,
to ``min(torchrl._THREAD_POOL_INIT, torch.get_num_threads() + num_workers)``, where the first
term is the thread count when ``torchrl`` was imported (the number of cores). A recipe that
imported torchrl and then asked for ``threads=1`` ran on every core after its first evaluation
env closed: two sweeps on a 2-core machine then oversubscribe it with 4 threads.
"""
from __future__ import annotations

import torch
from torchrl.envs import EnvBase

__all__ = ["close_env"]


def close_env(env: EnvBase, raise_if_closed: bool = True) -> None:
    """``env.close(raise_if_closed=...)``, then the thread count it had before.

    Examples:
        >>> import torch
        >>> from torchrl_cpf.envs.close_env import close_env
        >>> from torchrl_cpf.envs.make_env import make_env
        >>> before = torch.get_num_threads()
        >>> env = make_env("PointGoal1", seed=0, num_envs=2)
        >>> _ = env.reset()
        >>> close_env(env)
        >>> torch.get_num_threads() == before
        True
    """
    threads = torch.get_num_threads()
    try:
        env.close(raise_if_closed=raise_if_closed)
    finally:
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
