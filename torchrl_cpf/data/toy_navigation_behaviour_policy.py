"""A scripted behaviour policy for :class:`~torchrl_cpf.envs.toy_navigation_env.ToyNavigationEnv`.

Goal seeking plus lidar-based hazard avoidance whose strength, speed and action noise are drawn
afresh for every episode, so a dataset collected with it spans careful (cost 0) and careless
(many cost steps) behaviour, like DSRL's datasets.

Examples:
    >>> from torchrl.envs import TransformedEnv, InitTracker
    >>> from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
    >>> from torchrl_cpf.data.toy_navigation_behaviour_policy import ToyNavigationBehaviourPolicy
    >>> base = ToyNavigationEnv(num_envs=3, seed=0)
    >>> env = TransformedEnv(base, InitTracker())
    >>> policy = ToyNavigationBehaviourPolicy(base, seed=0)
    >>> td = env.rollout(10, policy)
    >>> td["action"].shape, bool(td["action"].abs().max() <= 1)
    (torch.Size([3, 10, 2]), True)
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv


def _check_range(name: str, value: Any, low: float = 0.0) -> tuple[float, float]:
    if (
        not isinstance(value, Sequence)
        or len(value) != 2
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    ):
        raise TypeError(f"{name} must be a pair of numbers (low, high), got {value!r}")
    lo, hi = float(value[0]), float(value[1])
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo < low or hi < lo:
        raise ValueError(f"{name} must satisfy {low} <= low <= high < inf, got {value!r}")
    return lo, hi


class ToyNavigationBehaviourPolicy(TensorDictModuleBase):
    """Scripted goal seeking with randomised hazard avoidance, reading ``"observation"``.

    Per episode (wherever ``"is_init"`` is True, as written by TorchRL's ``InitTracker``
    transform) the policy draws an avoidance strength ``k ~ U(avoidance_range)``, a speed
    ``v ~ U(speed_range)`` and a noise scale ``sigma ~ U(noise_range)``. Each step:

    * ``g``: unit vector from ``agent_position`` to ``goal_position``;
    * from ``hazards_lidar`` each bin's distance ``d_b = R (1 - closeness_b)``, a push
      ``w_b = max(0, (d_act - d_b) / (d_act - r))`` away from the bin centre direction, summed
      into ``p``, plus ``p`` turned 90 degrees toward the goal (to slide around hazards);
    * ``action = clip(v * normalise(g + k * (p + turn(p))) + sigma * N(0, I), -1, 1)``; the
      noise is left out under ``ExplorationType.DETERMINISTIC``/``MODE``/``MEAN``.

    Args:
        env: the ``ToyNavigationEnv`` (or a ``TransformedEnv`` around one) whose observations
            the policy reads (layout, lidar range, hazard radius).
        avoidance_range: range of the per-episode avoidance strength ``k`` (0: ignore hazards).
        speed_range: range of the per-episode speed ``v`` (a fraction of the max step).
        noise_range: range of the per-episode Gaussian action-noise scale ``sigma``.
        activation_distance: hazard-centre distance ``d_act`` below which avoidance acts.
        seed: seed of the policy's own generator (``None``: drawn from torch's global one).
        observation_key, init_key, action_key: TensorDict keys.

    Examples:
        >>> from tensordict import TensorDict
        >>> base = ToyNavigationEnv(num_envs=2, seed=0)
        >>> policy = ToyNavigationBehaviourPolicy(base, seed=0)
        >>> td = base.reset()
        >>> td["is_init"] = torch.ones(2, 1, dtype=torch.bool)
        >>> policy(td)["action"].shape
        torch.Size([2, 2])
    """

    def __init__(
        self,
        env: Any,
        *,
        avoidance_range: Sequence[float] = (0.0, 1.0),
        speed_range: Sequence[float] = (0.5, 1.0),
        noise_range: Sequence[float] = (0.0, 0.5),
        activation_distance: float = 0.45,
        seed: int | None = None,
        observation_key: str = "observation",
        init_key: str = "is_init",
        action_key: str = "action",
    ) -> None:
        super().__init__()
        base = getattr(env, "base_env", env)
        if not isinstance(base, ToyNavigationEnv):
            raise TypeError(
                f"env must be a ToyNavigationEnv or a TransformedEnv around one, got "
                f"{type(env).__name__}"
            )
        self.avoidance_range = _check_range("avoidance_range", avoidance_range)
        self.speed_range = _check_range("speed_range", speed_range)
        if self.speed_range[1] > 1.0:
            raise ValueError(f"speed_range must lie in [0, 1], got {speed_range!r}")
        self.noise_range = _check_range("noise_range", noise_range)
        if (
            isinstance(activation_distance, bool)
            or not isinstance(activation_distance, (int, float))
            or not math.isfinite(activation_distance)
            or activation_distance <= base.hazard_radius
        ):
            raise ValueError(
                f"activation_distance must be a finite number > hazard_radius "
                f"({base.hazard_radius}), got {activation_distance!r}"
            )
        self.activation_distance = float(activation_distance)
        self.layout = base.observation_layout()
        self.lidar_max_dist = base.lidar_max_dist
        self.hazard_radius = base.hazard_radius
        n = base.lidar_bins
        angles = (torch.arange(n, dtype=torch.float32) + 0.5) * (2.0 * math.pi / n)
        self.register_buffer("bin_directions", torch.stack([angles.cos(), angles.sin()], -1))
        self.in_keys = [observation_key, init_key]
        self.out_keys = [action_key]
        self._generator = torch.Generator()
        self.set_seed(seed)
        self._avoidance: torch.Tensor | None = None
        self._speed: torch.Tensor | None = None
        self._noise: torch.Tensor | None = None

    def set_seed(self, seed: int | None) -> None:
        """Reseed the policy's generator (per-episode parameters and action noise)."""
        if seed is None:
            seed = int(torch.randint(0, 2**62, (), dtype=torch.int64).item())
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative int or None, got {seed!r}")
        self._generator.manual_seed(seed)

    def _uniform(self, count: int, bounds: tuple[float, float]) -> torch.Tensor:
        u = torch.rand(count, generator=self._generator)
        return bounds[0] + (bounds[1] - bounds[0]) * u

    def _resample(self, batch: torch.Size, is_init: torch.Tensor) -> None:
        if self._avoidance is None or self._avoidance.shape != batch:
            self._avoidance = torch.zeros(batch)
            self._speed = torch.zeros(batch)
            self._noise = torch.zeros(batch)
            is_init = torch.ones(batch, dtype=torch.bool)
        idx = is_init.nonzero(as_tuple=True)
        count = int(is_init.sum())
        if count:
            self._avoidance[idx] = self._uniform(count, self.avoidance_range)
            self._speed[idx] = self._uniform(count, self.speed_range)
            self._noise[idx] = self._uniform(count, self.noise_range)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``action`` ``[..., 2]`` for the batch of observations in ``tensordict``."""
        obs_key, init_key = self.in_keys
        observation = tensordict.get(obs_key)
        is_init = tensordict.get(init_key, None)
        if is_init is None:
            raise KeyError(
                f"{type(self).__name__} needs {init_key!r} to know where episodes start; append "
                f"torchrl.envs.InitTracker() to the env"
            )
        if observation.shape[-1] != self.layout.width:
            raise ValueError(
                f"observation has width {observation.shape[-1]}, the env this policy was built "
                f"for has {self.layout.width}"
            )
        batch = observation.shape[:-1]
        self._resample(batch, is_init.reshape(batch).to(torch.bool).cpu())
        device = observation.device
        avoidance = self._avoidance.to(device)[..., None]
        speed = self._speed.to(device)[..., None]
        noise = self._noise.to(device)[..., None]

        agent = self.layout.select(observation, "agent_position")
        goal = self.layout.select(observation, "goal_position")
        to_goal = goal - agent
        to_goal = to_goal / to_goal.norm(dim=-1, keepdim=True).clamp_min(1e-6)

        closeness = self.layout.select(observation, "hazards_lidar")
        distance = self.lidar_max_dist * (1.0 - closeness)
        push = (self.activation_distance - distance) / (
            self.activation_distance - self.hazard_radius
        )
        push = torch.where(closeness > 0, push.clamp_min(0.0), torch.zeros_like(push))
        repulsion = -(push[..., None] * self.bin_directions.to(device)).sum(-2)
        turn = torch.stack([-repulsion[..., 1], repulsion[..., 0]], -1)
        sign = torch.where((turn * to_goal).sum(-1, keepdim=True) >= 0, 1.0, -1.0)
        direction = to_goal + avoidance * (repulsion + sign * turn)
        direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        action = speed * direction
        if exploration_type() not in (
            ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN
        ):
            gaussian = torch.randn(action.shape, generator=self._generator).to(device)
            action = action + noise * gaussian
        tensordict.set(self.out_keys[0], action.clamp(-1.0, 1.0))
        return tensordict
