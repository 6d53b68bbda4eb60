"""Safety-Gymnasium Goal tasks as lean TorchRL environments.

TorchRL 0.14 ships ``SafetyGymnasiumEnv``, built on ``GymWrapper``; measured here it runs
PointGoal1 at about half the speed of raw safety-gymnasium, and it exposes the cost as a float64
observation of shape ``()``. This env talks to Safety-Gymnasium's ``Builder`` directly (no
gymnasium wrappers; the builder itself truncates at 1000 steps), writes float32 tensors without
re-validation, and puts the binary cost at ``("next", "cost")`` with shape ``[1]`` as this project's
keys require. With ``fast_reset=True`` (default) resets skip the skybox PNG decode and the YAML
parse (see :mod:`torchrl_cpf.envs.safety_gymnasium_compat`), and with ``fast_observations`` and
``fast_reward_cost`` (defaults) the task's observation, goal distance and hazard cost are computed
by exact vectorised replacements (:class:`~torchrl_cpf.envs.fast_goal_task.FastGoalTask`); neither
changes anything an agent observes (tested bit for bit in float64 against the stock functions).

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

from torchrl_cpf.envs.fast_goal_task import FastGoalTask
from torchrl_cpf.envs.observation_layout import ObservationLayout
from torchrl_cpf.envs.safety_gymnasium_compat import fast_world_builds, import_safety_gymnasium

TASK_IDS = {
    "PointGoal1": "SafetyPointGoal1-v0",
    "PointGoal2": "SafetyPointGoal2-v0",
    "CarGoal1": "SafetyCarGoal1-v0",
    "CarGoal2": "SafetyCarGoal2-v0",
}


def resolve_task(task: str) -> tuple[str, str]:
    """``"PointGoal1"`` or ``"SafetyPointGoal1-v0"`` -> ``("PointGoal1", "SafetyPointGoal1-v0")``."""
    for name, env_id in TASK_IDS.items():
        if task in (name, env_id):
            return name, env_id
    raise ValueError(f"unknown task {task!r}; known tasks: {sorted(TASK_IDS)}")


def _checked_seed(seed: Any) -> int:
    """``seed`` as an int in ``[0, 2**32 - 1]`` (numpy's range), or a clear error."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an int, got {seed!r}")
    if not 0 <= int(seed) <= 2**32 - 1:
        raise ValueError(f"seed must lie in [0, 2**32 - 1], got {seed}")
    return int(seed)


class SafetyGoalEnv(EnvBase):
    """A Safety-Gymnasium Goal task (PointGoal1/2, CarGoal1/2) in TorchRL.

    Args:
        task: ``"PointGoal1"``, ``"PointGoal2"``, ``"CarGoal1"``, ``"CarGoal2"`` (or the
            Safety-Gymnasium id).
        seed: seed of the first reset (later resets continue the env's own random stream, as
            Safety-Gymnasium does); ``None`` draws one. ``env.reset(seed=s)`` reseeds that reset,
            as ``env.set_seed(s)`` before it does. In a ``SerialEnv`` / ``ParallelEnv``,
            ``reset(seed=s)`` gives every worker the same layout; ``set_seed(s)`` gives them
            ``s, s + 1, ...``.
        fast_reset: build worlds without the skybox images and YAML parse (same observations).
        fast_observations: assemble the flat observation directly in the layout's order instead
            of building a dict, asserting it against the space and flattening it (same values).
        fast_reward_cost: compute the distance to the goal (reward shaping, goal reached) and
            the hazard cost from cached body indices, vectorised over hazards (same values).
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
        fast_reward_cost: bool = True,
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
        self._next_seed = None if seed is None else _checked_seed(seed)
        self._make_specs(obs_dim, self._env.action_space)
        task = self._env.task
        fast = FastGoalTask(task, self.layout)
        if fast_observations and fast.supports_obs:
            task.obs = fast.obs
        if fast_reward_cost:
            if hasattr(task, "goal"):
                task.dist_goal = fast.dist_goal
            if fast.hazards is not None:
                fast.hazards.cal_cost = fast.hazards_cost
            if fast.supports_vases_cost:
                fast.vases.cal_cost = fast.vases_cost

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
        self._action_shape = self.action_spec.shape
        self._cpu = torch.device("cpu")
        self._on_cpu = self.device == self._cpu

    @property
    def builder(self) -> Any:
        """The underlying ``safety_gymnasium.builder.Builder``."""
        return self._env

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        # ``env.reset(seed=s)`` (the Gymnasium idiom) is ``env.set_seed(s); env.reset()``: the
        # layout is then a function of ``s`` alone, whatever the env did before.
        seed, self._next_seed = self._next_seed, None
        if kwargs.get("seed") is not None:
            seed = _checked_seed(kwargs["seed"])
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
        if action.shape != self._action_shape:
            raise ValueError(
                f"action has shape {tuple(action.shape)}, {self.task_name} expects "
                f"{tuple(self._action_shape)}"
            )
        act = action.detach().cpu().numpy().astype(np.float64)  # a copy: clipped in place
        np.minimum(np.maximum(act, self._low, out=act), self._high, out=act)
        obs, reward, cost, terminated, truncated, _ = self._env.step(act)
        out = TensorDict._new_unsafe(
            {
                "observation": torch.from_numpy(np.asarray(obs, dtype=np.float32)),
                "reward": torch.from_numpy(np.array([reward], dtype=np.float32)),
                "cost": torch.from_numpy(np.array([cost > 0], dtype=np.float32)),
                "done": torch.from_numpy(np.array([terminated or truncated], dtype=bool)),
                "terminated": torch.from_numpy(np.array([terminated], dtype=bool)),
                "truncated": torch.from_numpy(np.array([truncated], dtype=bool)),
            },
            batch_size=torch.Size([]),
            device=self._cpu,
        )
        return out if self._on_cpu else out.to(self.device)

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        """Skip EnvBase's per-step reshaping and done completion: ``_step`` already writes every
        reward and done entry at its spec's shape and dtype. Type checks still run when
        ``run_type_checks`` is on."""
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        return next_tensordict_out

    def _set_seed(self, seed: int | None) -> None:
        self._next_seed = None if seed is None else _checked_seed(seed)

    def __repr__(self) -> str:
        return f"SafetyGoalEnv(task={self.task_name!r}, fast_reset={self.fast_reset})"
