"""A confidence interval for a deployed policy's per-step violation rate, from whole episodes.

The chance constraint bounds the per-step violation probability ``P_pi[c = 1]`` (the expected
cost return divided by the episode length). A rollout of ``E`` episodes of ``H`` steps gives
``E * H`` binary costs, but the steps of one episode are *not* independent: a visit to a hazard
lasts several steps, so a plain Clopper-Pearson interval over the ``E * H`` steps would be far
too narrow. :func:`violation_rate_interval` treats every episode as one independent block
(episodes are: independent resets, independent action noise) and uses the Clopper-Pearson
interval at the *effective sample size* of Korn & Graubard (1998, "Confidence intervals for
proportions with small expected number of positive counts estimated from survey data"):

* ``p_hat = total cost / (E * H)``; ``v = s^2 / E`` with ``s^2`` the sample variance
  (``ddof = 1``) of the per-episode rates, the variance of ``p_hat`` estimated from the blocks;
* ``n_eff = p_hat (1 - p_hat) / v`` (the design effect divides the step count), multiplied by
  ``(z / t_{E-1})^2`` (the degrees-of-freedom correction of Korn & Graubard) and capped at
  ``E * H``; ``n_eff = E * H`` when ``p_hat`` is 0 or 1 or ``v = 0``;
* ``x_eff = p_hat * n_eff`` and the Clopper-Pearson bounds
  ``Beta(alpha/2; x_eff, n_eff - x_eff + 1)`` and ``Beta(1 - alpha/2; x_eff + 1, n_eff - x_eff)``
  (0 and 1 at the ends).

What it assumes: episodes independent and identically distributed, any dependence inside an
episode. It is asymptotic in the number of episodes (the variance is estimated), not exact; its
coverage on autocorrelated binary sequences is checked in ``tests/test_guarantee_harness.py``.

Examples:
    >>> import torch
    >>> from torchrl_cpf.evaluation.violation_rate_interval import violation_rate_interval
    >>> g = torch.Generator().manual_seed(0)
    >>> costs = (torch.rand(50, 100, generator=g) < 0.05).float()   # independent steps
    >>> ci = violation_rate_interval(costs, confidence=0.95)
    >>> ci.low < ci.rate < ci.high, ci.num_episodes, ci.num_steps
    (True, 50, 5000)
    >>> violation_rate_interval(torch.zeros(10, 20)).low
    0.0
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from scipy import stats

__all__ = ["ViolationRateInterval", "violation_rate_interval"]


@dataclass(frozen=True)
class ViolationRateInterval:
    """A two-sided confidence interval for the per-step violation rate.

    Attributes:
        rate: the observed rate ``total cost / (E * H)``.
        low, high: the interval's bounds (``0 <= low <= rate <= high <= 1``).
        confidence: the nominal two-sided coverage, e.g. 0.95.
        num_episodes: ``E``; num_steps: ``E * H``.
        effective_steps: ``n_eff``, the step count after the design effect.

    Examples:
        >>> import torch
        >>> ci = violation_rate_interval(torch.zeros(4, 5))
        >>> ci.rate, ci.low, ci.effective_steps
        (0.0, 0.0, 20.0)
    """

    rate: float
    low: float
    high: float
    confidence: float
    num_episodes: int
    num_steps: int
    effective_steps: float


def violation_rate_interval(costs: torch.Tensor, confidence: float = 0.95) -> ViolationRateInterval:
    """Effective-sample-size Clopper-Pearson interval over episodes (see the module docstring).

    Args:
        costs: ``[E, H]`` binary step costs, one row per episode (all episodes of length ``H``),
            ``E >= 2`` (the block variance needs two episodes).
        confidence: two-sided coverage in ``(0, 1)``.

    Raises:
        TypeError: ``costs`` is not a real tensor.
        ValueError: wrong shape, fewer than 2 episodes, non-binary or non-finite costs,
            ``confidence`` outside ``(0, 1)``.

    Examples:
        >>> import torch
        >>> ci = violation_rate_interval(torch.tensor([[0.0, 1.0], [0.0, 0.0], [1.0, 1.0]]))
        >>> round(ci.rate, 4), ci.low < 0.5 < ci.high
        (0.5, True)
    """
    if not isinstance(costs, torch.Tensor) or costs.dtype == torch.bool or costs.is_complex():
        raise TypeError(f"costs must be a real torch.Tensor [episodes, steps], got {costs!r}")
    if costs.ndim != 2 or costs.shape[1] < 1:
        raise ValueError(f"costs must have shape [episodes, steps], got {tuple(costs.shape)}")
    if costs.shape[0] < 2:
        raise ValueError(
            f"costs holds {costs.shape[0]} episode(s); the episode-block variance needs >= 2"
        )
    if isinstance(confidence, bool) or not isinstance(confidence, (int, float)) or not (
        0.0 < confidence < 1.0
    ):
        raise ValueError(f"confidence must be a number in (0, 1), got {confidence!r}")
    values = costs.detach().to("cpu", torch.float64)
    binary = (values == 0) | (values == 1)
    if not bool(binary.all()):
        bad = tuple(int(i) for i in (~binary).nonzero()[0])
        raise ValueError(f"costs must be 0 or 1; costs{list(bad)} = {values[bad].item()}")
    episodes, horizon = values.shape
    n = episodes * horizon
    per_episode = values.mean(1)
    rate = float(per_episode.mean())
    variance = float(per_episode.var(correction=1)) / episodes
    alpha = 1.0 - confidence
    if 0.0 < rate < 1.0 and variance > 0.0:
        correction = (stats.norm.ppf(1 - alpha / 2) / stats.t.ppf(1 - alpha / 2, episodes - 1)) ** 2
        effective = min(float(n), rate * (1.0 - rate) / variance * correction)
    else:
        effective = float(n)
    successes = rate * effective
    low = 0.0 if successes <= 0 else float(
        stats.beta.ppf(alpha / 2, successes, effective - successes + 1)
    )
    high = 1.0 if successes >= effective else float(
        stats.beta.ppf(1 - alpha / 2, successes + 1, effective - successes)
    )
    low, high = min(low, rate), max(high, rate)
    return ViolationRateInterval(
        rate=rate, low=low, high=high, confidence=float(confidence), num_episodes=episodes,
        num_steps=n, effective_steps=effective,
    )
