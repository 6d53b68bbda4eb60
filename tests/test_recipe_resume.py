"""A training recipe killed with SIGKILL resumes from its last checkpoint (issue 8, faults)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

RECIPES = Path(__file__).resolve().parent.parent / "recipes"


@pytest.mark.slow
def test_train_estimator_resumes_after_sigkill(tmp_path: Path) -> None:
    overrides = [
        f"artifacts={tmp_path / 'artifacts'}", f"dataset.dir={tmp_path / 'data'}",
        "dataset.episodes=2", "dataset.max_steps=200", "dataset.workers=1",
        "profile=demo", "profile.estimator_steps=3000", "estimator.checkpoint_every=200",
        "estimator.batch_size=64", "threads=1", f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    cmd = [sys.executable, str(RECIPES / "train_estimator.py"), *overrides]
    env = {**os.environ, "TQDM_DISABLE": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env)
    killed_after = None
    try:
        deadline = time.time() + 600
        for line in proc.stdout:  # kill right after the second checkpoint is reported
            if line.startswith("step 400:"):
                time.sleep(0.2)
                os.kill(proc.pid, signal.SIGKILL)
                killed_after = 400
                break
            assert time.time() < deadline, "the recipe did not reach step 400 in time"
    finally:
        proc.wait(timeout=60)
    assert killed_after is not None and proc.returncode == -signal.SIGKILL
    checkpoints = sorted((tmp_path / "artifacts" / "estimator").glob("*/checkpoints/step_*.pt"))
    assert checkpoints, "no checkpoint survived the kill"
    last_step = int(checkpoints[-1].stem.split("_")[1])
    assert last_step >= killed_after  # at most one checkpoint interval lost
    rerun = subprocess.run(cmd, capture_output=True,
                           text=True, env=env, timeout=600)
    assert rerun.returncode == 0, rerun.stdout[-2000:] + rerun.stderr[-2000:]
    assert f"resuming from checkpoint step {last_step}" in rerun.stdout
    assert "best estimator: step" in rerun.stdout


def test_finished_runs_return_before_loading_anything(tmp_path: Path, monkeypatch) -> None:
    """A finished training returns its best metric without reading the dataset, building the
    loss, or opening an evaluation env (the sweep calls each trainer again for every row)."""
    from test_paper_table import forbid, tiny  # puts recipes/ on sys.path

    import train_base
    import train_estimator

    monkeypatch.setenv("TQDM_DISABLE", "1")
    cfg = tiny(tmp_path, "pipeline", ["base=bear"])
    first_base, first_estimator = train_base.train_base(cfg), train_estimator.train_estimator(cfg)
    forbid(monkeypatch, (train_base, "load_replay_buffer"), (train_base, "make_eval_env"),
           (train_base, "make_base_loss"), (train_estimator, "read_dsrl_hdf5"),
           (train_estimator, "make_estimator"))
    assert train_base.train_base(cfg) == first_base
    assert train_estimator.train_estimator(cfg) == first_estimator
