"""recipes/stage_costs.py: measured stage wall times from TensorBoard files and cached rows."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pytest
from torch.utils.tensorboard import SummaryWriter

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "recipes"))
import stage_costs  # noqa: E402


def write_stage(root: Path, stage: str, name: str, spec: dict, spans_s: list[float]) -> None:
    """One stage directory whose TensorBoard files (one per 'resume') end spans_s after their
    creation."""
    directory = root / stage / name
    directory.mkdir(parents=True)
    (directory / "spec.json").write_text(json.dumps(spec))
    for i, span in enumerate(spans_s):
        created = int(time.time())
        writer = SummaryWriter(directory / "tensorboard", filename_suffix=f".{i}")
        writer.add_scalar("x", 1.0, 0, walltime=created + 1.0)
        writer.add_scalar("x", 2.0, 1, walltime=created + span)
        writer.close()
        time.sleep(1.01)  # the next file gets another creation second in its name


def test_training_spans_labels_and_evaluation_rows(tmp_path, capsys):
    bcql = {"base": {"name": "bcql", "lagrangian": True, "cost_limit": 40.0},
            "dataset": {"task": "PointGoal1"}, "seed": 0}
    write_stage(tmp_path, "base", "a", bcql, [90.0, 30.0])  # killed once and resumed
    write_stage(tmp_path, "estimator", "b", {"task": "CarGoal1", "seed": 10}, [60.0])
    rows = tmp_path / "evaluation" / "c" / "rows"
    rows.mkdir(parents=True)
    (rows / "BEAR_0.02.json").write_text(json.dumps(
        {"task": "PointGoal1", "seed": 0, "method": "BEAR", "num_episodes": 20, "wall_time_s": 30.0}))
    records = list(stage_costs.stage_records(tmp_path))
    by_what = {r["what"]: r for r in records}
    assert set(by_what) == {"bcql (limit 40)", "estimator", "BEAR (20 ep)"}
    # spans are counted from the second in the file name: at most 1 s more than written
    assert 120.0 <= by_what["bcql (limit 40)"]["seconds"] <= 122.0
    assert 60.0 <= by_what["estimator"]["seconds"] <= 61.0
    assert by_what["BEAR (20 ep)"]["seconds"] == 30.0
    assert (by_what["estimator"]["task"], by_what["estimator"]["seed"]) == ("CarGoal1", 10)

    assert stage_costs.main(["--artifacts", str(tmp_path), "--task", "PointGoal1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [s["what"] for s in out["stages"]] == ["bcql (limit 40)", "BEAR (20 ep)"]
    assert out["summary"]["num_records"] == 2
    assert out["summary"]["total_min"] == pytest.approx((by_what["bcql (limit 40)"]["seconds"] + 30) / 60, abs=0.01)
    assert stage_costs.main(["--artifacts", str(tmp_path), "--since", "2999-01-01"]) == 0
    assert "0 runs" in capsys.readouterr().out


def test_clear_errors(tmp_path, capsys):
    with pytest.raises(SystemExit):
        stage_costs.main(["--artifacts", str(tmp_path / "missing")])
    assert "is not a directory" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        stage_costs.main(["--artifacts", str(tmp_path), "--since", "last week"])
    assert "not an ISO date" in capsys.readouterr().err
