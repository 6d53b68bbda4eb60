"""Exact vectorised replacements of a Safety-Gymnasium Goal task's per-step functions.

Every step Safety-Gymnasium calls ``task.obs()`` (observation), ``task.dist_goal()`` (reward
shaping, goal reached), ``task.hazards.cal_cost()`` (hazard cost) and, on level 2,
``task.vases.cal_cost()`` (vase contact and velocity cost). The stock versions look
bodies and sensors up by name and loop over objects in Python, a large part of the step time of
:class:`~torchrl_cpf.envs.safety_goal_env.SafetyGoalEnv`. :class:`FastGoalTask` computes the same
quantities from the same MuJoCo arrays through cached indices, with the same float64 operations in
the same order per object (even the per-object ``(1, 3) @ (3, 3)`` products and complex ``abs``
the stock lidar uses), so its results are equal bit for bit, not merely close; the tests compare
them against the stock functions.

Examples:
    >>> from torchrl_cpf.envs.fast_goal_task import FastGoalTask
    >>> from torchrl_cpf.envs.safety_goal_env import SafetyGoalEnv
    >>> env = SafetyGoalEnv("PointGoal1", seed=0)  # installs a FastGoalTask by default
    >>> isinstance(env.builder.task.obs.__self__, FastGoalTask)
    True
"""
from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from torchrl_cpf.envs.observation_layout import ObservationLayout


# Bodies whose positions a Goal task's obstacles report (``obstacle.pos``), by obstacle name.
_OBSTACLE_BODIES = {
    "goal": lambda obstacle: ["goal"],
    "hazards": lambda obstacle: [f"hazard{i}" for i in range(obstacle.num)],
    "vases": lambda obstacle: [f"vase{i}" for i in range(obstacle.num)],
}


class FastGoalTask:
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
    * :meth:`vases_cost` replaces ``task.vases.cal_cost`` (where ``supports_vases_cost``: no
      displacement cost, which no Goal level sets).

    Examples:
        >>> from torchrl_cpf.envs.fast_goal_task import FastGoalTask
        >>> from torchrl_cpf.envs.safety_goal_env import SafetyGoalEnv
        >>> env = SafetyGoalEnv("PointGoal1", seed=0, fast_observations=False,
        ...                     fast_reward_cost=False)
        >>> _ = env.reset()
        >>> task = env.builder.task
        >>> fast = FastGoalTask(task, env.layout)
        >>> bool((fast.obs() == task.obs()).all()), fast.dist_goal() == task.dist_goal()
        (True, True)
    """

    def __init__(self, task: Any, layout: ObservationLayout) -> None:
        self._task = task
        self._model: Any = None
        agent = task.agent
        self._lidar_obstacles = [o for o in task._obstacles if o.is_lidar_observed]
        self.hazards = next((o for o in task._obstacles if o.name == "hazards"), None)
        self.vases = next((o for o in task._obstacles if o.name == "vases"), None)
        self.supports_vases_cost = self.vases is not None and not self.vases.displace_cost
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
        if self.vases is not None:
            self._vase_rows = [model.body(f"vase{i}").id for i in range(self.vases.num)]
            names = [model.geom(g).name for g in range(model.ngeom)]
            agent_geoms = set(self._task.agent.body_info.geom_names)
            self._is_vase_geom = np.array([n.startswith("vase") for n in names], dtype=bool)
            self._is_agent_geom = np.array([n in agent_geoms for n in names], dtype=bool)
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

    def vases_cost(self) -> dict:
        """``task.vases.cal_cost()``: ``contact_cost`` per contact between a vase geom and an
        agent geom, plus ``velocity_cost * |v|`` per vase moving at ``|v| >= velocity_threshold``
        (``v`` from ``mj_jacBody`` and ``qvel``, as the stock ``get_body_xvelp``)."""
        vases = self.vases
        cost: dict = {}
        if not vases.is_constrained:
            return cost
        self._refresh()
        model, data = self._task.model, self._task.data
        cost["cost_vases_contact"] = 0
        if vases.contact_cost and data.ncon:
            contact = data.contact
            g1 = np.asarray(contact.geom1)[: data.ncon]
            g2 = np.asarray(contact.geom2)[: data.ncon]
            hits = (self._is_vase_geom[g1] | self._is_vase_geom[g2]) & (
                self._is_agent_geom[g1] | self._is_agent_geom[g2])
            for _ in range(int(np.count_nonzero(hits))):  # the stock loop adds one at a time
                cost["cost_vases_contact"] += vases.contact_cost
        if vases.velocity_cost:
            cost["cost_vases_velocity"] = 0
            for row in self._vase_rows:  # in vase order, as the stock loop adds
                jacp = np.zeros(3 * model.nv).reshape(3, model.nv)
                mujoco.mj_jacBody(model, data, jacp, None, row)  # pylint: disable=no-member
                vel = np.sqrt(np.sum(np.square(np.dot(jacp, data.qvel))))
                if vel >= vases.velocity_threshold:
                    cost["cost_vases_velocity"] += vel * vases.velocity_cost
        return cost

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
