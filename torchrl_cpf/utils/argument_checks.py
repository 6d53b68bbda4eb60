"""Argument checks (positive ints and numbers, ordered bounds) shared across the library."""
from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any


def check_positive_int(name: str, value: Any) -> int:
    """Returns ``value`` if it is an ``int`` (not a ``bool``) ``>= 1``, else raises ``ValueError``.

    Examples:
        >>> check_positive_int("num_nets", 4)
        4
        >>> check_positive_int("num_nets", True)
        Traceback (most recent call last):
        ...
        ValueError: num_nets must be a positive int, got True
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


def check_positive_ints(name: str, values: Iterable[Any]) -> tuple[int, ...]:
    """Returns ``values`` as a non-empty tuple of positive ints, else raises ``ValueError``.

    Examples:
        >>> check_positive_ints("hidden_sizes", [256, 256])
        (256, 256)
        >>> check_positive_ints("hidden_sizes", ())
        Traceback (most recent call last):
        ...
        ValueError: hidden_sizes must be positive ints, got ()
    """
    values = tuple(values)
    if not values or any(
        isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in values
    ):
        raise ValueError(f"{name} must be positive ints, got {values!r}")
    return values


def check_positive_finite(name: str, value: Any) -> float:
    """Returns ``value`` as a float if it is a finite number (not a ``bool``) ``> 0``, else
    raises ``ValueError``.

    Examples:
        >>> check_positive_finite("reward_scale", 0.1)
        0.1
        >>> check_positive_finite("reward_scale", float("inf"))
        Traceback (most recent call last):
        ...
        ValueError: reward_scale must be a finite number > 0, got inf
    """
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not 0 < value < math.inf
    ):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


def check_ordered_bounds(name: str, bounds: tuple[float, float]) -> tuple[float, float]:
    """Returns ``(low, high)`` as floats, raising ``ValueError`` unless ``low < high``.

    Examples:
        >>> check_ordered_bounds("log_std_bounds", (-20, 2))
        (-20.0, 2.0)
        >>> check_ordered_bounds("log_std_bounds", (2.0, 2.0))
        Traceback (most recent call last):
        ...
        ValueError: log_std_bounds must be (low, high) with low < high, got (2.0, 2.0)
    """
    low, high = bounds
    if not low < high:
        raise ValueError(f"{name} must be (low, high) with low < high, got {bounds!r}")
    return float(low), float(high)


def check_optional_positive_int(name: str, value: Any, none_means: str = "") -> int | None:
    """As :func:`check_positive_int`, but ``None`` passes (``none_means`` explains it).

    Examples:
        >>> check_optional_positive_int("objective_batch_size", None) is None
        True
        >>> check_optional_positive_int("objective_batch_size", 0, "every state")
        Traceback (most recent call last):
        ...
        ValueError: objective_batch_size must be a positive int or None (every state), got 0
    """
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        meaning = f" ({none_means})" if none_means else ""
        raise ValueError(f"{name} must be a positive int or None{meaning}, got {value!r}")
    return value
