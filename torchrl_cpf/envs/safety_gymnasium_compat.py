"""Runtime compatibility layer for ``safety-gymnasium`` 1.0.0 on Python 3.11.

``safety-gymnasium`` 1.0.0 (the newest release) declares dataclass fields whose defaults are
``numpy.ndarray`` colours. Python 3.11 rejects unhashable dataclass defaults with
``ValueError: mutable default <class 'numpy.ndarray'> for field color is not allowed``, so
``import safety_gymnasium`` fails. We never edit installed files: instead, while (and only while)
``safety_gymnasium`` is first imported, :func:`dataclasses._get_field` is wrapped so that an
``ndarray`` default becomes a ``default_factory`` returning that same array, which is what Python
3.10 did (one shared array per class). Nothing else is changed and the hook is removed at once.

Examples:
    >>> from torchrl_cpf.envs.safety_gymnasium_compat import import_safety_gymnasium
    >>> sg = import_safety_gymnasium()
    >>> sg.__version__
    '1.0.0'
"""
from __future__ import annotations

import contextlib
import dataclasses
import importlib
import sys
import threading
from types import ModuleType
from typing import Iterator

import numpy as np

_LOCK = threading.Lock()


@contextlib.contextmanager
def _ndarray_dataclass_defaults() -> Iterator[None]:
    original = dataclasses._get_field  # type: ignore[attr-defined]

    def _get_field(cls, a_name, a_type, *args, **kwargs):  # noqa: ANN001
        default = cls.__dict__.get(a_name, dataclasses.MISSING)
        if isinstance(default, np.ndarray):
            setattr(cls, a_name, dataclasses.field(default_factory=lambda value=default: value))
        return original(cls, a_name, a_type, *args, **kwargs)

    dataclasses._get_field = _get_field  # type: ignore[attr-defined]
    try:
        yield
    finally:
        dataclasses._get_field = original  # type: ignore[attr-defined]


def import_safety_gymnasium() -> ModuleType:
    """Import ``safety_gymnasium`` on Python 3.11 and return the module.

    Raises:
        ImportError: when safety-gymnasium (or one of its run-time dependencies) is missing,
            with the install command that provides it.
    """
    if "safety_gymnasium" in sys.modules:
        return sys.modules["safety_gymnasium"]
    with _LOCK, _ndarray_dataclass_defaults():
        try:
            return importlib.import_module("safety_gymnasium")
        except ModuleNotFoundError as err:
            raise ImportError(
                f"safety_gymnasium could not be imported ({err}). Install it with "
                "`pip install --no-deps safety-gymnasium==1.0.0` plus the project's pinned "
                "dependencies (`make install` does both)."
            ) from err
