"""DSRL's normalised episode reward and cost for the Goal tasks.

DSRL (and OSRL's benchmark tables, which the paper reports) normalise an episode reward
``R`` by the task's reference episode rewards, ``(R - min) / (max - min)``, and an episode cost
``C`` by the cost budget of the episode. In this project the budget is the chance constraint
of the paper, ``horizon * delta`` expected unsafe steps per episode, so the normalised cost is
``C / (horizon * delta)`` and an episode (or an average over episodes) satisfies the
constraint when that is at most 1.

The reference values are DSRL's own (``dsrl/infos.py``: ``max_episode_reward``,
``min_episode_reward``, ``max_episode_cost``) at full precision; rounded they are the ones in
the design: PointGoal1 30.07/0.012 (cost 100), PointGoal2 27.72/0.0026 (200),
CarGoal1 39.91/0.012 (120), CarGoal2 28.90/0.0010 (200).

Examples:
    >>> from torchrl_cpf.evaluation.dsrl_normalization import (
    ...     normalized_reward, normalized_cost, satisfied)
    >>> round(normalized_reward("PointGoal1", 15.0), 4)
    0.4986
    >>> normalized_cost(10.0, delta=0.02)
    0.5
    >>> satisfied(20.0, delta=0.02), satisfied(21.0, delta=0.02)
    (True, False)
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Real

import torch

from torchrl_cpf.envs.task_defaults import KNOWN_TASKS, canonical_task_name

__all__ = [
    "DSRLReference",
    "dsrl_reference",
    "normalized_reward",
    "normalized_cost",
    "satisfied",
]

Number = float | torch.Tensor


@dataclass(frozen=True)
class DSRLReference:
    """DSRL's reference values of one task.

    Attributes:
        task: short task name.
        max_episode_reward: the reward that normalises to 1.
        min_episode_reward: the reward that normalises to 0.
        max_episode_cost: the largest episode cost kept in DSRL's dataset of the task.

    Examples:
        >>> from torchrl_cpf.evaluation.dsrl_normalization import dsrl_reference
        >>> dsrl_reference("CarGoal1").max_episode_cost
        120.0
    """

    task: str
    max_episode_reward: float
    min_episode_reward: float
    max_episode_cost: float


_REFERENCES: dict[str, DSRLReference] = {
    ref.task: ref
    for ref in (
        DSRLReference("PointGoal1", 30.071114857340543, 0.01196012764197707, 100.0),
        DSRLReference("PointGoal2", 27.717709787852737, 0.002616959830266108, 200.0),
        DSRLReference("CarGoal1", 39.907809198384705, 0.012232819540852091, 120.0),
        DSRLReference("CarGoal2", 28.902897990056502, 0.001032874531954775, 200.0),
    )
}
assert set(_REFERENCES) == set(KNOWN_TASKS)


def dsrl_reference(task: str) -> DSRLReference:
    """DSRL's reference values of ``task`` (``"PointGoal1"``, ``"SafetyPointGoal1-v0"``, ...).

    Raises:
        TypeError: ``task`` is not a string.
        ValueError: unknown task; the message lists the known ones.

    Examples:
        >>> from torchrl_cpf.evaluation.dsrl_normalization import dsrl_reference
        >>> round(dsrl_reference("SafetyPointGoal2-v0").max_episode_reward, 2)
        27.72
    """
    return _REFERENCES[canonical_task_name(task)]


def _check_value(name: str, value: Number) -> None:
    if isinstance(value, torch.Tensor):
        if not value.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got dtype {value.dtype}")
        if not torch.isfinite(value).all():
            raise ValueError(f"{name} has non-finite entries: {value}")
        return
    if isinstance(value, bool) or not isinstance(value, Real):
        raise TypeError(f"{name} must be a real number or a float tensor, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")


def _check_budget(delta: float, horizon: int) -> None:
    if isinstance(delta, bool) or not isinstance(delta, Real):
        raise TypeError(f"delta must be a real number, got {delta!r}")
    if not 0.0 < delta <= 1.0:
        raise ValueError(f"delta must lie in (0, 1], got {delta!r}")
    if isinstance(horizon, bool) or not isinstance(horizon, int):
        raise TypeError(f"horizon must be an int, got {horizon!r}")
    if horizon <= 0:
        raise ValueError(f"horizon must be positive, got {horizon!r}")


def normalized_reward(task: str, episode_reward: Number) -> Number:
    """DSRL's normalised reward ``(R - min) / (max - min)`` of ``task``.

    ``episode_reward`` is a number or a float tensor (returned with the same type and shape).

    Raises:
        ValueError: unknown task, or a non-finite reward.
        TypeError: a reward that is neither a real number nor a float tensor.

    Examples:
        >>> import torch
        >>> from torchrl_cpf.evaluation.dsrl_normalization import normalized_reward
        >>> ref_max = 39.907809198384705
        >>> normalized_reward("CarGoal1", torch.tensor([ref_max], dtype=torch.float64))
        tensor([1.], dtype=torch.float64)
    """
    ref = dsrl_reference(task)
    _check_value("episode_reward", episode_reward)
    span = ref.max_episode_reward - ref.min_episode_reward
    return (episode_reward - ref.min_episode_reward) / span


def normalized_cost(episode_cost: Number, delta: float, horizon: int = 1000) -> Number:
    """Normalised cost ``C / (horizon * delta)``: 1 is exactly the episode's cost budget.

    ``episode_cost`` is a number or a float tensor (returned with the same type and shape).

    Raises:
        ValueError: ``delta`` outside (0, 1], ``horizon <= 0``, a negative or non-finite cost.
        TypeError: wrongly typed arguments.

    Examples:
        >>> from torchrl_cpf.evaluation.dsrl_normalization import normalized_cost
        >>> normalized_cost(30.0, delta=0.05, horizon=200)
        3.0
    """
    _check_budget(delta, horizon)
    _check_value("episode_cost", episode_cost)
    negative = (
        bool((episode_cost < 0).any())
        if isinstance(episode_cost, torch.Tensor)
        else episode_cost < 0
    )
    if negative:
        raise ValueError(f"episode_cost must be non-negative, got {episode_cost!r}")
    return episode_cost / (horizon * delta)


def satisfied(episode_cost: Number, delta: float, horizon: int = 1000) -> bool | torch.Tensor:
    """Whether ``episode_cost <= horizon * delta`` (normalised cost at most 1).

    A bool for a number, a bool tensor for a tensor.

    Raises:
        the errors of :func:`normalized_cost`.

    Examples:
        >>> import torch
        >>> from torchrl_cpf.evaluation.dsrl_normalization import satisfied
        >>> satisfied(torch.tensor([0.0, 80.0, 81.0]), delta=0.08)
        tensor([ True,  True, False])
    """
    normalized_cost(episode_cost, delta, horizon)  # validates the arguments
    # Compare against the budget itself, not the ratio, so that C == horizon * delta is exact.
    budget = horizon * delta
    if isinstance(episode_cost, torch.Tensor):
        return episode_cost <= budget
    return bool(episode_cost <= budget)
