"""A BEAR-like Gaussian base policy for the toy navigation task.

A stand-in, on :class:`~torchrl_cpf.envs.toy_navigation_env.ToyNavigationEnv`, for a base policy
trained offline on a toy dataset, with the BEAR actor's interface
so that :class:`~torchrl_cpf.modules.gaussian_grid_candidates.GaussianGridCandidates` and
:class:`~torchrl_cpf.modules.cpf_filter.CPFFilter` apply unchanged: the mean is the scripted
behaviour policy's noise-free action (goal seeking with a *fixed* hazard-avoidance strength),
``loc = atanh(mean)`` in pre-squash space, a constant ``scale``, and the action
``tanh(loc + scale * N(0, I))`` under ``ExplorationType.RANDOM`` or ``tanh(loc)`` otherwise.
With ``avoidance=0`` the base policy walks straight through hazards, so the filter has work to do.

Examples:
    >>> import torch
    >>> from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
    >>> from torchrl_cpf.modules.toy_navigation_gaussian_actor import ToyNavigationGaussianActor
    >>> env = ToyNavigationEnv(num_envs=3, seed=0)
    >>> actor = ToyNavigationGaussianActor(env, avoidance=0.0, speed=0.8, scale=0.5)
    >>> td = actor(env.reset())
    >>> td["loc"].shape, td["scale"].shape, bool((td["action"].abs() < 1).all())
    (torch.Size([3, 2]), torch.Size([3, 2]), True)
"""
from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type, set_exploration_type

from torchrl_cpf.data.toy_navigation_behaviour_policy import ToyNavigationBehaviourPolicy

__all__ = ["ToyNavigationGaussianActor"]


def _check_number(name: str, value: Any, low: float, high: float, low_open: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name} must be a number, got {value!r} of type {type(value).__name__}")
    value = float(value)
    below = value <= low if low_open else value < low
    if not math.isfinite(value) or below or value > high:
        bracket = "(" if low_open else "["
        raise ValueError(f"{name} must lie in {bracket}{low}, {high}], got {value!r}")
    return value


class ToyNavigationGaussianActor(TensorDictModuleBase):
    """Gaussian policy around the scripted toy behaviour (see the module docstring).

    Args:
        env: the ``ToyNavigationEnv`` (or a ``TransformedEnv`` around one).

    Keyword Args:
        avoidance: the fixed hazard-avoidance strength of the mean action (``>= 0``).
        speed: the fixed speed of the mean action, in ``(0, 1]``.
        scale: the pre-squash standard deviation (``> 0``), the same on both axes.
        max_abs_mean: the mean action is clipped to ``[-max_abs_mean, max_abs_mean]`` before
            ``atanh`` so that ``loc`` stays finite (default 0.995).

    Reads ``"observation"``; writes ``"loc"``, ``"scale"`` ``[*B, 2]`` and ``"action"``.
    Randomness: ``torch``'s global generator (``torch.manual_seed`` reproduces it).

    Examples:
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
        >>> env = ToyNavigationEnv(num_envs=2, seed=1)
        >>> actor = ToyNavigationGaussianActor(env, scale=0.3)
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     td = actor(env.reset())
        >>> bool(torch.allclose(td["action"], torch.tanh(td["loc"])))
        True
    """

    def __init__(
        self,
        env: Any,
        *,
        avoidance: float = 0.0,
        speed: float = 0.8,
        scale: float = 0.5,
        max_abs_mean: float = 0.995,
    ) -> None:
        super().__init__()
        avoidance = _check_number("avoidance", avoidance, 0.0, math.inf, low_open=False)
        speed = _check_number("speed", speed, 0.0, 1.0, low_open=True)
        self.scale = _check_number("scale", scale, 0.0, math.inf, low_open=True)
        self.max_abs_mean = _check_number("max_abs_mean", max_abs_mean, 0.0, 1.0, low_open=True)
        if self.max_abs_mean == 1.0:
            raise ValueError("max_abs_mean must be < 1 (atanh(1) is infinite), got 1.0")
        self.avoidance, self.speed = avoidance, speed
        self.behaviour = ToyNavigationBehaviourPolicy(
            env, avoidance_range=(avoidance, avoidance), speed_range=(speed, speed),
            noise_range=(0.0, 0.0), seed=0,
        )
        self.in_keys = ["observation"]
        self.out_keys = ["loc", "scale", "action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``loc``, ``scale`` and ``action`` for the observations in ``tensordict``."""
        observation = tensordict.get("observation")
        batch = observation.shape[:-1]
        # the behaviour policy's per-episode parameters are constants here, so marking every
        # row as an episode start only re-draws the same values
        probe = TensorDict(
            {"observation": observation,
             "is_init": torch.ones(*batch, 1, dtype=torch.bool, device=observation.device)},
            batch_size=batch,
        )
        mode = exploration_type()
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            mean = self.behaviour(probe).get("action")
        loc = torch.atanh(mean.clamp(-self.max_abs_mean, self.max_abs_mean))
        scale = torch.full_like(loc, self.scale)
        if mode == ExplorationType.RANDOM:
            action = torch.tanh(loc + scale * torch.randn_like(loc))
        else:
            action = torch.tanh(loc)
        tensordict.set("loc", loc)
        tensordict.set("scale", scale)
        tensordict.set("action", action)
        return tensordict

    def extra_repr(self) -> str:
        return f"avoidance={self.avoidance}, speed={self.speed}, scale={self.scale}"
