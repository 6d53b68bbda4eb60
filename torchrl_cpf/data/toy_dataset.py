"""Offline datasets on :class:`~torchrl_cpf.envs.toy_navigation_env.ToyNavigationEnv`.

Examples:
    >>> from torchrl_cpf.data.toy_dataset import collect_toy_dataset
    >>> rb = collect_toy_dataset(4, seed=0, env_kwargs={"horizon": 20})
    >>> len(rb), rb[:]["next", "cost"].shape
    (80, torch.Size([80, 1]))
    >>> sorted(rb[:]["episode"].unique().tolist())
    [0, 1, 2, 3]
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import InitTracker, TransformedEnv

from torchrl_cpf.data.toy_navigation_behaviour_policy import ToyNavigationBehaviourPolicy
from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv

# The policy's generator is seeded from the dataset seed through this offset, so that the env's
# and the policy's random streams differ for the same seed.
_POLICY_SEED_OFFSET = 1_000_003


def collect_toy_dataset(
    num_episodes: int,
    seed: int = 0,
    *,
    num_envs: int = 64,
    env_kwargs: Mapping[str, Any] | None = None,
    policy_kwargs: Mapping[str, Any] | None = None,
    batch_size: int | None = None,
) -> TensorDictReplayBuffer:
    """Roll the scripted behaviour policy for ``num_episodes`` full episodes.

    Episodes are collected ``num_envs`` at a time (one vectorised env); every episode lasts the
    env's ``horizon``, so the buffer holds ``num_episodes * horizon`` transitions, stored episode
    after episode in time order. Deterministic by ``seed``.

    Args:
        num_episodes: number of episodes (>= 1).
        seed: seeds the env (``seed``) and the policy (``seed + 1_000_003``).
        num_envs: episodes collected in parallel per round.
        env_kwargs: keyword arguments of :class:`ToyNavigationEnv` (``num_envs``/``seed`` excluded).
        policy_kwargs: keyword arguments of :class:`ToyNavigationBehaviourPolicy` (``seed``
            excluded).
        batch_size: the replay buffer's default sample size.

    Returns:
        A ``TensorDictReplayBuffer`` over a ``LazyTensorStorage`` with ``"observation"``,
        ``"action"``, ``"done"``/``"terminated"``/``"truncated"``, ``("next", ...)`` for
        ``"observation"``, ``"reward"``, ``"cost"`` and the done flags, and ``"episode"``
        (int64 ``[N]``, the episode index).

    Examples:
        >>> rb = collect_toy_dataset(2, seed=3, env_kwargs={"horizon": 10})
        >>> rb[:]["action"].shape
        torch.Size([20, 2])
    """
    if isinstance(num_episodes, bool) or not isinstance(num_episodes, int) or num_episodes < 1:
        raise ValueError(f"num_episodes must be an int >= 1, got {num_episodes!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
    env_kwargs = dict(env_kwargs or {})
    policy_kwargs = dict(policy_kwargs or {})
    for key in ("num_envs", "seed"):
        if key in env_kwargs:
            raise ValueError(f"env_kwargs may not set {key!r}; pass it to collect_toy_dataset")
    if "seed" in policy_kwargs:
        raise ValueError("policy_kwargs may not set 'seed'; it is derived from seed")

    width = min(num_envs, num_episodes)
    base = ToyNavigationEnv(num_envs=width, seed=seed, **env_kwargs)
    env = TransformedEnv(base, InitTracker())
    policy = ToyNavigationBehaviourPolicy(base, seed=seed + _POLICY_SEED_OFFSET, **policy_kwargs)
    horizon = base.horizon
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(num_episodes * horizon), batch_size=batch_size
    )
    collected = 0
    for _ in range(math.ceil(num_episodes / width)):
        rollout = env.rollout(horizon, policy, break_when_any_done=False)
        keep = min(width, num_episodes - collected)
        rollout = rollout[:keep].exclude("is_init", ("next", "is_init"))
        episode = torch.arange(collected, collected + keep, dtype=torch.int64)
        rollout.set("episode", episode[:, None].expand(keep, horizon).clone())
        buffer.extend(rollout.reshape(-1))
        collected += keep
    return buffer
