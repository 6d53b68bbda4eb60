"""The paper's Table I as data, checked against what the paper's text says about it, and the
Markdown comparison against a NumPy recomputation."""
from __future__ import annotations

import itertools
import re

import numpy as np
import pytest

from torchrl_cpf.evaluation.paper_reference_table import (
    PAPER_METHODS,
    PAPER_TABLE_I,
    matches_paper,
    paper_comparison_markdown,
)

TASKS = ("CarGoal1", "CarGoal2", "PointGoal1", "PointGoal2")
DELTAS = (0.02, 0.04, 0.08)
NOT_RUN_BP = {("CarGoal1", 0.08), ("PointGoal1", 0.04), ("PointGoal1", 0.08)}  # the paper's '-'


def _entries(method: str) -> list:
    return [e for e in PAPER_TABLE_I if e.method == method]


def test_transcription_covers_the_table_less_the_bp_entries_not_run():
    keys = {(e.task, e.delta, e.method) for e in PAPER_TABLE_I}
    assert len(keys) == len(PAPER_TABLE_I)
    expected = {(t, d, m) for t, d, m in itertools.product(TASKS, DELTAS, PAPER_METHODS)
                if not (m == "BEAR+CPF(BP)" and (t, d) in NOT_RUN_BP)}
    assert keys == expected
    for e in PAPER_TABLE_I:  # the paper gives a std over seeds for its own method only
        has_std = e.reward_std is not None and e.cost_std is not None
        assert has_std == ("CPF" in e.method), e
        assert e.cost_return >= 0.0 and (e.cost_std is None or e.cost_std >= 0.0)


def test_transcription_agrees_with_the_papers_text():
    """Sec. VI-B: every CPF(PT) setting is satisfied, and 'the strongest reported baseline, CAPS,
    satisfies it in 8 out of 12 settings'; Table I: CPF(BP) is bold wherever it was run."""
    def satisfied(e) -> bool:  # noqa: ANN001
        return e.cost_return <= 1000 * e.delta

    for method in ("BCQ+CPF(PT)", "BEAR+CPF(PT)", "BEAR+CPF(BP)"):
        assert all(satisfied(e) for e in _entries(method)), method
    assert sum(satisfied(e) for e in _entries("CAPS")) == 8
    best_baseline = max(sum(satisfied(e) for e in _entries(m))
                        for m in ("CDT", "CAPS", "BCQL", "BEARL"))
    assert best_baseline == 8  # CAPS is the strongest baseline


def _random_rows(rng: np.random.Generator) -> list[dict]:
    rows = []
    for task, delta, method in itertools.product(TASKS[:2], DELTAS, PAPER_METHODS + ("BCQ",)):
        for seed in rng.choice([0, 10, 20], size=rng.integers(1, 4), replace=False):
            rows.append(dict(task=task, delta=delta, method=method, seed=int(seed),
                             reward_return=float(rng.normal(5, 3)),
                             cost_return=float(rng.uniform(0, 2500 * delta))))
    return rows


def _cells(markdown: str) -> list[list[str]]:
    return [[c.strip() for c in line.strip("|").split("|")] for line in markdown.splitlines()
            if line.startswith("|") and not line.startswith("|---")]


def test_comparison_cells_match_a_numpy_recomputation():
    rng = np.random.default_rng(0)
    rows = _random_rows(rng)
    text = paper_comparison_markdown(rows, legend=False)
    table, summary = text.split("\n\n")
    paper = {(e.task, e.delta, e.method): e for e in PAPER_TABLE_I}
    task = delta = None
    seen = set()
    for cells in _cells(table)[1:]:
        task = cells[0] or task
        delta = float(cells[1]) / 1000 if cells[1] else delta
        method = cells[2]
        mine = [r for r in rows if (r["task"], r["delta"], r["method"]) == (task, delta, method)]
        rewards = np.array([r["reward_return"] for r in mine])
        costs = np.array([r["cost_return"] for r in mine])
        ok = costs.mean() <= 1000 * delta
        for cell, values in ((cells[3], rewards), (cells[4], costs)):
            assert cell.startswith("**") == ok
            numbers = [float(x) for x in re.findall(r"-?\d+\.\d+", cell)]
            assert numbers[0] == pytest.approx(values.mean(), abs=0.005)
            if len(values) > 1:
                assert numbers[1] == pytest.approx(values.std(), abs=0.005)
            else:
                assert len(numbers) == 1
        assert int(cells[5]) == len(mine)
        entry = paper[(task, delta, method)]
        paper_ok = entry.cost_return <= 1000 * delta
        for cell, mean, std in ((cells[6], entry.reward_return, entry.reward_std),
                                (cells[7], entry.cost_return, entry.cost_std)):
            assert cell.startswith("**") == paper_ok
            numbers = [float(x) for x in re.findall(r"-?\d+\.\d+", cell)]
            assert numbers == ([mean] if std is None else [mean, std])
        seen.add((task, delta, method))
    # every setting both sides have, and only those (BCQ is not in the paper's table)
    assert seen == {(r["task"], r["delta"], r["method"]) for r in rows} & set(paper)
    for cells in _cells(summary)[1:]:
        method = cells[0]
        keys = [k for k in seen if k[2] == method]
        here = [np.mean([r["cost_return"] for r in rows if (r["task"], r["delta"], r["method"])
                         == k]) <= 1000 * k[1] for k in keys]
        assert int(cells[1]) == len(keys)
        assert int(cells[2]) == sum(here)
        assert int(cells[3]) == sum(paper[k].cost_return <= 1000 * k[1] for k in keys)
        here_rewards = [np.mean([r["reward_return"] for r in rows
                                 if (r["task"], r["delta"], r["method"]) == k]) for k in keys]
        assert float(cells[4]) == pytest.approx(np.mean(here_rewards), abs=0.005)
        assert float(cells[5]) == pytest.approx(np.mean([paper[k].reward_return for k in keys]),
                                                abs=0.005)


def test_comparison_method_order_and_selection():
    rows = [dict(task="PointGoal2", delta=0.04, method=m, seed=0, reward_return=1.0,
                 cost_return=1.0) for m in ("CAPS", "BEAR+CPF(BP)", "CDT")]
    text = paper_comparison_markdown(rows, methods=["BEAR+CPF(BP)", "CDT"], legend=False)
    methods = [c[2] for c in _cells(text.split("\n\n")[0])[1:]]
    assert methods == ["BEAR+CPF(BP)", "CDT"]


def test_matches_paper_is_the_set_of_transcribed_settings():
    for task, delta, method in itertools.product(TASKS, DELTAS, PAPER_METHODS + ("BCQ",)):
        row = dict(task=task, delta=delta + 1e-15, method=method)  # CSV round-off tolerated
        not_run = method == "BEAR+CPF(BP)" and (task, delta) in NOT_RUN_BP
        expected = method != "BCQ" and not not_run
        assert matches_paper(row) == expected


_ONE_ROW = [dict(task="CarGoal1", delta=0.02, method="CDT", seed=0, reward_return=1.0,
                 cost_return=1.0)]


@pytest.mark.parametrize("rows,kwargs,message", [
    (_ONE_ROW, {"methods": ["BCQ"]}, "has no method"),
    (_ONE_ROW, {"digits": -1}, "digits must be"),
    ([dict(task="CarGoal1", delta=0.08, method="BEAR+CPF(BP)", seed=0, reward_return=1.0,
           cost_return=1.0)], {}, "no row matches"),
    (_ONE_ROW * 2, {}, "duplicate"),
])
def test_error_bad_comparison_input(rows, kwargs, message):
    with pytest.raises(ValueError, match=message):
        paper_comparison_markdown(rows, **kwargs)

