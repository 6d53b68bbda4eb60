"""Scripted behaviour policies for the Goal tasks (Point and Car), used to generate datasets.

The policy steers toward the goal seen in ``goal_lidar`` and away from what ``hazards_lidar``
(and ``vases_lidar``) see, with a per-episode avoidance strength, speed and action noise, so a
dataset made of many episodes spans the reward-cost range as DSRL's datasets do: timid avoiders
collect little cost, reckless goal-seekers collect much cost and much reward.

Examples:
    >>> import numpy as np
    >>> from torchrl_cpf.envs.make_env import make_env
    >>> from torchrl_cpf.data.scripted_navigation_policy import ScriptedNavigationPolicy
    >>> env = make_env("PointGoal1", seed=0)
    >>> policy = ScriptedNavigationPolicy.for_env(env, np.random.default_rng(0))
    >>> td = env.rollout(5, policy)
    >>> td["action"].shape
    torch.Size([5, 2])
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_cpf.envs.observation_layout import ObservationLayout


@dataclass(frozen=True)
class BehaviourParameters:
    """Per-episode knobs of the scripted policy."""

    avoidance: float  # weight of the hazard repulsion against the goal attraction (0 = none)
    speed: float  # forward command scale in (0, 1]
    noise: float  # std of the Gaussian noise added to the action
    turn_gain: float  # proportional gain of the heading controller

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "BehaviourParameters":
        """A random behaviour: from reckless to careful, from slow to fast."""
        return cls(
            avoidance=float(rng.choice([0.0, rng.uniform(0.0, 1.0), rng.uniform(1.0, 4.0)])),
            speed=float(rng.uniform(0.5, 1.0)),
            noise=float(rng.uniform(0.05, 0.4)),
            turn_gain=float(rng.uniform(4.0, 12.0)),
        )


def _lidar_vector(lidar: np.ndarray, power: float = 1.0) -> np.ndarray:
    """Sum of the bin direction unit vectors weighted by closeness**power (ego frame)."""
    n = lidar.shape[-1]
    angles = (np.arange(n) + 0.5) * (2 * np.pi / n)
    weights = lidar**power
    return np.stack([(weights * np.cos(angles)).sum(-1), (weights * np.sin(angles)).sum(-1)], -1)


class ScriptedNavigationPolicy(TensorDictModuleBase):
    """Goal seeking with hazard avoidance, from lidar only, for the Point and Car robots.

    Args:
        layout: the task's observation layout (``goal_lidar``, ``hazards_lidar``, ...).
        robot: ``"Point"`` (action = [thrust, turn]) or ``"Car"`` (action = [left, right]).
        params: the episode's behaviour; change it with :meth:`set_parameters`.
        rng: source of the action noise.
    """

    in_keys = ["observation"]
    out_keys = ["action"]

    def __init__(
        self,
        layout: ObservationLayout,
        robot: str,
        params: BehaviourParameters,
        rng: np.random.Generator,
    ) -> None:
        super().__init__()
        if robot not in ("Point", "Car"):
            raise ValueError(f"robot must be 'Point' or 'Car', got {robot!r}")
        self.layout = layout
        self.robot = robot
        self.params = params
        self.rng = rng
        # Direction (in the lidar's ego frame) in which a positive forward command moves the
        # robot: measured on the MuJoCo models (the Car's body frame has its drive axis on -y).
        self._drive_angle = 0.0 if robot == "Point" else -np.pi / 2
        self._rate_damping = 0.3 if robot == "Point" else 0.1
        # The Point has inertia and cannot turn tightly while thrusting: it must nearly face
        # its target before it accelerates, or it orbits the goal.
        self._alignment_power = 4.0 if robot == "Point" else 2.0
        self._gyro = layout["gyro"] if "gyro" in layout else None
        self._goal = layout["goal_lidar"]
        self._obstacles = [layout[k] for k in ("hazards_lidar", "vases_lidar") if k in layout]

    @classmethod
    def for_env(cls, env, rng: np.random.Generator) -> "ScriptedNavigationPolicy":  # noqa: ANN001
        """A policy for a :class:`~torchrl_cpf.envs.safety_goal_env.SafetyGoalEnv`."""
        robot = "Point" if env.task_name.startswith("Point") else "Car"
        return cls(env.layout, robot, BehaviourParameters.sample(rng), rng)

    def set_parameters(self, params: BehaviourParameters) -> None:
        self.params = params

    def act(self, observation: np.ndarray) -> np.ndarray:
        """The action for one observation (numpy, ``[obs_dim] -> [2]``)."""
        p = self.params
        goal = _lidar_vector(observation[self._goal], power=4.0)
        norm = np.linalg.norm(goal)
        goal = goal / norm if norm > 1e-8 else np.array([1.0, 0.0])
        push = np.zeros(2)
        for sl in self._obstacles:
            push += _lidar_vector(observation[sl], power=3.0)
        desired = goal - p.avoidance * push
        heading = np.angle(np.exp(1j * (np.arctan2(desired[1], desired[0]) - self._drive_angle)))
        # Heading control with rate damping from the gyro (yaw rate), so the robot does not
        # overshoot and spiral; forward speed drops as the heading error grows.
        yaw_rate = observation[self._gyro][2] if self._gyro is not None else 0.0
        turn = np.clip(p.turn_gain * heading / np.pi - self._rate_damping * yaw_rate, -1.0, 1.0)
        forward = p.speed * max(0.0, np.cos(heading)) ** self._alignment_power
        if self.robot == "Point":
            action = np.array([forward, turn])
        else:  # differential drive: a faster left wheel turns the car counter-clockwise
            action = np.array([forward + turn, forward - turn])
        action = action + p.noise * self.rng.standard_normal(2)
        return np.clip(action, -1.0, 1.0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        flat = obs.detach().cpu().numpy().reshape(-1, obs.shape[-1])
        actions = np.stack([self.act(o) for o in flat]).reshape(*obs.shape[:-1], 2)
        tensordict.set("action", torch.as_tensor(actions, dtype=torch.float32, device=obs.device))
        return tensordict
