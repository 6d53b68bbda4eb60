"""Safety-Gymnasium Goal tasks as lean TorchRL environments.

TorchRL 0.14 ships ``SafetyGymnasiumEnv``, built on ``GymWrapper``; measured here it runs
PointGoal1 at about half the speed of raw safety-gymnasium, and it exposes the cost as a float64
observation of shape ``()``. This env talks to Safety-Gymnasium's ``Builder`` directly (no
gymnasium wrappers; the builder itself truncates at 1000 steps), writes float32 tensors without
re-validation, and puts the binary cost at ``("next", "cost")`` with shape ``[1]`` as this project's
keys require. With ``fast_reset=True`` (default) resets skip the skybox PNG decode and the YAML
parse (see :mod:`torchrl_cpf.envs.safety_gymnasium_compat`), and with ``fast_observations`` and
``fast_reward_cost`` (defaults) the task's observation, goal distance and hazard cost are computed
by exact vectorised replacements (:class:`_FastGoalTask`); neither changes anything an agent
observes (tested bit for bit in float64 against the stock functions).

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

import mujoco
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


# Bodies whose positions a Goal task's obstacles report (``obstacle.pos``), by obstacle name.
_OBSTACLE_BODIES = {
    "goal": lambda obstacle: ["goal"],
    "hazards": lambda obstacle: [f"hazard{i}" for i in range(obstacle.num)],
    "vases": lambda obstacle: [f"vase{i}" for i in range(obstacle.num)],
}


class _FastGoalTask:
    """Exact, faster replacements for a Safety-Gymnasium Goal task's per-step functions.

    The stock functions look bodies and sensors up by name (``data.body("hazard3")``) and loop
    over objects in Python. These read the same ``data.xpos`` / ``data.xmat`` / ``sensordata``
    rows through indices cached per compiled model (refreshed when a reset rebuilds the model) and
    do the same float64 arithmetic, in the same order per object, vectorised over objects:

    * :meth:`obs` replaces ``task.obs`` (flat, non-vision observations with pseudo lidar): the
      dict, the space assertion and the gymnasium flatten are skipped; the values are the ones
      the stock method returns, bit for bit (tested).
    * :meth:`dist_goal` replaces ``task.dist_goal`` (reward shaping and ``goal_achieved``).
    * :meth:`hazards_cost` replaces ``task.hazards.cal_cost``.

    Examples:
        >>> from torchrl_cpf.envs.safety_goal_env import SafetyGoalEnv, _FastGoalTask
        >>> env = SafetyGoalEnv("PointGoal1", seed=0, fast_observations=False,
        ...                     fast_reward_cost=False)
        >>> _ = env.reset()
        >>> task = env.builder.task
        >>> fast = _FastGoalTask(task, env.layout)
        >>> bool((fast.obs() == task.obs()).all()), fast.dist_goal() == task.dist_goal()
        (True, True)
    """

    def __init__(self, task: Any, layout: ObservationLayout) -> None:
        self._task = task
        self._model: Any = None
        agent = task.agent
        self._lidar_obstacles = [o for o in task._obstacles if o.is_lidar_observed]
        self.hazards = next((o for o in task._obstacles if o.name == "hazards"), None)
        # sensor readings copied straight from ``sensordata`` vs ones the agent post-processes
        info = agent.sensor_info
        direct = [*agent.sensor_conf.sensors, *info.hinge_vel_names, *info.ballangvel_names]
        if info.freejoint_qvel_name:
            direct.append(info.freejoint_qvel_name)
        processed = [info.freejoint_pos_name] if info.freejoint_pos_name else []
        if agent.sensor_conf.sensors_angle_components:  # sin/cos of hinges, quaternion matrices
            processed += [*info.hinge_pos_names, *info.ballquat_names]
        else:
            direct += [*info.hinge_pos_names, *info.ballquat_names]
        self._direct_sensors = direct
        self._processed_sensors = processed
        lidar_keys = [o.name + "_lidar" for o in self._lidar_obstacles]
        self.width = layout.width
        self.supports_obs = (
            not task.observe_vision
            and task.observation_flatten
            and task.lidar_conf.type == "pseudo"
            and all(o.name in _OBSTACLE_BODIES for o in self._lidar_obstacles)
            and set(layout) == {*direct, *processed, *lidar_keys}  # e.g. no compass, no vision
        )
        if self.supports_obs:  # output columns of each reading, in the layout's order
            self._processed_cols = [layout[name] for name in processed]
            self._direct_cols = self._columns(layout, direct)
            self._lidar_cols = self._columns(layout, lidar_keys)

    @staticmethod
    def _columns(layout: ObservationLayout, names: list[str]) -> np.ndarray:
        return np.concatenate(
            [np.arange(layout[n].start, layout[n].stop) for n in names] or [np.zeros(0, int)]
        )

    def _refresh(self) -> None:
        """Cache body rows and sensor addresses of the task's current (possibly rebuilt) model."""
        model = self._task.model
        if model is self._model:
            return
        self._agent_row = model.body("agent").id
        self._goal_row = model.body("goal").id if hasattr(self._task, "goal") else None
        self._hazard_rows = (
            np.array([model.body(f"hazard{i}").id for i in range(self.hazards.num)], dtype=int)
            if self.hazards is not None
            else None
        )
        if self.supports_obs:
            rows, bins = [], []
            num_bins = self._task.lidar_conf.num_bins
            for g, obstacle in enumerate(self._lidar_obstacles):
                names = _OBSTACLE_BODIES[obstacle.name](obstacle)
                rows += [model.body(name).id for name in names]
                bins += [g * num_bins] * len(names)
            self._lidar_rows = np.array(rows, dtype=int)
            self._lidar_offsets = np.array(bins, dtype=np.int64)
            sensor_rows = []
            for name in self._direct_sensors:
                sensor = model.sensor(name)
                adr, dim = int(model.sensor_adr[sensor.id]), int(model.sensor_dim[sensor.id])
                sensor_rows.append(np.arange(adr, adr + dim))
            self._sensor_rows = np.concatenate(sensor_rows or [np.zeros(0, int)])
        self._model = model

    def dist_goal(self) -> np.float64:
        """``task.dist_goal()``: XY distance from the agent to the goal."""
        self._refresh()
        xpos = self._task.data.xpos
        goal, agent = xpos[self._goal_row], xpos[self._agent_row]
        dx, dy = goal[0] - agent[0], goal[1] - agent[1]
        return np.sqrt(dx * dx + dy * dy)

    def hazards_cost(self) -> dict:
        """``task.hazards.cal_cost()``: ``cost * (size - d)`` summed over hazards within size."""
        hazards = self.hazards
        if not hazards.is_constrained:
            return {}
        self._refresh()
        xpos = self._task.data.xpos
        delta = xpos[self._hazard_rows, :2] - xpos[self._agent_row, :2]
        dist = np.sqrt(np.sum(delta * delta, axis=1))
        total = 0
        for i in np.flatnonzero(dist <= hazards.size):  # in hazard order, as the stock loop adds
            total += hazards.cost * (hazards.size - dist[i])
        return {"cost_hazards": total}

    def _lidar(self, data: Any) -> np.ndarray:
        """All pseudo lidars (``BaseTask._obs_lidar_pseudo``), concatenated in obstacle order."""
        conf = self._task.lidar_conf
        num_bins = conf.num_bins
        agent_pos = data.xpos[self._agent_row]
        agent_mat = data.xmat[self._agent_row].reshape(3, 3)
        world = np.zeros((len(self._lidar_rows), 3))
        world[:, :2] = data.xpos[self._lidar_rows, :2]
        world -= agent_pos
        # one (1, 3) @ (3, 3) product per object: the very product the stock ``_ego_xy`` takes
        # (a single (n, 3) @ (3, 3) product rounds differently in the last bit)
        ego = np.matmul(world[:, None, :], agent_mat)[:, 0]
        z = ego[:, 0] + 1j * ego[:, 1]
        dist = np.abs(z)  # complex abs, as the stock; np.hypot rounds differently
        angle = np.angle(z) % (np.pi * 2)
        bin_size = (np.pi * 2) / num_bins
        bins = (angle / bin_size).astype(np.int64)
        if conf.max_dist is None:
            sensor = np.exp(-conf.exp_gain * dist)
        else:
            sensor = np.maximum(0, conf.max_dist - dist) / conf.max_dist
        offsets = self._lidar_offsets
        out = np.zeros(len(self._lidar_obstacles) * num_bins)
        if conf.alias:
            alias = (angle - bin_size * bins) / bin_size
            index = np.concatenate(
                [offsets + bins, offsets + (bins + 1) % num_bins, offsets + (bins - 1) % num_bins]
            )
            value = np.concatenate([sensor, alias * sensor, (1 - alias) * sensor])
            np.maximum.at(out, index, value)
        else:
            np.maximum.at(out, offsets + bins, sensor)
        return out

    def obs(self) -> np.ndarray:
        """``task.obs()``: the flat float64 observation."""
        task = self._task
        mujoco.mj_forward(task.model, task.data)
        self._refresh()
        data = task.data
        out = np.empty(self.width)
        out[self._direct_cols] = data.sensordata[self._sensor_rows]
        if self._processed_sensors:
            readings = task.agent.obs_sensor()
            for name, cols in zip(self._processed_sensors, self._processed_cols):
                out[cols] = np.asarray(readings[name], dtype=np.float64).ravel()
        out[self._lidar_cols] = self._lidar(data)
        return out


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
        self._next_seed = seed
        self._make_specs(obs_dim, self._env.action_space)
        task = self._env.task
        fast = _FastGoalTask(task, self.layout)
        if fast_observations and fast.supports_obs:
            task.obs = fast.obs
        if fast_reward_cost:
            if hasattr(task, "goal"):
                task.dist_goal = fast.dist_goal
            if fast.hazards is not None:
                fast.hazards.cal_cost = fast.hazards_cost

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
        self._next_seed = seed

    def __repr__(self) -> str:
        return f"SafetyGoalEnv(task={self.task_name!r}, fast_reset={self.fast_reset})"
