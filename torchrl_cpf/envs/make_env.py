"""``make_env``: the benchmark tasks as TorchRL environments.

Examples:
    >>> from torchrl_cpf.envs.make_env import make_env
    >>> env = make_env("PointGoal1", seed=0, episode_returns=True)
    >>> td = env.rollout(3)
    >>> sorted(k for k in td["next"].keys() if "episode" in k)
    ['episode_cost', 'episode_reward']
"""
from __future__ import annotations

from functools import partial

from torchrl.envs import EnvBase, RewardSum, TransformedEnv

from torchrl_cpf.envs.safety_goal_env import SafetyGoalEnv, resolve_task
from torchrl_cpf.envs.thread_keeping_batched_env import (ThreadKeepingParallelEnv,
                                                         ThreadKeepingSerialEnv)


def make_env(
    task: str = "PointGoal1",
    *,
    seed: int | None = None,
    num_envs: int = 1,
    parallel: bool = False,
    fast_reset: bool = True,
    episode_returns: bool = False,
    device: str = "cpu",
) -> EnvBase:
    """Build a Safety-Gymnasium Goal task (``PointGoal1/2``, ``CarGoal1/2``) for TorchRL.

    Args:
        task: task name or Safety-Gymnasium id.
        seed: seed of the first reset; with ``num_envs > 1`` worker ``i`` gets ``seed + i``.
        num_envs: ``1`` returns the env itself; more returns a ``SerialEnv`` (or ``ParallelEnv``
            with ``parallel=True``, one process per env) of that many, whose ``close()`` keeps
            torch's thread count (:mod:`~torchrl_cpf.envs.thread_keeping_batched_env`).
        parallel: use worker processes for ``num_envs > 1``.
        fast_reset: skip the skybox decode and YAML parse on reset (same observations).
        episode_returns: append ``RewardSum`` writing ``episode_reward`` and ``episode_cost``.
        device: device of the output tensors.

    Returns:
        A TorchRL env with ``"observation"`` (float32, 60-d Point, 72-d Car), ``"action"``
        (2-d in [-1, 1]) and ``("next", "reward")``, ``("next", "cost")`` (binary float32 [1]).
    """
    resolve_task(task)  # fail fast on an unknown name, before any worker starts
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if num_envs == 1:
        env: EnvBase = SafetyGoalEnv(task, seed=seed, fast_reset=fast_reset, device=device)
    else:
        factories = [
            partial(
                SafetyGoalEnv,
                task,
                seed=None if seed is None else seed + i,
                fast_reset=fast_reset,
                device=device,
            )
            for i in range(num_envs)
        ]
        cls = ThreadKeepingParallelEnv if parallel else ThreadKeepingSerialEnv
        env = cls(num_envs, factories, device=device)
    if episode_returns:
        env = TransformedEnv(
            env, RewardSum(in_keys=["reward", "cost"], out_keys=["episode_reward", "episode_cost"])
        )
    return env
