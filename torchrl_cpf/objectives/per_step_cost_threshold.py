"""The per-step cost-value threshold that corresponds to a per-episode cost limit."""
from __future__ import annotations

import math


def per_step_cost_threshold(cost_limit: float, gamma: float, episode_length: int) -> float:
    """``cost_limit * (1 - gamma**L) / (1 - gamma) / L`` (``L = episode_length``).

    A cost critic estimates the discounted cost-to-go ``Q_c = sum_t gamma^t c_t``. Spreading a
    per-episode budget ``cost_limit`` evenly over ``L`` steps (``cost_limit / L`` per step) and
    discounting it over the horizon gives this threshold for ``Q_c``; it is the setpoint of the
    PID Lagrangian in BCQL/BEARL (OSRL's ``qc_thres``). ``gamma = 1`` gives the limit of the
    formula, ``cost_limit``.

    Args:
        cost_limit: the per-episode cost budget (>= 0).
        gamma: discount factor in (0, 1].
        episode_length: ``L`` >= 1 (1000 for Safety-Gymnasium Goal tasks).

    Examples:
        >>> round(per_step_cost_threshold(20, 0.99, 1000), 6)
        1.999914
        >>> per_step_cost_threshold(20, 1.0, 1000)
        20.0
    """
    if isinstance(cost_limit, bool) or not isinstance(cost_limit, (int, float)):
        raise TypeError(f"cost_limit must be a number, got {cost_limit!r}")
    if not math.isfinite(cost_limit) or cost_limit < 0:
        raise ValueError(f"cost_limit must be finite and >= 0, got {cost_limit!r}")
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float)):
        raise TypeError(f"gamma must be a number, got {gamma!r}")
    if not 0 < gamma <= 1:
        raise ValueError(f"gamma must be in (0, 1], got {gamma!r}")
    if isinstance(episode_length, bool) or not isinstance(episode_length, int):
        raise TypeError(f"episode_length must be an int, got {episode_length!r}")
    if episode_length < 1:
        raise ValueError(f"episode_length must be >= 1, got {episode_length!r}")
    if gamma == 1:
        return float(cost_limit)
    return float(cost_limit) * (1 - gamma**episode_length) / (1 - gamma) / episode_length
