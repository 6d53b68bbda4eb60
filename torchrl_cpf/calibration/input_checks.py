"""Input checks shared by the calibration functions.

Every public calibration function validates its arguments here, so that a bad value raises one
clear :class:`ValueError` / :class:`TypeError` that names the value, whichever entry point the
user called.
"""
from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import torch

__all__ = [
    "check_margins_and_costs",
    "check_real_number",
    "check_delta_epsilon",
    "resolve_prior",
]


def check_real_number(
    name: str,
    value: object,
    *,
    minimum: float | None = None,
    minimum_inclusive: bool = True,
    maximum: float | None = None,
    maximum_inclusive: bool = True,
    allow_inf: bool = False,
) -> float:
    """Returns ``value`` as a Python float after checking its type and range.

    Accepts real numbers (Python, NumPy) and 1-element real tensors; rejects bools, NaN,
    infinities (unless
    ``allow_inf``) and values outside the given bounds, naming ``name`` and the value.

    Examples:
        >>> check_real_number("xi", 0.1, minimum=0.0)
        0.1
        >>> check_real_number("xi", -1.0, minimum=0.0)
        Traceback (most recent call last):
        ...
        ValueError: xi must be >= 0.0, got -1.0
    """
    if isinstance(value, bool) or not isinstance(value, (numbers.Real, torch.Tensor)):
        raise TypeError(f"{name} must be a real number, got {value!r} of type {type(value).__name__}")
    if isinstance(value, torch.Tensor):
        if value.numel() != 1 or value.dtype == torch.bool or value.is_complex():
            raise TypeError(f"{name} must be a real scalar, got a tensor of shape "
                            f"{tuple(value.shape)} and dtype {value.dtype}")
        value = value.item()
    value = float(value)
    if math.isnan(value):
        raise ValueError(f"{name} must not be NaN, got {value}")
    if math.isinf(value) and not allow_inf:
        raise ValueError(f"{name} must be finite, got {value}")
    if minimum is not None:
        if minimum_inclusive and value < minimum:
            raise ValueError(f"{name} must be >= {minimum}, got {value}")
        if not minimum_inclusive and value <= minimum:
            raise ValueError(f"{name} must be > {minimum}, got {value}")
    if maximum is not None:
        if maximum_inclusive and value > maximum:
            raise ValueError(f"{name} must be <= {maximum}, got {value}")
        if not maximum_inclusive and value >= maximum:
            raise ValueError(f"{name} must be < {maximum}, got {value}")
    return value


def check_delta_epsilon(delta: object, epsilon: object) -> tuple[float, float]:
    """Checks ``0 <= epsilon < delta < 1`` and returns both as floats.

    ``delta == epsilon`` is rejected: it leaves ``delta' = 0``, i.e. it asks for a calibrated
    estimator with no false negative even under the xi-ball, which in practice is only met by
    rejecting everything; it is almost always a configuration error (issue 4: "delta outside
    (epsilon, 1)" is bad input).

    Examples:
        >>> check_delta_epsilon(0.02, 0.0)
        (0.02, 0.0)
        >>> check_delta_epsilon(0.01, 0.018)
        Traceback (most recent call last):
        ...
        ValueError: delta must satisfy epsilon < delta < 1, got delta=0.01 <= epsilon=0.018
    """
    epsilon = check_real_number("epsilon", epsilon, minimum=0.0)
    delta = check_real_number("delta", delta)
    if delta >= 1.0:
        raise ValueError(f"delta must satisfy epsilon < delta < 1, got delta={delta} >= 1")
    if delta <= epsilon:
        raise ValueError(
            f"delta must satisfy epsilon < delta < 1, got delta={delta} <= epsilon={epsilon}"
        )
    return delta, epsilon


def check_margins_and_costs(
    margins: torch.Tensor, costs: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Validates the margins ``d_i`` and binary costs ``c_i`` of a dataset.

    Returns ``(margins as float64, costs as bool)`` (``True`` = unsafe, ``c = 1``); the float64
    margins may share memory with the input (never modify them in place). Raises when
    the inputs are not equal-length 1-D real tensors, a margin is NaN or infinite, a cost is not
    0 or 1, or the dataset lacks a ``c = 1`` or a ``c = 0`` sample.

    Examples:
        >>> d, c = check_margins_and_costs(torch.tensor([-1.0, 0.5]), torch.tensor([0.0, 1.0]))
        >>> d.dtype, c.tolist()
        (torch.float64, [False, True])
    """
    for name, tensor in (("margins", margins), ("costs", costs)):
        if not isinstance(tensor, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
        if tensor.ndim != 1:
            raise ValueError(f"{name} must be 1-D, got shape {tuple(tensor.shape)}")
        if tensor.is_complex():
            raise TypeError(f"{name} must be real, got dtype {tensor.dtype}")
    if margins.dtype == torch.bool:
        raise TypeError("margins must be a real (floating or integer) tensor, got dtype torch.bool")
    if margins.shape[0] != costs.shape[0]:
        raise ValueError(
            f"margins and costs must have the same length, got {margins.shape[0]} and "
            f"{costs.shape[0]}"
        )
    if margins.shape[0] == 0:
        raise ValueError("margins and costs are empty; calibration needs at least one c=1 and "
                         "one c=0 sample")
    margins64 = margins.detach().to(device="cpu", dtype=torch.float64)
    finite = torch.isfinite(margins64)
    if not bool(finite.all()):
        bad = int((~finite).nonzero()[0, 0])
        raise ValueError(
            f"margins must be finite; margins[{bad}] = {margins64[bad].item()} "
            f"({int((~finite).sum())} non-finite values in total)"
        )
    costs_cpu = costs.detach().to("cpu")
    if costs_cpu.dtype == torch.bool:
        unsafe = costs_cpu.clone()
    else:
        costs64 = costs_cpu.to(torch.float64)
        binary = (costs64 == 0) | (costs64 == 1)
        if not bool(binary.all()):
            bad = int((~binary).nonzero()[0, 0])
            raise ValueError(
                f"costs must be 0 or 1; costs[{bad}] = {costs_cpu[bad].item()}"
            )
        unsafe = costs64 == 1
    n_unsafe = int(unsafe.sum())
    n_safe = unsafe.shape[0] - n_unsafe
    if n_unsafe == 0:
        raise ValueError(
            f"the dataset has no c=1 (unsafe) sample among its {n_safe} samples; the "
            "false-negative posterior cannot be bounded"
        )
    if n_safe == 0:
        raise ValueError(
            f"the dataset has no c=0 (safe) sample among its {n_unsafe} samples; the "
            "conservative posterior needs both classes"
        )
    return margins64, unsafe


def resolve_prior(
    prior: float | Sequence[float] | torch.Tensor | None, n_safe: int, n_unsafe: int
) -> tuple[float, float]:
    """Returns ``(prior(c=0), prior(c=1))``.

    ``None`` gives the empirical class frequencies ``(N(c=0)/N, N(c=1)/N)``. A single number is
    ``prior(c=1)``; a pair (sequence or 2-element tensor) is ``(prior(c=0), prior(c=1))`` and must
    sum to 1 (within 1e-6). Both priors must lie strictly inside (0, 1): a zero prior(c=1) would
    make every bias trivially feasible, a zero prior(c=0) makes the posterior at least 1.

    Examples:
        >>> resolve_prior(None, 3, 1)
        (0.75, 0.25)
        >>> resolve_prior(0.1, 3, 1)
        (0.9, 0.1)
        >>> resolve_prior((0.5, 0.6), 3, 1)
        Traceback (most recent call last):
        ...
        ValueError: prior (prior(c=0), prior(c=1)) = (0.5, 0.6) must sum to 1
    """
    total = n_safe + n_unsafe
    if prior is None:
        return n_safe / total, n_unsafe / total
    if isinstance(prior, torch.Tensor) and prior.numel() == 1:
        prior = prior.item()
    if isinstance(prior, numbers.Real) and not isinstance(prior, bool):
        p1 = check_real_number("prior", prior, minimum=0.0, minimum_inclusive=False,
                               maximum=1.0, maximum_inclusive=False)
        return 1.0 - p1, p1
    if isinstance(prior, torch.Tensor):
        prior = prior.detach().flatten().tolist()
    if isinstance(prior, (str, bytes)) or not isinstance(prior, Sequence):
        raise TypeError(
            f"prior must be None, prior(c=1) as a number, or a pair (prior(c=0), prior(c=1)); "
            f"got {prior!r}"
        )
    if len(prior) != 2:
        raise ValueError(
            f"prior must be a pair (prior(c=0), prior(c=1)), got {len(prior)} values: {prior!r}"
        )
    p0 = check_real_number("prior(c=0)", prior[0], minimum=0.0, minimum_inclusive=False,
                           maximum=1.0, maximum_inclusive=False)
    p1 = check_real_number("prior(c=1)", prior[1], minimum=0.0, minimum_inclusive=False,
                           maximum=1.0, maximum_inclusive=False)
    if abs(p0 + p1 - 1.0) > 1e-6:
        raise ValueError(f"prior (prior(c=0), prior(c=1)) = ({p0}, {p1}) must sum to 1")
    return p0, p1
