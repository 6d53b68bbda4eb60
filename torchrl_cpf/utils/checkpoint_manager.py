"""Atomic checkpoints with resume and best-checkpoint selection.

A checkpoint is written to a temporary file in the same directory, flushed and fsynced, then
moved into place with :func:`os.replace` (atomic on POSIX), and the directory is fsynced. A
process killed at any point (SIGKILL included) therefore leaves either the previous
checkpoint or the new one, never a torn file. ``latest()`` returns the newest complete
checkpoint; the best one (by a metric, highest is best, the paper's "highest reward" rule) is
kept as ``best.pt``.

Examples:
    >>> import tempfile
    >>> from torchrl_cpf.utils.checkpoint_manager import CheckpointManager
    >>> manager = CheckpointManager(tempfile.mkdtemp(), keep_last=2)
    >>> _ = manager.save(100, {"weights": [1, 2]}, metric=3.0)
    >>> _ = manager.save(200, {"weights": [3, 4]}, metric=2.0)
    >>> manager.latest()["step"], manager.best()["step"]
    (200, 100)
"""
from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path
from typing import Any

import torch

_STEP_FILE = re.compile(r"^step_(\d{10})\.pt$")


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` that never leaves a partial file at ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


class CheckpointManager:
    """Numbered checkpoints ``step_XXXXXXXXXX.pt`` in ``directory`` plus ``best.pt``.

    Args:
        directory: where checkpoints live (created).
        keep_last: how many numbered checkpoints to keep (older ones are deleted after a
            successful save); ``best.pt`` is kept separately.
    """

    def __init__(self, directory: str | os.PathLike, keep_last: int = 2) -> None:
        if keep_last < 1:
            raise ValueError(f"keep_last must be >= 1, got {keep_last}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.keep_last = keep_last

    def _numbered(self) -> list[tuple[int, Path]]:
        found = []
        for p in self.directory.iterdir():
            m = _STEP_FILE.match(p.name)
            if m:
                found.append((int(m.group(1)), p))
        return sorted(found)

    def save(self, step: int, state: dict[str, Any], metric: float | None = None) -> Path:
        """Write checkpoint ``step`` atomically; update ``best.pt`` if ``metric`` is a new best."""
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        record = {"step": int(step), "metric": metric, "state": state}
        path = atomic_torch_save(record, self.directory / f"step_{step:010d}.pt")
        if metric is not None:
            best = self.best()
            if best is None or best["metric"] is None or metric > best["metric"]:
                atomic_torch_save(record, self.directory / "best.pt")
        for _, old in self._numbered()[: -self.keep_last]:
            old.unlink(missing_ok=True)
        return path

    def _load(self, path: Path) -> dict[str, Any]:
        try:
            return torch.load(path, map_location="cpu", weights_only=False)
        except Exception as err:  # noqa: BLE001
            raise ValueError(f"checkpoint {path} could not be read: {err}") from err

    def latest(self) -> dict[str, Any] | None:
        """The newest checkpoint ``{"step", "metric", "state"}``, or ``None`` if there is none."""
        numbered = self._numbered()
        return self._load(numbered[-1][1]) if numbered else None

    def best(self) -> dict[str, Any] | None:
        """The checkpoint with the highest metric so far, or ``None``."""
        path = self.directory / "best.pt"
        return self._load(path) if path.exists() else None
