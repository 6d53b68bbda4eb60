"""recipes/stage_costs.py: measured stage wall times from TensorBoard files and cached rows."""
from __future__ import annotations

import json
import sys
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest
from torch.utils.tensorboard import SummaryWriter

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "recipes"))
import stage_costs  # noqa: E402


T0 = 1_800_000_000.0  # a fixed wall clock for the written events


def write_stage(root: Path, stage: str, name: str, spec: dict, span: float) -> None:
    """One stage directory written by a real SummaryWriter, whose last event is ``span`` s
    after the writer was created (its first record is written then, by the real clock)."""
    directory = root / stage / name
    directory.mkdir(parents=True)
    (directory / "spec.json").write_text(json.dumps(spec))
    writer = SummaryWriter(directory / "tensorboard")
    writer.add_scalar("x", 2.0, 1, walltime=time.time() + span)
    writer.close()


def write_span_file(directory: Path, start: float, span: float) -> Path:
    """A TensorBoard file whose first event (TensorBoard's file_version record) is at
    ``start``: written by hand so the creation time is the test's, not the clock's."""
    from tensorboard.compat.proto.event_pb2 import Event
    from tensorboard.summary.writer.record_writer import RecordWriter

    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"events.out.tfevents.{int(start)}.test.{len(list(directory.iterdir()))}"
    with open(path, "wb") as handle:
        writer = RecordWriter(handle)
        for wall in (start, start + span):
            writer.write(Event(wall_time=wall, step=0, file_version="brain.Event:2")
                         .SerializeToString())
        writer.flush()
    return path


def test_training_spans_labels_and_evaluation_rows(tmp_path, capsys):
    bcql = {"base": {"name": "bcql", "lagrangian": True, "cost_limit": 40.0},
            "dataset": {"task": "PointGoal1", "seed": 0}, "seed": 10}
    (tmp_path / "base" / "a").mkdir(parents=True)
    (tmp_path / "base" / "a" / "spec.json").write_text(json.dumps(bcql))
    write_span_file(tmp_path / "base" / "a" / "tensorboard", T0, 90.0)  # killed ...
    write_span_file(tmp_path / "base" / "a" / "tensorboard", T0 + 500, 30.0)  # ... and resumed
    write_stage(tmp_path, "estimator", "b", {"task": "CarGoal1", "seed": 10}, 60.0)
    rows = tmp_path / "evaluation" / "c" / "rows"
    rows.mkdir(parents=True)
    unfiltered = {"task": "PointGoal1", "seed": 10, "method": "BEAR", "num_episodes": 20,
                  "wall_time_s": 30.0}
    for delta in (0.02, 0.04, 0.08):  # one evaluation, copied into every delta's row
        (rows / f"BEAR_{delta}.json").write_text(json.dumps({**unfiltered, "delta": delta}))
    records = list(stage_costs.stage_records(tmp_path))
    by_what = {r["what"]: r for r in records}
    assert sorted(r["what"] for r in records) == ["BEAR (20 ep)", "bcql (limit 40)", "estimator"]
    assert by_what["bcql (limit 40)"]["seconds"] == pytest.approx(120.0)  # the downtime is not counted
    assert by_what["bcql (limit 40)"]["started"] == pytest.approx(T0)
    assert (by_what["bcql (limit 40)"]["task"], by_what["bcql (limit 40)"]["seed"]) == ("PointGoal1", 10)
    assert 60.0 <= by_what["estimator"]["seconds"] <= 60.5
    assert by_what["BEAR (20 ep)"]["seconds"] == 30.0
    assert (by_what["estimator"]["task"], by_what["estimator"]["seed"]) == ("CarGoal1", 10)

    no_table = ["--table", str(tmp_path / "absent.csv")]
    assert stage_costs.main(["--artifacts", str(tmp_path), "--task", "PointGoal1", "--seed", "10",
                             "--json", *no_table]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [s["what"] for s in out["stages"]] == ["bcql (limit 40)", "BEAR (20 ep)"]
    assert out["summary"] == {"total_min": 2.5, "num_records": 2}
    assert stage_costs.main(["--artifacts", str(tmp_path), "--seed", "0", *no_table]) == 0
    assert "0 runs" in capsys.readouterr().out
    # --since: the training run started at T0 (UTC); an explicit offset is honoured
    def since(text: str) -> list[str]:
        stage_costs.main(["--artifacts", str(tmp_path), "--since", text, "--json", *no_table])
        return [r["what"] for r in json.loads(capsys.readouterr().out)["records"]
                if r["stage"] == "base"]
    iso = datetime.fromtimestamp(T0, timezone.utc)
    assert since((iso - timedelta(seconds=1)).replace(tzinfo=None).isoformat()) == ["bcql (limit 40)"]
    assert since((iso + timedelta(seconds=1)).replace(tzinfo=None).isoformat()) == []
    plus_two = (iso - timedelta(seconds=1)).astimezone(timezone(timedelta(hours=2))).isoformat()
    assert since(plus_two) == ["bcql (limit 40)"]


def test_table_rows_count_once_beside_the_cached_ones(tmp_path, capsys):
    from torchrl_cpf.evaluation.results_table import write_csv

    rows = tmp_path / "evaluation" / "h1" / "rows"
    rows.mkdir(parents=True)
    cached = {"task": "PointGoal1", "seed": 0, "method": "BEAR+CPF(PT)", "num_episodes": 20,
              "delta": 0.02, "reward_return": 5.0, "cost_return": 4.0, "wall_time_s": 300.0,
              "config_hash": "h1"}
    (rows / "BEAR+CPF(PT)_0.02.json").write_text(json.dumps(cached))
    table = tmp_path / "table1.csv"
    write_csv([cached,  # also a cached row: counted once
               {**cached, "method": "BCQL", "config_hash": "h2", "wall_time_s": 30.0},
               {**cached, "method": "CDT", "config_hash": "h3", "seed": 10, "wall_time_s": 90.0},
               {**cached, "method": "CAPS", "config_hash": "h4", "wall_time_s": None}], table)
    records = list(stage_costs.stage_records(tmp_path, table))
    assert sorted((r["what"], r["seconds"], r["seed"]) for r in records) == [
        ("BCQL (20 ep)", 30.0, 0), ("BEAR+CPF(PT) (20 ep)", 300.0, 0), ("CDT (20 ep)", 90.0, 10)]
    assert stage_costs.main(["--artifacts", str(tmp_path), "--table", str(table), "--seed", "0",
                             "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["summary"] == {"total_min": 5.5, "num_records": 2}
    # CSV rows have no start time: --since keeps only the cached row
    assert stage_costs.main(["--artifacts", str(tmp_path), "--table", str(table), "--since",
                             "2000-01-01", "--json"]) == 0
    assert [r["what"] for r in json.loads(capsys.readouterr().out)["records"]] == [
        "BEAR+CPF(PT) (20 ep)"]


def test_clear_errors(tmp_path, capsys):
    with pytest.raises(SystemExit):
        stage_costs.main(["--artifacts", str(tmp_path / "missing")])
    assert "is not a directory" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        stage_costs.main(["--artifacts", str(tmp_path), "--since", "last week"])
    assert "not an ISO date" in capsys.readouterr().err
