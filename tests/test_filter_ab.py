"""``benchmarks/filter_ab.py``: its clear errors, and one short run against this checkout."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "benchmarks" / "filter_ab.py"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          timeout=600, cwd=ROOT)


@pytest.mark.parametrize("args, message", [
    ([], "--against must be a checkout root holding torchrl_cpf/"),
    (["--against", "/nonexistent"], "--against must be a checkout root holding torchrl_cpf/"),
    (["--against", str(ROOT), "--grids", "sac"], "unknown grids or states"),
    (["--against", str(ROOT), "--states", "most"], "unknown grids or states"),
    (["--against", str(ROOT), "--reps", "0"], "--reps must be >= 1"),
])
def test_bad_arguments_are_named(args, message):
    result = run(*args)
    assert result.returncode == 2
    assert message in result.stderr


def test_a_checkout_without_the_filter_stops_the_run(tmp_path):
    (tmp_path / "torchrl_cpf").mkdir()
    (tmp_path / "torchrl_cpf" / "__init__.py").write_text("")  # a package, but not this one
    result = run("--against", str(tmp_path), "--reps", "1", "--states", "high")
    assert result.returncode != 0
    # the package is the fake one; an editable install supplies its missing modules from this
    # checkout, and the run stops rather than time that filter (without one the import fails)
    assert (f"the worker for {tmp_path} imported torchrl_cpf" in result.stderr
            or "a worker exited" in result.stderr), result.stderr


def test_a_short_run_against_this_checkout():
    result = run("--against", str(ROOT), "--reps", "3", "--states", "high", "--grids", "bear")
    assert result.returncode == 0, result.stderr
    output = json.loads(result.stdout)
    rows = output["results"]
    assert [(r["state"], r["mode"]) for r in rows] == [("high", "random"),
                                                      ("high", "deterministic")]
    for row in rows:
        assert row["mean_evaluated"]["full"] == 101 * 101  # the full grid evaluates everything
        assert row["mean_evaluated"]["this"] == row["mean_evaluated"]["against"] < 101 * 101
        assert row["ratio_against_over_this"] == pytest.approx(
            row["median_ms"]["against"] / row["median_ms"]["this"])
    summary = output["summary"]
    assert summary["ratio_min"] == min(r["ratio_against_over_this"] for r in rows)
    assert set(summary) >= {"ratio_max", "speedup_min_this", "speedup_high_accept_against"}
