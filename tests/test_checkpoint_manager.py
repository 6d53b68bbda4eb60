from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import torch

from torchrl_cpf.utils.checkpoint_manager import CheckpointManager, atomic_torch_save


def test_latest_best_and_pruning(tmp_path) -> None:  # noqa: ANN001
    m = CheckpointManager(tmp_path, keep_last=2)
    assert m.latest() is None and m.best() is None
    for step, metric in [(1, 0.5), (2, 2.0), (3, 1.0)]:
        m.save(step, {"x": torch.tensor([step])}, metric=metric)
    assert m.latest()["step"] == 3
    assert m.best()["step"] == 2 and m.best()["metric"] == 2.0
    assert sorted(p.name for p in tmp_path.glob("step_*.pt")) == [
        "step_0000000002.pt", "step_0000000003.pt"]


def test_bad_input(tmp_path) -> None:  # noqa: ANN001
    with pytest.raises(ValueError, match="keep_last must be >= 1, got 0"):
        CheckpointManager(tmp_path, keep_last=0)
    with pytest.raises(ValueError, match="step must be >= 0, got -1"):
        CheckpointManager(tmp_path).save(-1, {})
    (tmp_path / "step_0000000005.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="could not be read"):
        CheckpointManager(tmp_path).latest()


def test_failed_write_leaves_previous_file(tmp_path) -> None:  # noqa: ANN001
    path = tmp_path / "c.pt"
    atomic_torch_save({"v": 1}, path)

    class Unpicklable:
        def __reduce__(self):  # noqa: ANN204
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        atomic_torch_save({"v": Unpicklable()}, path)
    assert torch.load(path)["v"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["c.pt"]  # no temp file left behind


def test_sigkill_during_writes_leaves_a_loadable_checkpoint(tmp_path) -> None:  # noqa: ANN001
    """A real SIGKILL while a subprocess writes large checkpoints in a loop."""
    script = textwrap.dedent(f"""
        import torch
        from torchrl_cpf.utils.checkpoint_manager import CheckpointManager
        m = CheckpointManager({str(tmp_path)!r}, keep_last=2)
        big = torch.randn(500_000)
        step = 0
        while True:
            step += 1
            m.save(step, {{"big": big + step}})
            print(step, flush=True)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        for _ in range(3):  # wait until a few checkpoints exist, then kill mid-stream
            assert proc.stdout.readline()
        time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    manager = CheckpointManager(tmp_path)
    latest = manager.latest()
    assert latest is not None and latest["step"] >= 3
    # every complete checkpoint holds big + step for the same big: intact files agree
    kept = [torch.load(p) for p in sorted(tmp_path.glob("step_*.pt"))]
    assert len(kept) >= 1
    for record in kept:
        torch.testing.assert_close(record["state"]["big"] - record["step"],
                                   kept[0]["state"]["big"] - kept[0]["step"])
