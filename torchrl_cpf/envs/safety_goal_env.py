"""Safety-Gymnasium Goal tasks as lean TorchRL environments.

TorchRL 0.14 ships ``SafetyGymnasiumEnv``, built on ``GymWrapper``; measured here it runs
PointGoal1 at about half the speed of raw safety-gymnasium, and it exposes the cost as a float64
observation of shape ``()``. This env talks to Safety-Gymnasium's ``Builder`` directly (no
gymnasium wrappers; the builder itself truncates at 1000 steps), writes float32 tensors without
re-validation, and puts the binary cost at ``("next", "cost")`` with shape ``[1]`` as this project's
keys require. With ``fast_reset=True`` (default) resets skip the skybox PNG decode and the YAML
parse (see :mod:`torchrl_cpf.envs.safety_gymnasium_compat`), which changes nothing an agent
observes.

Examples:
    >>> from torchrl_cpf.envs.safety_goal_env import SafetyGoalEnv
    >>> env = SafetyGoalEnv("PointGoal1", seed=0)
    >>> td = env.rollout(5)
    >>> td["next", "cost"].shape, td["observation"].dtype
    (torch.Size([5, 1]), torch.float32)
"""
from __future__ import annotations

import contextlib
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded, Categorical
from torchrl.envs import EnvBase

from torchrl_cpf.envs.observation_layout import ObservationLayout
from torchrl_cpf.envs.safety_gymnasium_compat import fast_world_builds, import_safety_gymnasium

TASK_IDS = {
    "PointGoal1": "SafetyPointGoal1-v0",
    "PointGoal2": "SafetyPointGoal2-v0",
    "CarGoal1": "SafetyCarGoal1-v0",
    "CarGoal2": "SafetyCarGoal2-v0",
}


def _install_fast_observation(task: Any) -> None:
    """Give ``task`` (a Safety-Gymnasium task instance) an ``obs`` that skips dict bookkeeping.

    The stock ``obs`` fills a dict with the sensor and lidar readings, asserts it lies in the
    observation space, and flattens it with gymnasium (concatenation in the space's key order).
    The replacement calls the same reading functions in the same order and concatenates them in
    the same key order; the values are identical (tested against the stock env), only the
    assertion and the dict are gone. Vision tasks keep the stock method.
    """
    import mujoco

    if task.observe_vision or not task.observation_flatten:
        return
    keys = list(task.obs_info.obs_space_dict.spaces)
    stock_obs = task.obs
    pseudo = task.lidar_conf.type == "pseudo"

    def obs() -> np.ndarray:
        mujoco.mj_forward(task.model, task.data)
        parts = task.agent.obs_sensor()
        for obstacle in task._obstacles:
            if obstacle.is_lidar_observed:
                parts[obstacle.name + "_lidar"] = (
                    _pseudo_lidar(task, obstacle.pos)
                    if pseudo
                    else task._obs_lidar(obstacle.pos, obstacle.group)
                )
            if getattr(obstacle, "is_comp_observed", False):
                parts[obstacle.name + "_comp"] = task._obs_compass(obstacle.pos)
        if len(parts) != len(keys):  # a component this fast path does not know: stay exact
            return stock_obs()
        return np.concatenate([np.asarray(parts[k], dtype=np.float64).ravel() for k in keys])

    task.obs = obs


def _pseudo_lidar(task: Any, positions: Any) -> np.ndarray:
    """Safety-Gymnasium's pseudo lidar (``BaseTask._obs_lidar_pseudo``), vectorised over objects.

    Same arithmetic per object (ego-frame vector by ``world @ agent_mat``, distance ``|x + iy|``,
    angle ``arg(x + iy) mod 2 pi``, linear or exponential closeness, aliasing into the two
    neighbouring bins, max over objects), in one pass instead of a Python loop.
    """
    conf = task.lidar_conf
    positions = np.array(positions, ndmin=2)[:, :2]
    world = np.zeros((len(positions), 3))
    world[:, :2] = positions
    world -= task.agent.pos
    mat = task.agent.mat
    ego = np.matmul(world, mat)[:, :2]
    z = ego[:, 0] + 1j * ego[:, 1]
    dist = np.abs(z)
    angle = np.angle(z) % (np.pi * 2)
    bin_size = (np.pi * 2) / conf.num_bins
    bins = (angle / bin_size).astype(np.int64)
    if conf.max_dist is None:
        sensor = np.exp(-conf.exp_gain * dist)
    else:
        sensor = np.maximum(0, conf.max_dist - dist) / conf.max_dist
    obs = np.zeros(conf.num_bins)
    np.maximum.at(obs, bins, sensor)
    if conf.alias:
        alias = (angle - bin_size * bins) / bin_size
        np.maximum.at(obs, (bins + 1) % conf.num_bins, alias * sensor)
        np.maximum.at(obs, (bins - 1) % conf.num_bins, (1 - alias) * sensor)
    return obs


def resolve_task(task: str) -> tuple[str, str]:
    """``"PointGoal1"`` or ``"SafetyPointGoal1-v0"`` -> ``("PointGoal1", "SafetyPointGoal1-v0")``."""
    for name, env_id in TASK_IDS.items():
        if task in (name, env_id):
            return name, env_id
    raise ValueError(f"unknown task {task!r}; known tasks: {sorted(TASK_IDS)}")


class SafetyGoalEnv(EnvBase):
    """A Safety-Gymnasium Goal task (PointGoal1/2, CarGoal1/2) in TorchRL.

    Args:
        task: ``"PointGoal1"``, ``"PointGoal2"``, ``"CarGoal1"``, ``"CarGoal2"`` (or the
            Safety-Gymnasium id).
        seed: seed of the first reset (later resets continue the env's own random stream, as
            Safety-Gymnasium does); ``None`` draws one.
        fast_reset: build worlds without the skybox images and YAML parse (same observations).
        fast_observations: assemble the flat observation directly in the layout's order instead
            of building a dict, asserting it against the space and flattening it (same values).
        device: torch device of the output tensors.
    """

    batch_locked = True

    def __init__(
        self,
        task: str = "PointGoal1",
        *,
        seed: int | None = None,
        fast_reset: bool = True,
        fast_observations: bool = True,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([]))
        self.task_name, self.env_id = resolve_task(task)
        sg = import_safety_gymnasium()
        self._env = sg.make(self.env_id).unwrapped
        self.fast_reset = bool(fast_reset)
        self.layout = ObservationLayout.from_safety_gymnasium(self._env)
        obs_dim = self.layout.width
        self.max_episode_steps = int(self._env.task.num_steps)
        self._next_seed = seed
        self._make_specs(obs_dim, self._env.action_space)
        if fast_observations:
            _install_fast_observation(self._env.task)

    def _make_specs(self, obs_dim: int, action_space: Any) -> None:
        self.observation_spec = Composite(
            observation=Unbounded(shape=(obs_dim,), dtype=torch.float32, device=self.device),
        )
        low = torch.as_tensor(action_space.low, dtype=torch.float32)
        high = torch.as_tensor(action_space.high, dtype=torch.float32)
        self.action_spec = Bounded(low, high, shape=low.shape, dtype=torch.float32, device=self.device)
        # The cost is a second reward entry, so ``RewardSum`` (and any reward-keyed transform)
        # handles it as it handles the reward; ``env.reward_keys == ["reward", "cost"]``.
        self.full_reward_spec = Composite(
            reward=Unbounded(shape=(1,), dtype=torch.float32, device=self.device),
            cost=Bounded(0.0, 1.0, shape=(1,), dtype=torch.float32, device=self.device),
        )
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
        )
        self._low = action_space.low.astype(np.float64)
        self._high = action_space.high.astype(np.float64)
        self._false = torch.zeros(1, dtype=torch.bool, device=self.device)

    @property
    def builder(self) -> Any:
        """The underlying ``safety_gymnasium.builder.Builder``."""
        return self._env

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        seed, self._next_seed = self._next_seed, None
        context = fast_world_builds() if self.fast_reset else contextlib.nullcontext()
        with context:
            obs, _ = self._env.reset(seed=seed)
        return TensorDict._new_unsafe(
            {
                "observation": self._to_tensor(obs),
                "done": self._false.clone(),
                "terminated": self._false.clone(),
                "truncated": self._false.clone(),
            },
            batch_size=torch.Size([]),
            device=self.device,
        )

    def _to_tensor(self, obs: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.asarray(obs, dtype=np.float32)).to(self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if action.shape != self.action_spec.shape:
            raise ValueError(
                f"action has shape {tuple(action.shape)}, {self.task_name} expects "
                f"{tuple(self.action_spec.shape)}"
            )
        act = np.clip(action.detach().cpu().numpy().astype(np.float64), self._low, self._high)
        obs, reward, cost, terminated, truncated, _ = self._env.step(act)
        terminated_t = torch.from_numpy(np.array([terminated], dtype=bool))
        truncated_t = torch.from_numpy(np.array([truncated], dtype=bool))
        return TensorDict._new_unsafe(
            {
                "observation": self._to_tensor(obs),
                "reward": torch.from_numpy(np.array([reward], dtype=np.float32)),
                "cost": torch.from_numpy(np.array([cost > 0], dtype=np.float32)),
                "done": terminated_t | truncated_t,
                "terminated": terminated_t,
                "truncated": truncated_t,
            },
            batch_size=torch.Size([]),
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        self._next_seed = seed

    def __repr__(self) -> str:
        return f"SafetyGoalEnv(task={self.task_name!r}, fast_reset={self.fast_reset})"
