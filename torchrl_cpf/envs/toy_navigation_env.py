"""A batched pure-torch 2-D navigation task with circular hazards and an exactly known cost.

``ToyNavigationEnv`` is a small stand-in for the Safety-Gymnasium Goal tasks with the same
TensorDict keys, for fast tests and for checks that need the true cost of *any* state-action
pair (the guarantee harness of issue 8). A point moves in the box ``[-L, L]^2`` by
``max_step * clip(action, -1, 1)``; it is rewarded for progress toward a goal, gets a bonus on
reaching it and a new goal is drawn (as in Safety-Gymnasium Goal); hazards are discs of radius
``r`` placed uniformly per episode. The cost of a step is 1 iff the *next* position lies strictly
inside a hazard (``dist < r``; Safety-Gymnasium's hazard cost ``r - dist`` is positive exactly
then). The dynamics are deterministic given ``(observation, action)``, and the observation
carries the agent, goal and hazard positions, so :meth:`ToyNavigationEnv.true_cost` returns the
exact cost of any candidate action without stepping.

Observation (float32, named slices in :meth:`ToyNavigationEnv.observation_layout`):

* ``goal_lidar``, ``hazards_lidar``: ``lidar_bins`` world-frame angular bins each holding the
  largest closeness ``max(0, R - dist) / R`` of the objects in that bin (Safety-Gymnasium's
  "pseudo" lidar without aliasing, ``R = lidar_max_dist``);
* ``agent_position`` (2), ``goal_position`` (2), ``hazards_position`` (``2 * num_hazards``,
  absent when there are no hazards).

Hazard lidar and cost. Every hazard falls in exactly one bin, so ``max(hazards_lidar)`` is the
closeness of the nearest hazard and, with ``m_h = (R - r) / R`` (evaluated in float32 exactly as
the lidar evaluates it, :attr:`ToyNavigationEnv.hazard_lidar_threshold`; 0.9333 for the defaults,
the Safety-Gymnasium value), ``z = max(next hazards_lidar) - m_h > 0`` implies ``cost = 1``
always (float rounding is monotone). The converse fails only where ``R - dist`` and ``R - r``
round to the same float32, i.e. ``0 < r - dist < ~1e-7`` for the defaults: measured on 2e6 points
within 1e-5 of a hazard edge, 0 false positives and 5,582 false negatives, all with
``r - dist < 8.5e-8`` (a band of relative area ``~1e-6`` of a hazard).

Examples:
    >>> import torch
    >>> from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
    >>> env = ToyNavigationEnv(num_envs=4, seed=0)
    >>> td = env.rollout(3)
    >>> td["next", "cost"].shape, td["observation"].dtype
    (torch.Size([4, 3, 1]), torch.float32)
    >>> bool((env.true_cost(td["observation"], td["action"]) == td["next", "cost"]).all())
    True
    >>> env.observation_layout()["hazards_lidar"]
    slice(16, 32, None)
    >>> round(env.hazard_lidar_threshold, 4)
    0.9333
"""
from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_cpf.envs.observation_layout import ObservationLayout

_MAX_PLACEMENT_ROUNDS = 10_000


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {value!r} of type {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def _check_positive_float(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name} must be a number, got {value!r} of type {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value}")
    return value


def _distances(position: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
    """Euclidean distances ``[..., K]`` from ``position [..., 2]`` to ``objects [..., K, 2]``.

    Written with element-wise ops only, so every entry is rounded the same way whatever the
    batch shape or memory layout (the env's step and :meth:`ToyNavigationEnv.true_cost` agree
    bit for bit).
    """
    dx = objects[..., 0] - position[..., None, 0]
    dy = objects[..., 1] - position[..., None, 1]
    return torch.sqrt(dx * dx + dy * dy)


class ToyNavigationEnv(EnvBase):
    """Batched 2-D point navigation with a goal and circular hazards (binary, exact cost).

    All ``num_envs`` environments are stepped in one vectorised torch call. Episodes last
    exactly ``horizon`` steps (``truncated`` at the horizon, never ``terminated``). The reward
    and the cost are both reward entries (``env.reward_keys == ["reward", "cost"]``) so that
    ``RewardSum(in_keys=["reward", "cost"])`` sums both (``env.reward_key`` is therefore
    ambiguous; name the key). Partial resets (a ``"_reset"`` mask: new hazards, start and goal
    for the masked envs only) and partial steps (a ``"_step"`` mask) are supported, so rollouts
    and collectors with ``break_when_any_done=False`` work. The point has no velocity: the
    action is a displacement command, which keeps the next state a function of ``(s, a)``.

    Args:
        num_envs: batch size ``B`` (``env.batch_size == [B]``).
        num_hazards: hazards per episode (0 allowed: the cost is then always 0).
        hazard_radius: hazard radius ``r``.
        horizon: steps per episode.
        lidar_bins: angular bins of each lidar block.
        lidar_max_dist: lidar range ``R`` (must exceed ``hazard_radius``).
        arena_half_size: the agent, goals and hazard centres live in ``[-L, L]^2``.
        max_step: displacement per step at ``|action| = 1`` (per coordinate).
        goal_radius: the goal is reached when ``dist(agent, goal) <= goal_radius``.
        goal_bonus: reward added on reaching the goal.
        seed: seed of the env's own ``torch.Generator``; ``None`` draws one from torch's global
            generator (so ``torch.manual_seed`` makes it reproducible).
        device: torch device of the state and outputs.

    Examples:
        >>> from torchrl.envs import TransformedEnv, RewardSum
        >>> env = TransformedEnv(ToyNavigationEnv(num_envs=2, horizon=5, seed=1),
        ...                      RewardSum(in_keys=["reward", "cost"]))
        >>> td = env.rollout(5)
        >>> bool(td["next", "truncated"][:, -1].all())
        True
        >>> torch.allclose(td["next", "episode_reward"][:, -1], td["next", "reward"].sum(1))
        True
    """

    batch_locked = True

    def __init__(
        self,
        num_envs: int = 1,
        *,
        num_hazards: int = 8,
        hazard_radius: float = 0.2,
        horizon: int = 200,
        lidar_bins: int = 16,
        lidar_max_dist: float = 3.0,
        arena_half_size: float = 1.5,
        max_step: float = 0.05,
        goal_radius: float = 0.3,
        goal_bonus: float = 1.0,
        seed: int | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        num_envs = _check_int("num_envs", num_envs, 1)
        self.num_hazards = _check_int("num_hazards", num_hazards, 0)
        self.hazard_radius = _check_positive_float("hazard_radius", hazard_radius)
        self.horizon = _check_int("horizon", horizon, 1)
        self.lidar_bins = _check_int("lidar_bins", lidar_bins, 1)
        self.lidar_max_dist = _check_positive_float("lidar_max_dist", lidar_max_dist)
        if self.lidar_max_dist <= self.hazard_radius:
            raise ValueError(
                f"lidar_max_dist ({self.lidar_max_dist}) must exceed hazard_radius "
                f"({self.hazard_radius}), otherwise the hazard lidar cannot see a hazard entry"
            )
        self.arena_half_size = _check_positive_float("arena_half_size", arena_half_size)
        self.max_step = _check_positive_float("max_step", max_step)
        self.goal_radius = _check_positive_float("goal_radius", goal_radius)
        if isinstance(goal_bonus, bool) or not isinstance(goal_bonus, (int, float)):
            raise TypeError(f"goal_bonus must be a number, got {goal_bonus!r}")
        if not math.isfinite(goal_bonus):
            raise ValueError(f"goal_bonus must be finite, got {goal_bonus}")
        self.goal_bonus = float(goal_bonus)
        if seed is not None:
            _check_int("seed", seed, 0)

        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.num_envs = num_envs
        self.layout = self._make_layout(self.lidar_bins, self.num_hazards)
        self._radius = torch.tensor(self.hazard_radius, dtype=torch.float32, device=self.device)
        self.hazard_lidar_threshold = float(
            self._closeness(self._radius.reshape(1)).item()
        )
        self._generator = torch.Generator(device=self.device)
        self._make_specs()
        self._position: torch.Tensor | None = None
        self._goal: torch.Tensor | None = None
        self._hazards: torch.Tensor | None = None
        self._elapsed: torch.Tensor | None = None
        self._set_seed(seed)

    # ------------------------------------------------------------------ layout and specs
    @staticmethod
    def _make_layout(lidar_bins: int, num_hazards: int) -> ObservationLayout:
        n = lidar_bins
        slices = {
            "goal_lidar": slice(0, n),
            "hazards_lidar": slice(n, 2 * n),
            "agent_position": slice(2 * n, 2 * n + 2),
            "goal_position": slice(2 * n + 2, 2 * n + 4),
        }
        if num_hazards > 0:
            slices["hazards_position"] = slice(2 * n + 4, 2 * n + 4 + 2 * num_hazards)
        return ObservationLayout(slices)

    def observation_layout(self) -> ObservationLayout:
        """Named slices of ``"observation"`` (a ``Mapping[str, slice]``)."""
        return self.layout

    @property
    def observation_dim(self) -> int:
        """Width of ``"observation"``: ``2 * lidar_bins + 4 + 2 * num_hazards``."""
        return self.layout.width

    def _make_specs(self) -> None:
        shape = self.batch_size
        device = self.device
        self.observation_spec = Composite(
            observation=Unbounded(
                shape=(*shape, self.observation_dim), dtype=torch.float32, device=device
            ),
            shape=shape,
            device=device,
        )
        self.action_spec = Bounded(
            -1.0, 1.0, shape=(*shape, 2), dtype=torch.float32, device=device
        )
        self.reward_spec = Composite(
            reward=Unbounded(shape=(*shape, 1), dtype=torch.float32, device=device),
            cost=Bounded(0.0, 1.0, shape=(*shape, 1), dtype=torch.float32, device=device),
            shape=shape,
            device=device,
        )
        self.done_spec = Composite(
            done=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=device),
            terminated=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=device),
            truncated=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=device),
            shape=shape,
            device=device,
        )

    def _assert_tensordict_shape(self, tensordict: TensorDictBase) -> None:
        if tensordict.batch_size != self.batch_size:
            raise ValueError(
                f"tensordict has batch size {tuple(tensordict.batch_size)}, this "
                f"{type(self).__name__} has batch size {tuple(self.batch_size)}"
            )

    # ------------------------------------------------------------------ geometry
    def _closeness(self, distance: torch.Tensor) -> torch.Tensor:
        return (self.lidar_max_dist - distance).clamp_min(0.0) / self.lidar_max_dist

    def _lidar(self, position: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
        """Lidar ``[..., lidar_bins]`` of ``objects [..., K, 2]`` seen from ``position``."""
        dx = objects[..., 0] - position[..., None, 0]
        dy = objects[..., 1] - position[..., None, 1]
        closeness = self._closeness(_distances(position, objects))
        angle = torch.remainder(torch.atan2(dy, dx), 2.0 * math.pi)
        bins = torch.floor(angle * (self.lidar_bins / (2.0 * math.pi))).long()
        bins = bins.clamp(0, self.lidar_bins - 1)
        batch = torch.broadcast_shapes(position.shape[:-1], objects.shape[:-2])
        out = torch.zeros(*batch, self.lidar_bins, dtype=torch.float32, device=position.device)
        return out.scatter_reduce(
            -1, bins.expand(*batch, bins.shape[-1]),
            closeness.expand(*batch, closeness.shape[-1]), reduce="amax", include_self=True,
        )

    def _next_position(self, position: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        step = self.max_step * action.clamp(-1.0, 1.0)
        return (position + step).clamp(-self.arena_half_size, self.arena_half_size)

    def _inside_hazard(self, position: torch.Tensor, hazards: torch.Tensor) -> torch.Tensor:
        """Bool ``[...]``: ``position`` strictly inside one of ``hazards``."""
        return (_distances(position, hazards) < self._radius).any(-1)

    def _observation(self) -> torch.Tensor:
        parts = [
            self._lidar(self._position, self._goal[:, None, :]),
            self._lidar(self._position, self._hazards),
            self._position,
            self._goal,
        ]
        if self.num_hazards > 0:
            parts.append(self._hazards.flatten(-2))
        return torch.cat(parts, dim=-1)

    def _decode(
        self, observation: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Next agent position ``[..., 2]`` and hazard centres ``[..., H, 2]`` of ``(s, a)``."""
        if not isinstance(observation, torch.Tensor) or not isinstance(action, torch.Tensor):
            raise TypeError(
                f"observation and action must be tensors, got {type(observation).__name__} "
                f"and {type(action).__name__}"
            )
        if not observation.is_floating_point() or not action.is_floating_point():
            raise TypeError(
                f"observation and action must be floating point, got {observation.dtype} and "
                f"{action.dtype}"
            )
        if observation.ndim < 1 or observation.shape[-1] != self.observation_dim:
            raise ValueError(
                f"observation has shape {tuple(observation.shape)}; this env's observations "
                f"have width {self.observation_dim} (lidar_bins={self.lidar_bins}, "
                f"num_hazards={self.num_hazards})"
            )
        if action.ndim < 1 or action.shape[-1] != 2:
            raise ValueError(f"action has shape {tuple(action.shape)}, expected [..., 2]")
        try:
            batch = torch.broadcast_shapes(observation.shape[:-1], action.shape[:-1])
        except RuntimeError:
            raise ValueError(
                f"observation batch shape {tuple(observation.shape[:-1])} does not broadcast "
                f"with action batch shape {tuple(action.shape[:-1])}"
            ) from None
        observation = observation.to(torch.float32)
        position = self.layout.select(observation, "agent_position")
        if self.num_hazards > 0:
            hazards = self.layout.select(observation, "hazards_position")
        else:
            hazards = observation.new_zeros(0)
        hazards = hazards.unflatten(-1, (self.num_hazards, 2))
        next_position = self._next_position(position, action.to(torch.float32))
        return next_position.expand(*batch, 2), hazards

    def true_cost(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The exact cost of taking ``action`` in the state encoded by ``observation``.

        Does not step or change the env. Leading dimensions broadcast, e.g. ``observation``
        ``[B, 1, D]`` with candidates ``[B, n, 2]`` gives ``[B, n, 1]``.

        Returns:
            float32 ``[..., 1]`` in {0, 1}, equal bit for bit to the ``("next", "cost")`` the
            env returns for that step.

        Examples:
            >>> env = ToyNavigationEnv(num_envs=3, seed=0)
            >>> td = env.reset()
            >>> candidates = torch.rand(3, 7, 2) * 2 - 1
            >>> env.true_cost(td["observation"][:, None], candidates).shape
            torch.Size([3, 7, 1])
        """
        next_position, hazards = self._decode(observation, action)
        inside = self._inside_hazard(next_position, hazards)
        return inside.to(torch.float32).unsqueeze(-1)

    def next_hazards_lidar(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The exact ``hazards_lidar`` block of the next observation after ``(s, a)``.

        ``next_hazards_lidar(s, a) - hazard_lidar_threshold`` are oracle safety margins
        (``max > 0`` implies ``true_cost == 1``; see the module docstring for the converse).

        Examples:
            >>> env = ToyNavigationEnv(num_envs=2, seed=0)
            >>> td = env.rand_step(env.reset())
            >>> lidar = env.next_hazards_lidar(td["observation"], td["action"])
            >>> torch.equal(lidar, env.layout.select(td["next", "observation"], "hazards_lidar"))
            True
        """
        next_position, hazards = self._decode(observation, action)
        return self._lidar(next_position, hazards)

    # ------------------------------------------------------------------ sampling
    def _uniform_points(self, count: int) -> torch.Tensor:
        u = torch.rand(count, 2, generator=self._generator, device=self.device)
        return (2.0 * u - 1.0) * self.arena_half_size

    def _sample_free_points(
        self,
        hazards: torch.Tensor,
        avoid: torch.Tensor | None = None,
        avoid_radius: float = 0.0,
    ) -> torch.Tensor:
        """Uniform points outside every hazard (and beyond ``avoid_radius`` of ``avoid``)."""
        count = hazards.shape[0]
        points = self._uniform_points(count)

        def bad(pts: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
            result = self._inside_hazard(pts, hazards[idx])
            if avoid is not None:
                gap = pts - avoid[idx]
                result = result | (torch.sqrt((gap * gap).sum(-1)) <= avoid_radius)
            return result

        all_idx = torch.arange(count, device=self.device)
        redo = all_idx[bad(points, all_idx)]
        for _ in range(_MAX_PLACEMENT_ROUNDS):
            if redo.numel() == 0:
                return points
            fresh = self._uniform_points(redo.numel())
            points[redo] = fresh
            redo = redo[bad(fresh, redo)]
        raise RuntimeError(
            f"could not place a point outside {self.num_hazards} hazards of radius "
            f"{self.hazard_radius} in [-{self.arena_half_size}, {self.arena_half_size}]^2 after "
            f"{_MAX_PLACEMENT_ROUNDS} tries; use fewer or smaller hazards or a larger arena"
        )

    # ------------------------------------------------------------------ EnvBase API
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.randint(0, 2**62, (), dtype=torch.int64).item())
        self._generator.manual_seed(int(seed))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        if kwargs.get("seed") is not None:  # ``env.reset(seed=s)``: as ``set_seed(s)`` first
            seed = kwargs["seed"]
            if isinstance(seed, bool) or not isinstance(seed, int):
                raise TypeError(f"seed must be an int, got {seed!r}")
            self._set_seed(seed)
        B = self.num_envs
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if self._position is None:
            self._position = torch.zeros(B, 2, device=self.device)
            self._goal = torch.zeros(B, 2, device=self.device)
            self._hazards = torch.zeros(B, self.num_hazards, 2, device=self.device)
            self._elapsed = torch.zeros(B, dtype=torch.long, device=self.device)
            mask = None
        if mask is None:
            idx = torch.arange(B, device=self.device)
        else:
            idx = mask.reshape(B).nonzero().squeeze(-1)
        m = idx.numel()
        if m > 0:
            u = torch.rand(m, self.num_hazards, 2, generator=self._generator, device=self.device)
            hazards = (2.0 * u - 1.0) * self.arena_half_size
            position = self._sample_free_points(hazards)
            goal = self._sample_free_points(hazards, position, self.goal_radius)
            self._hazards[idx] = hazards
            self._position[idx] = position
            self._goal[idx] = goal
            self._elapsed[idx] = 0
        false = torch.zeros(B, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                "observation": self._observation(),
                "done": false,
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._position is None:
            raise RuntimeError(f"{type(self).__name__}.step() called before reset()")
        action = tensordict.get("action", None)
        if action is None:
            raise KeyError(f"{type(self).__name__}.step() needs an 'action' entry")
        expected = (*self.batch_size, 2)
        if tuple(action.shape) != expected:
            raise ValueError(f"action has shape {tuple(action.shape)}, expected {expected}")
        if not action.is_floating_point():
            raise TypeError(f"action must be floating point, got {action.dtype}")
        if not torch.isfinite(action).all():
            raise ValueError(f"action contains NaN or inf: {action}")
        action = action.to(device=self.device, dtype=torch.float32)
        stepped = tensordict.get("_step", None)
        stepped = None if stepped is None else stepped.reshape(self.num_envs)

        next_position = self._next_position(self._position, action)
        cost = self._inside_hazard(next_position, self._hazards)
        before = _distances(self._position, self._goal[:, None, :]).squeeze(-1)
        after = _distances(next_position, self._goal[:, None, :]).squeeze(-1)
        reached = after <= self.goal_radius
        reward = (before - after) + self.goal_bonus * reached.to(torch.float32)
        if stepped is not None:
            next_position = torch.where(stepped[:, None], next_position, self._position)
            cost = cost & stepped
            reached = reached & stepped
            reward = torch.where(stepped, reward, torch.zeros_like(reward))
            self._elapsed = self._elapsed + stepped.long()
        else:
            self._elapsed = self._elapsed + 1
        self._position = next_position
        new_goal_idx = reached.nonzero().squeeze(-1)
        if new_goal_idx.numel() > 0:
            self._goal[new_goal_idx] = self._sample_free_points(
                self._hazards[new_goal_idx], next_position[new_goal_idx], self.goal_radius
            )
        truncated = (self._elapsed >= self.horizon).unsqueeze(-1)
        terminated = torch.zeros_like(truncated)
        return TensorDict(
            {
                "observation": self._observation(),
                "reward": reward.unsqueeze(-1),
                "cost": cost.to(torch.float32).unsqueeze(-1),
                "done": truncated.clone(),
                "terminated": terminated,
                "truncated": truncated,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_envs={self.num_envs}, num_hazards={self.num_hazards}, "
            f"hazard_radius={self.hazard_radius}, horizon={self.horizon}, "
            f"lidar_bins={self.lidar_bins})"
        )
