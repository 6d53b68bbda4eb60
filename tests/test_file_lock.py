from __future__ import annotations

import multiprocessing as mp
import time
from pathlib import Path

from torchrl_cpf.utils.file_lock import file_lock


def _hold(path: str, marker: str, ready, seconds: float) -> None:
    with file_lock(path):
        ready.set()
        time.sleep(seconds)
        Path(marker).write_text("done")


def test_a_second_process_waits_until_the_first_releases(tmp_path, capfd):
    # The holder writes its marker just before it releases: whoever gets the lock next sees it.
    path, marker = tmp_path / "stage" / ".lock", tmp_path / "marker"
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    holder = ctx.Process(target=_hold, args=(str(path), str(marker), ready, 1.5))
    holder.start()
    try:
        assert ready.wait(60)
        start = time.perf_counter()
        with file_lock(path, message="busy stage"):
            waited = time.perf_counter() - start
            assert marker.read_text() == "done"
        assert waited > 0.5
        assert "busy stage" in capfd.readouterr().err
    finally:
        holder.join(60)
    assert holder.exitcode == 0


def test_the_lock_is_free_after_its_holder_dies(tmp_path):
    # A killed holder leaves no stale lock: the operating system drops it with the process.
    path = tmp_path / ".lock"
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    holder = ctx.Process(target=_hold, args=(str(path), str(tmp_path / "m"), ready, 600))
    holder.start()
    assert ready.wait(60)
    holder.kill()
    holder.join(60)
    start = time.perf_counter()
    with file_lock(path):
        assert time.perf_counter() - start < 5


def test_reentrant_in_one_process_and_released_on_error(tmp_path):
    path = tmp_path / "a" / ".lock"
    try:
        with file_lock(path):
            with file_lock(path):  # would deadlock if flock were taken twice
                raise RuntimeError("boom")
    except RuntimeError:
        pass
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    other = ctx.Process(target=_hold, args=(str(path), str(tmp_path / "m2"), ready, 0.0))
    other.start()
    assert ready.wait(60)  # the lock was released despite the error
    other.join(60)
    assert other.exitcode == 0


def _try(path: str, started, out) -> None:
    started.set()
    start = time.perf_counter()
    with file_lock(path):
        out.value = time.perf_counter() - start


def test_a_forked_child_does_not_inherit_the_parents_hold(tmp_path):
    # The child of a process that holds the lock must wait for it like any other process.
    path = tmp_path / ".lock"
    ctx = mp.get_context("fork")
    started, waited = ctx.Event(), ctx.Value("d", -1.0)
    with file_lock(path):
        child = ctx.Process(target=_try, args=(str(path), started, waited))
        child.start()
        assert started.wait(60)
        time.sleep(1.0)
    child.join(60)
    assert child.exitcode == 0 and waited.value > 0.5
