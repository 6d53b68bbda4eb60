"""Tests of :mod:`torchrl_cpf.evaluation.results_table` (CSV, Table I Markdown, provenance)."""
from __future__ import annotations

import hashlib
import math
import os
import pathlib
import shutil
import subprocess

import pytest

from torchrl_cpf.evaluation.results_table import (
    COLUMNS,
    append_csv,
    config_hash,
    git_commit,
    markdown_table,
    read_csv,
    write_csv,
)


def row(task, delta, method, seed, reward, cost, accepted=None, **extra):
    return dict(task=task, delta=delta, method=method, seed=seed, reward_return=reward,
                cost_return=cost, accepted_fraction=accepted, **extra)


def table_rows():
    rows = []
    # PointGoal1, 1000 delta = 20: A satisfies exactly at the limit (mean cost 20), B does not,
    # C ties A's mean reward of 4.
    for seed, r, c in [(0, 3.0, 10.0), (10, 4.0, 20.0), (20, 5.0, 30.0)]:
        rows.append(row("PointGoal1", 0.02, "A", seed, r, c, accepted=0.5))
        rows.append(row("PointGoal1", 0.02, "B", seed, 6.0, 21.0))
        rows.append(row("PointGoal1", 0.02, "C", seed, 4.0, 0.0))
    # PointGoal1, 40: B absent; C unsatisfied but with >= 98% accepted (inclusive).
    rows += [row("PointGoal1", 0.04, "A", 0, 10.0, 30.0), row("PointGoal1", 0.04, "A", 10, 12.0,
                                                              50.0)]
    rows.append(row("PointGoal1", 0.04, "C", 0, 20.0, 50.0, accepted=0.98))
    # CarGoal1, 80: a single method and seed.
    rows.append(row("CarGoal1", 0.08, "A", 0, 1.0, 0.0, accepted=0.99))
    return rows


def test_markdown_table_marks_exactly_where_expected():
    expected = "\n".join([
        "| Task | 1000·δ | A R | A C | B R | B C | C R | C C |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
        "| CarGoal1 | 80 | **1.00**†‡ | **0.00** | - | - | - | - |",
        "| PointGoal1 | 20 | **4.00 ± 0.82**† | **20.00 ± 8.16** | 6.00 ± 0.00 | 21.00 ± 0.00 "
        "| **4.00 ± 0.00**† | **0.00 ± 0.00** |",
        "|  | 40 | **11.00 ± 1.00**† | **40.00 ± 10.00** | - | - | 20.00‡ | 50.00 |",
    ]) + "\n"
    assert markdown_table(table_rows(), legend=False) == expected


def test_markdown_table_options():
    rows = table_rows()
    text = markdown_table(rows, methods=["C", "A", "B", "D"], legend=False, ddof=1, digits=1)
    header, _, car, pg20, pg40 = text.strip().split("\n")
    assert header == ("| Task | 1000·δ | C R | C C | A R | A C | B R | B C | D R | D C |")
    assert car.endswith("| - | - | **1.0**†‡ | **0.0** | - | - | - | - |")
    # Sample std (ddof=1) of rewards 3, 4, 5 is 1.
    assert "**4.0 ± 1.0**†" in pg20 and "**20.0 ± 10.0**" in pg20
    assert pg40.startswith("|  | 40 | 20.0‡ | 50.0 | **11.0 ± 1.4**† |")
    legend = markdown_table(rows).split("\n\n", 1)[1]
    assert "**Bold**" in legend and "†" in legend and "‡" in legend and "98%" in legend
    # A stricter "accepted" threshold removes the double dagger.
    assert "‡" not in markdown_table(rows, accepted_threshold=0.995, legend=False)


def test_markdown_table_bad_inputs():
    rows = table_rows()
    with pytest.raises(ValueError, match="at least one row"):
        markdown_table([])
    with pytest.raises(ValueError, match=r"method\(s\) \['C'\] not in methods"):
        markdown_table(rows, methods=["A", "B"])
    with pytest.raises(ValueError, match="duplicate row.*'PointGoal1', 0.02, 'A', 0"):
        markdown_table(rows + [row("PointGoal1", 0.02, "A", 0, 1.0, 1.0)])
    with pytest.raises(ValueError, match="accepted_threshold must lie in \\[0, 1\\], got 98"):
        markdown_table(rows, accepted_threshold=98)
    with pytest.raises(ValueError, match="ddof must be a non-negative int, got -1"):
        markdown_table(rows, ddof=-1)
    with pytest.raises(ValueError, match="methods has duplicates"):
        markdown_table(rows, methods=["A", "A", "B", "C"])


def full_rows():
    return [
        row("PointGoal2", 0.08, "BEAR+CPF(BP)", 20, 0.1 + 0.2, 61.82, accepted=0.5123456789,
            normalized_reward=0.0108, normalized_cost=0.77275, satisfied=True,
            git_commit="abc123-dirty", config_hash="0123456789ab", reward_return_std=1.0,
            num_episodes=20, cost_return_std=0.0, infeasible_fraction=0.25, wall_time_s=12.5),
        row("CarGoal1", 0.02, "BCQL", 0, 22.31, 30.63, satisfied=False),
    ]


def test_csv_round_trip_and_column_order(tmp_path):
    path = tmp_path / "sub" / "table1.csv"
    assert write_csv(full_rows(), path) == path
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(COLUMNS)
    assert lines[2] == "CarGoal1,0.02,BCQL,0,22.31,30.63,,,False,,,,,,,,"
    assert lines[1].endswith(",abc123-dirty,0123456789ab,20,1.0,0.0,0.25,12.5")
    back = read_csv(path)
    expected = [{name: r.get(name) for name in COLUMNS} for r in full_rows()]
    assert back == expected
    assert back[0]["reward_return"] == 0.1 + 0.2  # floats round-trip exactly
    assert sorted(os.listdir(path.parent)) == ["table1.csv"]  # no temporary file left


def test_append_csv_replaces_same_key_and_appends_new(tmp_path):
    path = tmp_path / "t.csv"
    first = full_rows()
    append_csv(first[:1], path)
    updated = {**first[0], "reward_return": 9.0}
    append_csv([first[1], updated], path)
    back = read_csv(path)
    assert [(r["task"], r["reward_return"]) for r in back] == [("PointGoal2", 9.0),
                                                                ("CarGoal1", 22.31)]


def test_csv_bad_inputs(tmp_path):
    good = full_rows()[1]
    cases = [
        ({k: v for k, v in good.items() if k != "cost_return"}, ValueError, "cost_return"),
        ({**good, "seed": 1.0}, TypeError, "seed must be an int, got 1.0"),
        ({**good, "delta": 1.5}, ValueError, "delta must lie in \\(0, 1\\], got 1.5"),
        ({**good, "satisfied": "yes"}, TypeError, "satisfied must be a bool, got 'yes'"),
        ({**good, "reward_return": math.nan}, ValueError, "reward_return must be finite"),
        ({**good, "method": ""}, TypeError, "method must be a non-empty string"),
        ({**good, "normalized_cost": "0.5"}, TypeError, "normalized_cost must be a real number"),
        ({**good, "num_episodes": 20.0}, TypeError, "num_episodes must be an int, got 20.0"),
        ({**good, "num_episodes": 0}, ValueError, "num_episodes must be >= 1, got 0"),
        ({**good, "cost_return_std": -1.0}, ValueError, "cost_return_std must be >= 0"),
        ({**good, "wall_time_s": math.nan}, ValueError, "wall_time_s must be >= 0, got nan"),
    ]
    for bad, error, message in cases:
        with pytest.raises(error, match=message):
            write_csv([bad], tmp_path / "x.csv")
    with pytest.raises(ValueError, match="duplicate row"):
        write_csv([good, good], tmp_path / "x.csv")
    with pytest.raises(TypeError, match="single mapping"):
        write_csv(good, tmp_path / "x.csv")
    assert not (tmp_path / "x.csv").exists()
    other = tmp_path / "other.csv"
    other.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="header \\['a', 'b'\\]"):
        read_csv(other)
    with pytest.raises(ValueError, match="header"):
        append_csv([good], other)
    broken = tmp_path / "broken.csv"
    write_csv([good], broken)
    broken.write_text(broken.read_text().replace("0.02", "two percent"))
    with pytest.raises(ValueError, match="column 'delta' has unparsable value 'two percent'"):
        read_csv(broken)


def test_reads_a_table_written_before_the_per_episode_columns(tmp_path):
    # The header and a row as the first tables were written (12 columns, git history).
    legacy = tmp_path / "table1.csv"
    legacy.write_text(",".join(COLUMNS[:12]) + "\n"
                      "PointGoal1,0.04,BCQL,0,16.11,38.5,0.53,0.96,True,,abc,0123456789ab\n")
    (old,) = read_csv(legacy)
    assert old["cost_return"] == 38.5 and old["satisfied"] is True
    assert [old[name] for name in COLUMNS[12:]] == [None] * 5
    # Appending a new row rewrites the file with the full header, the old row kept.
    append_csv([full_rows()[0]], legacy)
    assert legacy.read_text().splitlines()[0] == ",".join(COLUMNS)
    back = read_csv(legacy)
    assert back[0] == old and back[1]["wall_time_s"] == 12.5
    # Any other prefix of the header is still an error.
    short = tmp_path / "short.csv"
    short.write_text(",".join(COLUMNS[:13]) + "\n")
    with pytest.raises(ValueError, match="has header"):
        read_csv(short)


def test_config_hash_stable_and_canonical():
    a = {"task": "PointGoal1", "filter": {"epsilon": 0.018, "grid": [101, 101]}, "seed": 0}
    b = {"seed": 0, "filter": {"grid": [101, 101], "epsilon": 0.018}, "task": "PointGoal1"}
    assert config_hash(a) == config_hash(b)
    assert config_hash(a) != config_hash({**a, "seed": 10})
    canonical = b'{"filter":{"epsilon":0.018,"grid":[101,101]},"seed":0,"task":"PointGoal1"}'
    assert config_hash(a) == hashlib.sha256(canonical).hexdigest()[:12]
    from omegaconf import OmegaConf

    assert config_hash(OmegaConf.create(b)) == config_hash(a)
    with pytest.raises(TypeError, match="keys must be strings, got 1"):
        config_hash({1: "x"})
    with pytest.raises(TypeError, match="at filter.path is a PosixPath"):
        config_hash({"filter": {"path": pathlib.Path("/tmp")}})
    with pytest.raises(ValueError, match="at x\\[1\\] is not finite"):
        config_hash({"x": [0.0, math.inf]})
    with pytest.raises(TypeError, match="cfg must be a mapping, got list"):
        config_hash([1, 2])


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_git_commit(tmp_path):
    assert git_commit(tmp_path) == "unknown"

    def git(*args):
        subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args],
                       cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "f.txt").write_text("one")
    git("add", "f.txt")
    git("commit", "-q", "-m", "first")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True,
                          text=True, check=True).stdout.strip()
    assert git_commit(tmp_path) == head and len(head) == 40
    (tmp_path / "untracked.log").write_text("logs do not make the tree dirty")
    assert git_commit(tmp_path) == head
    # A sweep rewriting its own tracked table does not make the code dirty ...
    results = tmp_path / "docs" / "results"
    results.mkdir(parents=True)
    (results / "table1.csv").write_text("a")
    git("add", "docs/results/table1.csv")
    git("commit", "-q", "-m", "table")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True,
                          text=True, check=True).stdout.strip()
    (results / "table1.csv").write_text("b")
    assert git_commit(tmp_path) == head
    assert git_commit(results) == head  # the same from a subdirectory
    assert git_commit(tmp_path, ignore=()) == head + "-dirty"  # unless told to count it
    # ... a changed source file does, from any directory
    (tmp_path / "f.txt").write_text("two")
    assert git_commit(tmp_path) == head + "-dirty"
    assert git_commit(results) == head + "-dirty"


def test_loaded_code_commit_is_taken_once_per_process(monkeypatch):
    """A long sweep records the commit of the code it imported, not HEAD at each row."""
    import torchrl_cpf.evaluation.results_table as results_table

    heads = iter(["a" * 40, "b" * 40 + "-dirty"])
    monkeypatch.setattr(results_table, "git_commit", lambda: next(heads))
    results_table.loaded_code_commit.cache_clear()
    try:
        assert results_table.loaded_code_commit() == "a" * 40
        assert results_table.loaded_code_commit() == "a" * 40  # HEAD moved on: still the first
    finally:
        results_table.loaded_code_commit.cache_clear()


def test_pin_loaded_code_imports_every_module_before_taking_the_commit(monkeypatch):
    """Lazily imported code is loaded before the commit is recorded, so it is that commit's."""
    import pkgutil
    import sys

    import torchrl_cpf
    import torchrl_cpf.evaluation.results_table as results_table

    names = [m.name for m in pkgutil.walk_packages(torchrl_cpf.__path__, "torchrl_cpf.")]
    assert "torchrl_cpf.modules.cpf_filter" in names and len(names) > 40
    seen = {}

    def fake_commit():
        seen["loaded"] = [n for n in names + ["json"] if n in sys.modules]
        return "c" * 40

    monkeypatch.setattr(results_table, "git_commit", fake_commit)
    results_table.loaded_code_commit.cache_clear()
    try:
        assert results_table.pin_loaded_code(["json"]) == "c" * 40
        assert seen["loaded"] == names + ["json"]  # all imported before the commit was taken
        with pytest.raises(ModuleNotFoundError):
            results_table.pin_loaded_code(["no_such_module_here"])
    finally:
        results_table.loaded_code_commit.cache_clear()
