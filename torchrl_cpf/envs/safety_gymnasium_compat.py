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
import copy
import dataclasses
import importlib
import io
import os
import re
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
    captured = io.StringIO()
    with _LOCK, _ndarray_dataclass_defaults(), contextlib.redirect_stderr(captured):
        # gymnasium-robotics (imported by safety_gymnasium) prints a notice about its Adroit
        # hand envs to stderr on every import; they are unrelated to the Safety-Gymnasium tasks.
        # Anything else printed to stderr meanwhile is passed through.
        try:
            return importlib.import_module("safety_gymnasium")
        except ModuleNotFoundError as err:
            raise ImportError(
                f"safety_gymnasium could not be imported ({err}). Install it with "
                "`pip install --no-deps safety-gymnasium==1.0.0` plus the project's pinned "
                "dependencies (`make install` does both)."
            ) from err
        finally:
            for line in captured.getvalue().splitlines():
                if line.strip() and "AdroitHand" not in line:
                    print(line, file=sys.stderr)


# --------------------------------------------------------------------------------------------
# Fast resets.
#
# Every ``reset`` of a Safety-Gymnasium task rebuilds the world: it re-reads
# ``configs/assets.yaml`` (about 25 ms of YAML parsing) and compiles a new MuJoCo model from
# XML, and the compiler decodes the six 1024x1024 PNG faces of the star skybox every time
# (about 1.1 s). Neither affects the physics or any non-vision observation: the YAML file is
# constant, and the skybox is only drawn by the renderer. Inside :func:`fast_world_builds` the
# world builder sees a cached copy of the YAML and a skybox made of a builtin 8x8 gradient
# texture instead of the PNG files; everything else in the model is compiled from the same XML.
# The hooks are installed once into ``safety_gymnasium.world``'s namespace (no file is edited)
# and are inert outside the context manager, so a stock environment in the same process is
# untouched (tests compare both).
# --------------------------------------------------------------------------------------------
_FAST = threading.local()
_SKYBOX = re.compile(r"<texture\b[^>]*\btype=\"skybox\"[^>]*?(/>|>\s*</texture>|>)")
_BUILTIN_SKYBOX = '<texture type="skybox" builtin="gradient" width="8" height="8" rgb1="0 0 0" rgb2="0 0 0"/>'


def _fast_enabled() -> bool:
    return getattr(_FAST, "depth", 0) > 0


class _ModelCompiler:
    """Stands in for ``mujoco.MjModel`` inside ``safety_gymnasium.world``."""

    def __init__(self, mjmodel: type) -> None:
        self._mjmodel = mjmodel

    def from_xml_string(self, xml: str, *args, **kwargs):  # noqa: ANN002, ANN003
        if _fast_enabled():
            xml, count = _SKYBOX.subn(_BUILTIN_SKYBOX, xml, count=1)
        return self._mjmodel.from_xml_string(xml, *args, **kwargs)

    def __getattr__(self, name: str):  # noqa: ANN204
        return getattr(self._mjmodel, name)


class _MujocoNamespace(ModuleType):
    """``mujoco`` as seen by ``safety_gymnasium.world``: the real module but ``MjModel``."""

    def __init__(self, real: ModuleType) -> None:
        super().__init__(real.__name__)
        self._real = real
        self.MjModel = _ModelCompiler(real.MjModel)

    def __getattr__(self, name: str):  # noqa: ANN204
        return getattr(self._real, name)


class _YamlNamespace(ModuleType):
    """``yaml`` as seen by ``safety_gymnasium.world``: ``load`` of a file is cached when fast."""

    def __init__(self, real: ModuleType) -> None:
        super().__init__(real.__name__)
        self._real = real
        self._cache: dict[tuple[str, float], object] = {}

    def load(self, stream, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003
        name = getattr(stream, "name", None)
        if not _fast_enabled() or not isinstance(name, str) or not os.path.isfile(name):
            return self._real.load(stream, *args, **kwargs)
        key = (name, os.path.getmtime(name))
        if key not in self._cache:
            self._cache[key] = self._real.load(stream, *args, **kwargs)
        return copy.deepcopy(self._cache[key])

    def __getattr__(self, name: str):  # noqa: ANN204
        return getattr(self._real, name)


def _install_world_hooks() -> None:
    world = importlib.import_module("safety_gymnasium.world")
    if not isinstance(world.mujoco, _MujocoNamespace):
        world.mujoco = _MujocoNamespace(world.mujoco)
    if not isinstance(world.yaml, _YamlNamespace):
        world.yaml = _YamlNamespace(world.yaml)


@contextlib.contextmanager
def fast_world_builds() -> Iterator[None]:
    """Within this context, Safety-Gymnasium world builds skip the skybox PNGs and YAML parse.

    Examples:
        >>> sg = import_safety_gymnasium()
        >>> env = sg.make("SafetyPointGoal1-v0").unwrapped
        >>> with fast_world_builds():
        ...     obs, info = env.reset(seed=0)
        >>> obs.shape
        (60,)
    """
    import_safety_gymnasium()
    _install_world_hooks()
    _FAST.depth = getattr(_FAST, "depth", 0) + 1
    try:
        yield
    finally:
        _FAST.depth -= 1
