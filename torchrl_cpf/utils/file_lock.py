"""An exclusive advisory file lock, so that concurrent runs never train the same artefact.

Several sweeps (or Hydra multirun workers) may reach the same cached stage at once: two table
rows of one task and seed share an estimator, every BEAR row shares its base policy. Without a
lock both processes would train it and write checkpoints into the same directory. The recipes
hold :func:`file_lock` on ``<stage directory>/.lock`` while they train a stage; a second process
prints that it waits, blocks until the first is done, then finds the finished checkpoints and
skips the training.

The lock is ``fcntl.flock`` on an open file: the operating system releases it when the holder
exits, however it exits (a killed run leaves no stale lock), and it serialises processes on one
machine. Across the nodes of a cluster it holds only where the shared filesystem supports
``flock`` (most NFS v4 and Lustre set-ups do; check yours). Within one process the lock is
re-entrant (a nested acquisition of the same path passes through), so a recipe that calls
another one for the same stage does not deadlock.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from torchrl_cpf.utils.file_lock import file_lock
    >>> path = Path(tempfile.mkdtemp()) / "stage" / ".lock"
    >>> with file_lock(path):
    ...     with file_lock(path):  # re-entrant in one process
    ...         path.exists()
    True
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import sys
from collections.abc import Iterator
from pathlib import Path

__all__ = ["file_lock"]

_HELD: dict[tuple[int, str], int] = {}  # (pid, resolved path) -> nesting depth (a forked child
# inherits this dict, not the lock: the pid tells them apart)


@contextlib.contextmanager
def file_lock(path: str | os.PathLike, message: str | None = None) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (created with its parent directories).

    Args:
        path: the lock file.
        message: printed to stderr once if another process holds the lock (default: a line
            naming ``path``), before this one waits for it.
    """
    key = (os.getpid(), str(Path(path).resolve()))
    if _HELD.get(key):
        _HELD[key] += 1
        try:
            yield
        finally:
            _HELD[key] -= 1
        return
    lock = Path(key[1])
    lock.parent.mkdir(parents=True, exist_ok=True)
    with lock.open("a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(message or f"waiting for another process that holds {lock}", file=sys.stderr,
                  flush=True)
            fcntl.flock(handle, fcntl.LOCK_EX)
        _HELD[key] = 1
        try:
            yield
        finally:
            del _HELD[key]
            fcntl.flock(handle, fcntl.LOCK_UN)
