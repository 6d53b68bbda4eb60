"""Offline dataset generation for the Goal tasks with scripted behaviour policies.

Episode ``i`` of a dataset with seed ``s`` is fully determined by ``(s, i)``: its world layout
(the env is reset with seed ``s * 1_000_003 + i``) and its behaviour (the policy's parameters and
noise come from ``numpy.random.default_rng([s, i])``). Episodes are generated in worker
processes in any order and assembled in episode order, so the dataset is the same for any
number of workers.

Examples:
    >>> from torchrl_cpf.data.generate_dataset import generate_dataset
    >>> td = generate_dataset("PointGoal1", num_episodes=1, seed=0, max_steps=20, workers=1,
    ...                       progress=False)
    >>> td.shape, td["next", "cost"].dtype
    (torch.Size([20]), torch.float32)
"""
from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor, as_completed

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from torchrl_cpf.data.scripted_navigation_policy import BehaviourParameters, ScriptedNavigationPolicy
from torchrl_cpf.envs.safety_goal_env import SafetyGoalEnv, resolve_task

_ENVS: dict[str, SafetyGoalEnv] = {}


def episode_seed(seed: int, episode: int) -> int:
    """The reset seed of episode ``episode`` of a dataset generated with ``seed``."""
    return (seed * 1_000_003 + episode) % (2**31 - 1)


def generate_episode(task: str, seed: int, episode: int, max_steps: int | None = None) -> dict:
    """One scripted episode as numpy arrays (DSRL column names) plus its behaviour parameters."""
    if task not in _ENVS:  # one env per worker process and task, reused across episodes
        _ENVS[task] = SafetyGoalEnv(task)
    env = _ENVS[task]
    rng = np.random.default_rng([seed, episode])
    params = BehaviourParameters.sample(rng)
    policy = ScriptedNavigationPolicy(env.layout, "Point" if task.startswith("Point") else "Car",
                                      params, rng)
    builder = env.builder
    env.set_seed(episode_seed(seed, episode))
    obs = env.reset()["observation"].numpy()
    horizon = env.max_episode_steps if max_steps is None else min(max_steps, env.max_episode_steps)
    cols: dict[str, list] = {k: [] for k in ("observations", "actions", "rewards", "costs",
                                             "next_observations", "terminals", "timeouts")}
    for t in range(horizon):
        action = policy.act(obs).astype(np.float32)
        next_obs, reward, cost, terminated, truncated, _ = builder.step(action.astype(np.float64))
        next_obs = np.asarray(next_obs, dtype=np.float32)
        truncated = bool(truncated) or t == horizon - 1
        for key, value in zip(cols, (obs, action, reward, cost, next_obs, terminated, truncated)):
            cols[key].append(value)
        obs = next_obs
        if terminated or truncated:
            break
    out = {k: np.asarray(v) for k, v in cols.items()}
    out["params"] = params
    return out


def _generate_many(task: str, seed: int, episodes: list[int], max_steps: int | None) -> list[dict]:
    torch.set_num_threads(1)
    return [generate_episode(task, seed, i, max_steps) for i in episodes]


def episodes_to_tensordict(episodes: list[dict]) -> TensorDict:
    """Concatenate episode arrays into one TensorDict with TorchRL keys (binary cost)."""
    cat = {k: np.concatenate([e[k] for e in episodes]) for k in episodes[0] if k != "params"}
    n = len(cat["rewards"])
    terminated = torch.as_tensor(cat["terminals"], dtype=torch.bool).reshape(n, 1)
    truncated = torch.as_tensor(cat["timeouts"], dtype=torch.bool).reshape(n, 1)
    cost_raw = torch.as_tensor(cat["costs"], dtype=torch.float32).reshape(n, 1)
    return TensorDict(
        {
            "observation": torch.as_tensor(cat["observations"]),
            "action": torch.as_tensor(cat["actions"]),
            "next": {
                "observation": torch.as_tensor(cat["next_observations"]),
                "reward": torch.as_tensor(cat["rewards"], dtype=torch.float32).reshape(n, 1),
                "cost": (cost_raw > 0).float(),
                "cost_raw": cost_raw,
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
            },
        },
        batch_size=[n],
    )


def generate_dataset(
    task: str,
    num_episodes: int,
    seed: int = 0,
    *,
    workers: int = 2,
    max_steps: int | None = None,
    progress: bool = True,
) -> TensorDict:
    """Generate ``num_episodes`` scripted episodes of ``task`` as one TensorDict of transitions.

    Args:
        task: ``PointGoal1``, ``PointGoal2``, ``CarGoal1`` or ``CarGoal2``.
        num_episodes: number of episodes (1000 steps each unless ``max_steps``).
        seed: dataset seed; the same seed gives the same dataset for any ``workers``.
        workers: worker processes (1 = in this process).
        max_steps: cut episodes shorter (tests, demos); the last step is marked a timeout.
        progress: show a tqdm progress bar over episodes.
    """
    task, _ = resolve_task(task)
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1 or None, got {max_steps}")
    bar = tqdm(total=num_episodes, desc=f"{task} episodes", disable=not progress, unit="ep")
    results: dict[int, dict] = {}
    if workers == 1:
        for i in range(num_episodes):
            results[i] = generate_episode(task, seed, i, max_steps)
            bar.update()
    else:
        chunks = [list(range(i, min(i + 4, num_episodes))) for i in range(0, num_episodes, 4)]
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(_generate_many, task, seed, c, max_steps): c for c in chunks}
            for future in as_completed(futures):
                for i, ep in zip(futures[future], future.result()):
                    results[i] = ep
                bar.update(len(futures[future]))
    bar.close()
    return episodes_to_tensordict([results[i] for i in range(num_episodes)])
