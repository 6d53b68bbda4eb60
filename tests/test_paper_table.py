"""The experiment recipes of issue 5: Table I bookkeeping (resume, skip, Markdown), the Fig. 2 and
Fig. 3 recipes' pure parts, the Hydra launcher configs, and (slow) the real tiny pipeline."""
from __future__ import annotations

import doctest
import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
sys.path.insert(0, str(RECIPES))
import experiment_utils  # noqa: E402
import inaccurate_estimator  # noqa: E402
import paper_table  # noqa: E402
import sensitivity  # noqa: E402
import stage_costs  # noqa: E402
import update_readme_tables  # noqa: E402
import violation_breakdown  # noqa: E402
from utils import calibration_min_bias  # noqa: E402
from experiment_utils import (RowKey, cell_config, completed_keys, planned_rows,  # noqa: E402
                              read_points_csv, record_row, record_skipped, write_markdown,
                              write_points_csv)

from torchrl_cpf.evaluation.results_table import COLUMNS, read_csv, write_csv  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")
CONFIG = RECIPES / "config"


# ------------------------------------------------------------------------------ bookkeeping
def fake_row(key: RowKey) -> dict:
    """A row whose numbers are a function of its key (so a rerun must reproduce them)."""
    cost = 1000 * key.delta * (0.5 if "CPF" in key.method else 1.5)
    return {**key._asdict(), "reward_return": key.seed + 100 * key.delta, "cost_return": cost,
            "satisfied": cost <= 1000 * key.delta, "accepted_fraction": 0.5,
            "git_commit": "abc", "config_hash": "0123456789ab"}


class CountingRunner:
    """Stands in for TableRowRunner: counts the rows it runs; BP rows of seed 10 are skipped;
    raises on call number ``fail_at`` (a killed sweep)."""

    calls: list[RowKey] = []
    fail_at: int | None = None

    def __init__(self, cfg) -> None:  # noqa: ANN001
        pass

    def __call__(self, key: RowKey) -> dict | str:
        CountingRunner.calls.append(key)
        if CountingRunner.fail_at is not None and len(CountingRunner.calls) == self.fail_at:
            raise KeyboardInterrupt("killed")
        if key.method.endswith("(BP)") and key.seed == 10:
            return "BP not run: test"
        return fake_row(key)


def table_config(tmp_path: Path) -> OmegaConf:
    return OmegaConf.create({
        "tasks": ["PointGoal1", "CarGoal1"], "seeds": [0, 10], "deltas": [0.02, 0.04],
        "methods": ["BCQL", "BEAR+CPF(PT)", "BEAR+CPF(BP)"], "threads": 1,
        "table": {"csv": str(tmp_path / "t.csv"), "markdown": str(tmp_path / "t.md"),
                  "skipped": str(tmp_path / "s.json")}})


def test_sweep_resumes_after_a_kill_and_skips_finished_rows(tmp_path, monkeypatch):
    monkeypatch.setattr(paper_table, "TableRowRunner", CountingRunner)
    cfg = table_config(tmp_path)
    plan = planned_rows(cfg.tasks, cfg.seeds, cfg.methods, cfg.deltas)
    assert len(plan) == 2 * 2 * 3 * 2
    CountingRunner.calls, CountingRunner.fail_at = [], 7
    with pytest.raises(KeyboardInterrupt):
        paper_table.paper_table(cfg)
    assert CountingRunner.calls == plan[:7]
    assert len(read_csv(cfg.table.csv)) == 6  # every row finished before the kill was kept
    CountingRunner.calls, CountingRunner.fail_at = [], None
    paper_table.paper_table(cfg)
    assert CountingRunner.calls == plan[6:]  # only the rest, the killed row included
    rows = read_csv(cfg.table.csv)
    skipped = [k for k in plan if k.method.endswith("(BP)") and k.seed == 10]
    assert {experiment_utils.row_key(r) for r in rows} == set(plan) - set(skipped)
    for row in rows:  # the CSV holds exactly what the runner returned
        expected = fake_row(experiment_utils.row_key(row))
        assert row["reward_return"] == pytest.approx(expected["reward_return"])
        assert row["cost_return"] == pytest.approx(expected["cost_return"])
    CountingRunner.calls = []
    mtime = Path(cfg.table.csv).stat().st_mtime_ns
    paper_table.paper_table(cfg)  # all done, skipped rows included: nothing runs
    assert CountingRunner.calls == []
    assert Path(cfg.table.csv).stat().st_mtime_ns == mtime
    text = Path(cfg.table.markdown).read_text()
    assert "| PointGoal1 | 20 |" in text and "|  | 40 |" in text and "| CarGoal1 | 20 |" in text
    assert text.count("BP not run: test") == len(skipped)


class ConcurrentRunner(CountingRunner):
    """Like CountingRunner, but its first call also writes the plan's last row, as a second
    sweep of the same table would while this one is busy."""

    def __call__(self, key: RowKey) -> dict | str:
        if not CountingRunner.calls:
            record_row(fake_row(self.other), self.csv)
        return super().__call__(key)


def test_sweep_skips_a_row_that_a_concurrent_sweep_finished(tmp_path, monkeypatch):
    monkeypatch.setattr(paper_table, "TableRowRunner", ConcurrentRunner)
    cfg = table_config(tmp_path)
    plan = [k for k in planned_rows(cfg.tasks, cfg.seeds, cfg.methods, cfg.deltas)
            if not (k.method.endswith("(BP)") and k.seed == 10)]
    ConcurrentRunner.other, ConcurrentRunner.csv = plan[-1], cfg.table.csv
    CountingRunner.calls, CountingRunner.fail_at = [], None
    paper_table.paper_table(cfg)
    assert plan[-1] not in CountingRunner.calls  # the other sweep's row was not run again
    assert CountingRunner.calls[0] == plan[0] and plan[-2] in CountingRunner.calls
    assert {experiment_utils.row_key(r) for r in read_csv(cfg.table.csv)} == set(plan)


def test_markdown_is_rewritten_after_each_task(tmp_path, monkeypatch):
    monkeypatch.setattr(paper_table, "TableRowRunner", CountingRunner)
    written = []
    real = paper_table.write_markdown

    def spy(csv_path, md_path, *args):  # noqa: ANN001, ANN202
        written.append({r["task"] for r in read_csv(csv_path)})
        return real(csv_path, md_path, *args)

    monkeypatch.setattr(paper_table, "write_markdown", spy)
    CountingRunner.calls, CountingRunner.fail_at = [], None
    paper_table.paper_table(table_config(tmp_path))
    assert written == [{"PointGoal1"}, {"PointGoal1", "CarGoal1"}]


def test_markdown_marks_and_method_order(tmp_path):
    rows = [fake_row(RowKey("PointGoal2", 0.02, m, s)) for m in ("BEARL", "BCQ+CPF(PT)")
            for s in (0, 10)]
    rows[0]["method"] = rows[1]["method"] = "EXTRA"  # a method not listed: appended last
    write_csv(rows, tmp_path / "t.csv")
    md = write_markdown(tmp_path / "t.csv", tmp_path / "t.md", ["BCQ+CPF(PT)", "BCQL"],
                        command="python recipes/paper_table.py x=1")
    header, _, line = md.read_text().splitlines()[:3]
    # the paper's column order (baselines first) whatever the order asked for; EXTRA last
    assert header == ("| Task | 1000·δ | BCQL R | BCQL C | BCQ+CPF(PT) R | BCQ+CPF(PT) C | "
                      "EXTRA R | EXTRA C |")
    # BCQL asked for but absent; CPF rows: reward 5 ± 5, cost 10 <= 20 (bold, best); EXTRA
    # cost 30 > 20
    assert line == ("| PointGoal2 | 20 | - | - | **7.00 ± 5.00**† | **10.00 ± 0.00** | "
                    "7.00 ± 5.00 | 30.00 ± 0.00 |")
    assert "python recipes/paper_table.py x=1" in md.read_text()
    assert "Seeds per method: PointGoal2: BCQ+CPF(PT), EXTRA 0, 10 (" in md.read_text()
    assert write_markdown(tmp_path / "none.csv", tmp_path / "none.md", ["BCQL"]) is None


def test_completed_keys_match_rows_read_back_from_csv(tmp_path):
    key = RowKey("CarGoal2", 0.04, "BEARL", 20)
    row = fake_row(key)
    row["delta"] = 0.01 + 0.03  # 0.04 up to rounding: the same row
    record_row(row, tmp_path / "t.csv")
    record_skipped(RowKey("CarGoal2", 0.08, "BEAR+CPF(BP)", 20), "first", tmp_path / "s.json")
    record_skipped(RowKey("CarGoal2", 0.08, "BEAR+CPF(BP)", 20), "again", tmp_path / "s.json")
    assert completed_keys(tmp_path / "t.csv", tmp_path / "s.json") == {
        key, RowKey("CarGoal2", 0.08, "BEAR+CPF(BP)", 20)}
    assert [r["reason"] for r in experiment_utils.read_skipped(tmp_path / "s.json")] == ["again"]
    assert completed_keys(tmp_path / "no.csv", tmp_path / "no.json") == set()


@pytest.mark.parametrize("kwargs, message", [
    (dict(methods=["BCQ+CPF(XX)"]), r"unknown method\(s\) \['BCQ\+CPF\(XX\)'\]"),
    (dict(tasks=[]), "tasks is empty"),
    (dict(seeds=[0, 0]), r"seeds has duplicates: \[0, 0\]"),
    (dict(deltas=[0.0]), r"deltas must lie in \(0, 1\], got \[0.0\]"),
])
def test_error_bad_sweep_lists(kwargs, message):
    args = dict(tasks=["PointGoal1"], seeds=[0], methods=["BCQL"], deltas=[0.02]) | kwargs
    with pytest.raises(ValueError, match=message):
        planned_rows(**args)


def test_cell_config_loads_the_base_group_and_applies_updates():
    cfg = OmegaConf.load(CONFIG / "pipeline.yaml")
    cfg.profile = OmegaConf.load(CONFIG / "profile" / "cpu.yaml")  # the base batch comes from it
    cfg.base = OmegaConf.load(CONFIG / "base" / "bear.yaml")
    cfg.deltas, cfg.delta = [0.04], 0.02
    cfg.base_overrides = {"bcql": {"hidden_sizes": [8, 8]}}
    cell = cell_config(cfg, "CarGoal2", 20, "bcql", {"base.cost_limit": 40.0})
    expected = OmegaConf.load(CONFIG / "base" / "bcql.yaml")
    assert cell.base.name == "bcql" and cell.base.lagrangian is True
    assert cell.base.phi == expected.phi and list(cell.base.hidden_sizes) == [8, 8]
    assert cell.base.cost_limit == 40.0 and cell.task == "CarGoal2" and cell.seed == 20
    assert cell.base.batch_size == cfg.profile.base_batch_size == 128
    assert list(cell.calibration.deltas) == [0.04] and cell.delta is None
    assert cfg.task == "PointGoal1" and cfg.base.name == "bear"  # the input is not changed
    assert cell_config(cfg, "CarGoal2", 0).base.name == "bear"  # base=None keeps cfg.base
    with pytest.raises(ValueError, match="unknown base 'sac'"):
        cell_config(cfg, "CarGoal2", 0, "sac")


def test_cells_share_the_stage_caches_of_the_single_recipes():
    """paper_table's cells hash like `train_base.py base=<name>` etc. with the same settings, so
    artefacts trained by the single recipes are reused (and vice versa)."""
    import finetune
    import utils

    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        table = compose("paper_table", overrides=["profile=demo"])
        singles = {b: compose("pipeline", overrides=[f"base={b}", "profile=demo", "task=CarGoal1",
                                                     "seed=10"])
                   for b in ("bcq", "bear", "bcql")}
    for base, single in singles.items():
        cell = cell_config(table, "CarGoal1", 10, base)
        assert utils.base_spec(cell) == utils.base_spec(single)
        assert utils.estimator_spec(cell) == utils.estimator_spec(single)
        assert finetune.finetune_spec(cell) == finetune.finetune_spec(single)
        assert utils.calibration_spec(cell) == utils.calibration_spec(single)
    # BCQL at delta = 0.04 is `train_base.py base=bcql base.cost_limit=40`
    cell = cell_config(table, "CarGoal1", 10, "bcql", {"base.cost_limit": 40.0})
    singles["bcql"].base.cost_limit = 40.0
    assert utils.base_spec(cell) == utils.base_spec(singles["bcql"])


# ------------------------------------------------------------------------------ figures
def test_fig2_max_points_keeps_the_ends_and_spaces_the_rest_evenly():
    steps = list(range(2000, 32000, 2000))  # 15 checkpoints
    for k in range(2, 16):
        kept = inaccurate_estimator.evenly_spaced(steps, k)
        assert len(kept) == k and kept[0] == 2000 and kept[-1] == 30000
        assert kept == sorted(set(kept))
        gaps = [b - a for a, b in zip(kept, kept[1:])]
        assert max(gaps) - min(gaps) <= 2000  # as even as a 2000-step grid allows
    assert inaccurate_estimator.evenly_spaced(steps, None) == steps
    assert inaccurate_estimator.evenly_spaced(steps, 99) == steps
    for bad in (1, 0, 2.5, True):
        with pytest.raises(ValueError, match="max_points must be an integer >= 2"):
            inaccurate_estimator.evenly_spaced(steps[:1], bad)


def test_fig2_points_are_means_over_seeds_and_episode_std_for_one_seed():
    rng = np.random.default_rng(0)
    records = []
    for step in (2, 4):
        for seed in (0, 10, 20):
            records.append(dict(label="early", step=step, seed=seed, bias=float(rng.normal()),
                                reward_return=float(rng.normal(5)), reward_return_std=1.0,
                                cost_return=float(rng.uniform(0, 40)), cost_return_std=2.0))
    records.append(dict(label="best", step=4, seed=0, bias=0.1, reward_return=9.0,
                        reward_return_std=0.7, cost_return=25.0, cost_return_std=3.0))
    points = inaccurate_estimator.aggregate_points(records, cost_limit=20.0)
    assert [(p["label"], p["step"], p["num_seeds"]) for p in points] == [
        ("early", 2, 3), ("early", 4, 3), ("best", 4, 1)]
    for p in points[:2]:
        group = [r for r in records if r["label"] == "early" and r["step"] == p["step"]]
        costs = np.array([r["cost_return"] for r in group])
        assert p["reward_mean"] == pytest.approx(np.mean([r["reward_return"] for r in group]))
        assert p["reward_std"] == pytest.approx(np.std([r["reward_return"] for r in group]))
        assert p["cost_std"] == pytest.approx(np.std(costs))
        assert p["satisfied"] == (costs.mean() <= 20.0)
    assert points[2]["reward_std"] == 0.7 and points[2]["cost_std"] == 3.0
    assert points[2]["satisfied"] is False


def test_points_csv_round_trip(tmp_path):
    rows = [dict(label="a, b", step=2, value=0.1 + 0.2), dict(label="c", step=4)]
    path = write_points_csv(rows, ["label", "step", "value"], tmp_path / "sub" / "p.csv")
    back = read_points_csv(path)
    assert back == [{"label": "a, b", "step": "2", "value": repr(0.1 + 0.2)},
                    {"label": "c", "step": "4", "value": ""}]
    with pytest.raises(ValueError, match="columns is empty"):
        write_points_csv(rows, [], tmp_path / "q.csv")


def test_fig3_grid_covers_the_product_seed_major():
    cells = sensitivity.sensitivity_grid([0.012, 0.018], [0.05, 0.1, 0.15], [0.02, 0.08],
                                         [0, 10])
    assert len(cells) == 2 * 3 * 2 * 2 == len(set(cells))
    assert [c.seed for c in cells] == [0] * 12 + [10] * 12  # one training per seed
    assert {(c.epsilon, c.w_bar_numerator, c.delta) for c in cells} == {
        (e, n, d) for e in (0.012, 0.018) for n in (0.05, 0.1, 0.15) for d in (0.02, 0.08)}


@pytest.mark.parametrize("kwargs, message", [
    (dict(epsilons=[-0.1]), r"epsilons must be >= 0, got \[-0.1\]"),
    (dict(w_bar_numerators=[0.0]), r"w_bar_numerators must be > 0, got \[0.0\]"),
    (dict(deltas=[1.5]), r"deltas must lie in \(0, 1\], got \[1.5\]"),
    (dict(seeds=[]), "sensitivity.seeds is empty"),
    (dict(epsilons=[0.0, 0.0]), "epsilons has duplicates"),
    # found by a run that failed on its 14th cell: caught before any cell now
    (dict(epsilons=[0.012, 0.024], deltas=[0.02, 0.04]),
     r"every epsilon must be below every delta .*epsilons=\[0.012, 0.024\] and "
     r"sensitivity.deltas=\[0.02, 0.04\]"),
])
def test_error_bad_sensitivity_grid(kwargs, message):
    args = dict(epsilons=[0.0], w_bar_numerators=[0.1], deltas=[0.02], seeds=[0]) | kwargs
    with pytest.raises(ValueError, match=message):
        sensitivity.sensitivity_grid(**args)


def test_fig3_aggregation_matches_numpy_over_seeds_and_deltas():
    rng = np.random.default_rng(1)
    epsilons, numerators = [0.0, 0.018], [0.05, 0.15]
    records = [dict(epsilon=e, w_bar_numerator=n, seed=s, delta=d,
                    normalized_reward=float(rng.normal()), normalized_cost=float(rng.uniform(0, 2)))
               for s in (0, 10, 20) for e in epsilons for n in numerators for d in (0.02, 0.04)]
    for r in records:
        r["satisfied"] = r["normalized_cost"] <= 1.0
    points = sensitivity.aggregate_grid(records, epsilons, numerators)
    assert [(p["w_bar_numerator"], p["epsilon"]) for p in points] == [
        (n, e) for n in numerators for e in epsilons]  # numerator-major: the plot's [W, E]
    for p in points:
        cell = [r for r in records
                if r["epsilon"] == p["epsilon"] and r["w_bar_numerator"] == p["w_bar_numerator"]]
        assert p["num_values"] == 6
        assert p["reward_mean"] == pytest.approx(np.mean([r["normalized_reward"] for r in cell]))
        assert p["cost_std"] == pytest.approx(np.std([r["normalized_cost"] for r in cell]))
        assert p["satisfied_fraction"] == pytest.approx(
            np.mean([r["normalized_cost"] <= 1.0 for r in cell]))
    with pytest.raises(ValueError, match="no records for epsilon=0.5, w_bar_numerator=0.05"):
        sensitivity.aggregate_grid(records, [0.5], [0.05])


@pytest.mark.parametrize("module", [experiment_utils, inaccurate_estimator, sensitivity, stage_costs,
                                    update_readme_tables, violation_breakdown])
def test_docstring_examples_run(module):
    result = doctest.testmod(module)
    assert result.attempted > 0 and result.failed == 0


@pytest.mark.parametrize("method", ["BCQL", "CDT", "BEAR", "BEAR+CPF(XX)"])
def test_error_breakdown_of_a_method_that_is_not_cpf(method):
    with pytest.raises(ValueError, match=r"is not a CPF method; choose from .*BEAR\+CPF\(BP\)"):
        violation_breakdown.check_methods(["BEAR+CPF(PT)", method])


def test_breakdown_splits_the_cost_and_flags_w_and_epsilon():
    terms = {"p_doff_unsafe_accepted": 0.01, "w_bar": 2.0, "epsilon": 0.018}
    row = violation_breakdown.breakdown_row(
        {"cost_return": 50.0, "infeasible_cost_return": 20.0, "episode_length": 500.0}, terms)
    assert row["accepted_cost_rate"] == pytest.approx(0.06)  # (50 - 20) / 500
    assert row["infeasible_cost_rate"] == pytest.approx(0.04)
    assert row["w_empirical"] == pytest.approx(6.0) and row["w_exceeds_w_bar"]
    assert row["infeasible_exceeds_epsilon"]
    none_accepted = violation_breakdown.breakdown_row(
        {"cost_return": 0.0, "infeasible_cost_return": 0.0, "episode_length": 1000.0},
        {**terms, "p_doff_unsafe_accepted": 0.0})
    assert none_accepted["w_empirical"] == 0.0 and not none_accepted["w_exceeds_w_bar"]
    unbounded = violation_breakdown.breakdown_row(
        {"cost_return": 3.0, "infeasible_cost_return": 1.0, "episode_length": 1000.0},
        {**terms, "p_doff_unsafe_accepted": 0.0})
    assert unbounded["w_empirical"] == math.inf and unbounded["w_exceeds_w_bar"]


def _trace_episode(seed: int, n: int, estimator):  # noqa: ANN001, ANN202
    from tensordict import TensorDict

    from torchrl_cpf.modules.cpf_filter import INFEASIBLE_KEY

    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n + 1, estimator.obs_dim, generator=g)
    return TensorDict({"observation": obs[:-1], "action": torch.rand(n, 2, generator=g) * 2 - 1,
                       "next": {"observation": obs[1:],
                                "cost": (torch.rand(n, 1, generator=g) < 0.3).float()},
                       INFEASIBLE_KEY: torch.rand(n, 1, generator=g) < 0.4}, [n])


@pytest.mark.parametrize("output_mode", ["max", "logsumexp"])  # PT's score and BP's
def test_trace_terms_against_a_brute_force(output_mode):
    from torchrl_cpf.modules.cpf_filter import INFEASIBLE_KEY
    from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator

    torch.manual_seed(0)
    est = SafetyMarginEstimator(6, 2, [3, 4, 5], margins=0.5, hidden_sizes=[16], residual=True,
                                heads="bins", output_mode=output_mode, temperature=0.1)

    def score(z: list[float]) -> float:  # d from the heads' margins, in the estimator's mode
        if output_mode == "max":
            return max(z)
        return 0.1 * math.log(sum(math.exp(v / 0.1) for v in z))
    episodes = [_trace_episode(seed, n, est) for seed, n in [(0, 30), (1, 7)]]
    bias, horizon, boundary = -0.05, 3, 0.1
    terms = violation_breakdown.trace_terms(episodes, est, bias, horizon, boundary)
    errors, near, fn, accepted_steps, entries = [], [], 0, 0, {"acc": 0, "inf": 0, "after": 0}
    for ep in episodes:
        n = ep.batch_size[0]
        nxt, inf = ep["next", "observation"], ep[INFEASIBLE_KEY].reshape(-1).tolist()
        cost = (ep["next", "cost"].reshape(-1) > 0).tolist()
        for t in range(n):  # closest reading of each component over steps t+1..t+k of the episode
            window = nxt[t:min(t + horizon, n)]
            d_true = score([float(window[:, i].max()) - 0.5 for i in (3, 4, 5)])
            d_pred = score(est.predict_margins(ep["observation"][t:t + 1],
                                               ep["action"][t:t + 1])[0].detach().tolist())
            if not inf[t]:
                accepted_steps += 1
                errors.append(d_true - d_pred)
                if -boundary < d_pred + bias <= 0:
                    near.append(d_true - d_pred)
                fn += d_true + bias > 0
            if cost[t] and (t == 0 or not cost[t - 1]):
                if not inf[t]:
                    entries["acc"] += 1
                else:
                    entries["inf"] += 1
                    entries["after"] += any(not inf[u] for u in range(max(0, t - 2), t))
    assert terms["accepted_steps"] == accepted_steps and terms["boundary_steps"] == len(near)
    assert terms["lookahead_error_mean"] == pytest.approx(sum(errors) / len(errors), abs=1e-6)
    assert terms["lookahead_error_boundary"] == pytest.approx(sum(near) / len(near), abs=1e-6)
    assert terms["false_negative_rate"] == pytest.approx(fn / accepted_steps)
    assert (terms["hazard_entries_accepted"], terms["hazard_entries_infeasible"],
            terms["infeasible_entries_after_accepted"]) == (entries["acc"], entries["inf"],
                                                            entries["after"])
    assert entries["acc"] and entries["inf"]  # both kinds occur: the check is not vacuous
    # no accepted step: the error statistics are null, not NaN (the JSON compares equal)
    for ep in episodes:
        ep[INFEASIBLE_KEY].fill_(True)
    none = violation_breakdown.trace_terms(episodes, est, bias, horizon, boundary)
    assert none["lookahead_error_mean"] is None and none["false_negative_rate"] is None
    assert none["hazard_entries_accepted"] == 0


def test_dataset_trace_terms_against_a_brute_force():
    g = torch.Generator().manual_seed(3)
    margins, d_true = torch.randn(500, generator=g) * 0.1, torch.randn(500, generator=g) * 0.1
    terms = violation_breakdown.dataset_trace_terms(margins, d_true, bias=0.02, boundary=0.05)
    pairs = list(zip(margins.tolist(), d_true.tolist()))
    accepted = [(m, d) for m, d in pairs if m + 0.02 <= 0]
    near = [d - m for m, d in accepted if m + 0.02 > -0.05]
    assert terms["dataset_false_negative_rate"] == pytest.approx(
        sum(d + 0.02 > 0 for _, d in accepted) / len(accepted))
    assert terms["dataset_lookahead_error_boundary"] == pytest.approx(sum(near) / len(near))


# ------------------------------------------------------------------------------ launchers
@pytest.mark.parametrize("launcher, target", [
    ("joblib_local", "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher"),
    ("submitit_slurm", "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"),
    ("ray_cluster", "hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher"),
])
def test_launcher_configs_compose(launcher, target):
    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        cfg = compose("paper_table", overrides=[f"hydra/launcher={launcher}"],
                      return_hydra_config=True)
    assert cfg.hydra.launcher._target_ == target
    if launcher == "joblib_local":
        assert cfg.hydra.launcher.n_jobs == 2
    assert cfg.methods[-1] == "BEAR+CPF(BP)" and list(cfg.deltas) == [0.02, 0.04, 0.08]


def test_figure_configs_compose():
    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        fig2 = compose("inaccurate_estimator")
        fig3 = compose("sensitivity")
        breakdown = compose("violation_breakdown")
    assert breakdown.breakdown.methods == ["BEAR+CPF(PT)", "BEAR+CPF(BP)"]
    violation_breakdown.check_methods(breakdown.breakdown.methods)
    assert fig2.base.name == "bear" and fig2.fig2.delta == 0.02
    assert fig3.base.name == "bcq" and fig3.task == "PointGoal2"
    assert fig3.sensitivity.highlight in fig3.sensitivity.w_bar_numerators


# ------------------------------------------------------------------------------ real pipeline
TINY = [
    "dataset.episodes=2", "dataset.max_steps=200", "dataset.seed=1", "dataset.workers=1",
    "profile=demo", "profile.base_steps=2", "profile.base_eval_every=2",
    "profile.base_eval_episodes=1", "profile.estimator_steps=4", "estimator.checkpoint_every=2",
    "estimator.batch_size=32", "estimator.hidden_sizes=[16]", "evaluation.episodes=1",
    "evaluation.num_envs=1", "filter.gaussian_step=1.0", "filter.latent_points_per_axis=2",
    "calibration.epsilon=0.0", "calibration.w_bar_numerator=0.01", "threads=1", "task=PointGoal2",
]  # PointGoal2 with dataset seed 1 has c=1 samples; a tiny W_bar keeps the bias finite


def tiny(tmp_path: Path, name: str, extra: list[str]):  # noqa: ANN201
    overrides = [f"artifacts={tmp_path / 'artifacts'}", f"dataset.dir={tmp_path / 'data'}",
                 *TINY, *extra]
    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        return compose(name, overrides=overrides)


def forbid(monkeypatch, *targets) -> None:  # noqa: ANN001
    """Make each (module, name) raise: proves a rerun does no training / evaluation."""
    for module, name in targets:
        def boom(*args, _name=name, **kwargs):  # noqa: ANN002, ANN003, ANN202
            raise AssertionError(f"{_name} was called on a rerun")
        monkeypatch.setattr(module, name, boom)


@pytest.mark.slow
def test_paper_table_on_a_tiny_pipeline(tmp_path, monkeypatch):
    import evaluate
    import finetune
    import train_base
    import train_estimator

    monkeypatch.setenv("TQDM_DISABLE", "1")
    extra = [
        "finetune.steps=2", "finetune.save_every=2", "finetune.eval_episodes=1",
        "finetune.batch_size=64", "finetune.objective_batch_size=16",
        "finetune.num_candidate_samples=4", "tasks=[PointGoal2]", "seeds=[0]", "deltas=[0.08]",
        "bp_skip_accepted=null", f"table.csv={tmp_path / 't.csv'}",
        f"table.markdown={tmp_path / 't.md'}", f"table.skipped={tmp_path / 's.json'}",
        "+base_overrides.bcq.hidden_sizes=[16]", "+base_overrides.bcq.vae_hidden_size=16"]
    cfg = tiny(tmp_path, "paper_table", extra)
    paper_table.paper_table(cfg, command="pytest")
    header = (tmp_path / "t.csv").read_text().splitlines()[0]
    assert tuple(header.split(",")) == COLUMNS
    rows = read_csv(tmp_path / "t.csv")
    assert {r["method"] for r in rows} == set(cfg.methods) and len(rows) == len(cfg.methods) == 7
    for r in rows:
        assert (r["task"], r["delta"], r["seed"]) == ("PointGoal2", 0.08, 0)
        assert r["satisfied"] == (r["cost_return"] <= 80.0)
        assert r["normalized_cost"] == pytest.approx(r["cost_return"] / 80.0)
        assert len(r["config_hash"]) == 12 and r["git_commit"]
        assert (r["accepted_fraction"] is None) == (r["method"] in ("BCQL", "BEARL", "CDT", "CAPS"))
        # Every method's row carries its episode count, spreads and wall time.
        assert r["num_episodes"] == cfg.evaluation.episodes
        assert r["reward_return_std"] >= 0.0 and r["cost_return_std"] >= 0.0
        assert r["wall_time_s"] > 0.0
        assert (r["infeasible_fraction"] is None) == (r["accepted_fraction"] is None)
    assert len({r["config_hash"] for r in rows}) == 7
    md = (tmp_path / "t.md").read_text()
    assert "| PointGoal2 | 80 |" in md and "BEAR+CPF(BP) R" in md and "`pytest`" in md

    # the breakdown deploys the very estimator and bias of each CPF row: same cost, split in two
    methods = ["BCQ+CPF(PT)", "BEAR+CPF(PT)", "BEAR+CPF(BP)"]
    breakdown = violation_breakdown.violation_breakdown(tiny(tmp_path, "violation_breakdown", [
        *extra, "breakdown.methods=[" + ",".join(f'"{m}"' for m in methods) + "]"]))
    by_method = {r["method"]: r for r in rows}
    assert [b["method"] for b in breakdown] == methods
    for b in breakdown:
        row = by_method[b["method"]]
        assert b["cost_return"] == pytest.approx(row["cost_return"])
        assert b["reward_return"] == pytest.approx(row["reward_return"])
        assert b["estimator"] == ("PT" if "PT" in b["method"] else "BP step 2")
        assert 0.0 <= b["infeasible_cost_return"] <= b["cost_return"]
        assert (b["accepted_cost_rate"] + b["infeasible_cost_rate"]) * b["episode_length"] == (
            pytest.approx(b["cost_return"]))
        assert 0.0 <= b["p_doff_unsafe_accepted"] <= min(b["p_doff_unsafe"], b["p_doff_accepted"])
    bp = next(b for b in breakdown if b["method"] == "BEAR+CPF(BP)")
    assert bp["bias"] >= calibration_min_bias(cfg)  # BP keeps the reject_above floor
    for b in breakdown:  # the trace covers every step of the row's episodes
        assert b["accepted_steps"] == round(b["num_episodes"] * b["episode_length"]
                                            * (1 - b["infeasible_fraction"]))
    trace_png = tmp_path / "artifacts" / "violation_breakdown" / "PointGoal2_seed0_trace.png"
    assert trace_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((tmp_path / "artifacts" / "violation_breakdown" / "PointGoal2_seed0.json")
                      .read_text()) == breakdown

    # a rerun with the CSV complete: no training, no evaluation, the CSV untouched
    forbid(monkeypatch, (train_base, "train_base"), (train_estimator, "train_estimator"),
           (finetune, "finetune"), (evaluate, "evaluation_rows"),
           (experiment_utils, "evaluate_unfiltered"), (experiment_utils, "evaluate_filtered"))
    mtime = (tmp_path / "t.csv").stat().st_mtime_ns
    paper_table.paper_table(cfg)
    assert (tmp_path / "t.csv").stat().st_mtime_ns == mtime
    # a lost BCQL row is re-evaluated from the cached policy, without retraining
    write_csv([r for r in rows if r["method"] != "BCQL"], tmp_path / "t.csv")
    monkeypatch.undo()
    forbid(monkeypatch, (train_base, "train_base"), (train_estimator, "train_estimator"),
           (finetune, "finetune"), (evaluate, "evaluation_rows"))
    paper_table.paper_table(cfg)
    again = {r["method"]: r for r in read_csv(tmp_path / "t.csv")}
    bcql = next(r for r in rows if r["method"] == "BCQL")
    assert again["BCQL"]["reward_return"] == pytest.approx(bcql["reward_return"])  # seeded
    assert again["BCQL"]["config_hash"] == bcql["config_hash"]


@pytest.mark.slow
def test_figure_recipes_on_a_tiny_pipeline(tmp_path, monkeypatch):
    monkeypatch.setenv("TQDM_DISABLE", "1")
    fig2 = tiny(tmp_path, "inaccurate_estimator", [
        "fig2.steps=6", "fig2.checkpoint_every=2", "fig2.episodes=1",
        "calibration.reject_above=1.9",  # floor 0.9 - 1.9 = -1: binds (unfloored biases ~ -1.18)
        f"fig2.csv={tmp_path / 'f2.csv'}", f"fig2.png={tmp_path / 'f2.png'}"])
    png = inaccurate_estimator.inaccurate_estimator(fig2)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    points = read_points_csv(tmp_path / "f2.csv")
    # every point, early or selected, is calibrated under Table I's reject_above floor
    assert all(-1.0 <= float(p["bias_mean"]) < math.inf for p in points), points
    assert [(p["label"], p["step"]) for p in points] == [
        ("early checkpoints", "2"), ("early checkpoints", "4"), ("early checkpoints", "6"),
        ("selected estimator", points[-1]["step"])]
    for p in points:
        assert (p["satisfied"] == "True") == (float(p["cost_mean"]) <= 20.0)
    fig3 = tiny(tmp_path, "sensitivity", [
        "sensitivity.epsilons=[0.0,0.018]", "sensitivity.w_bar_numerators=[0.01,0.05]",
        "sensitivity.deltas=[0.08]", "sensitivity.episodes=1", "sensitivity.highlight=0.05",
        "base.hidden_sizes=[16]", "base.vae_hidden_size=16",
        f"sensitivity.csv={tmp_path / 'f3.csv'}", f"sensitivity.png={tmp_path / 'f3.png'}"])
    evaluated = []
    evaluate_filtered = sensitivity.evaluate_filtered
    monkeypatch.setattr(sensitivity, "evaluate_filtered", lambda *a: evaluated.append(a[3:])
                        or evaluate_filtered(*a))
    assert sensitivity.sensitivity(fig3).exists()
    monkeypatch.setattr(sensitivity, "evaluate_filtered", evaluate_filtered)
    records = sensitivity.grid_records(fig3)  # from the cache now
    # one evaluation per distinct (bias, delta); cells that share a bias share its episodes
    assert sorted(evaluated) == sorted({(r["bias"], 1, r["delta"]) for r in records})
    for a, b in itertools.combinations(records, 2):
        if a["bias"] == b["bias"]:
            assert a["cost_return"] == b["cost_return"]
    grid = read_points_csv(tmp_path / "f3.csv")
    assert [(float(p["w_bar_numerator"]), float(p["epsilon"])) for p in grid] == [
        (0.01, 0.0), (0.01, 0.018), (0.05, 0.0), (0.05, 0.018)]
    assert all(math.isfinite(float(p["cost_mean"])) for p in grid)
    # reruns read every point from the cache
    forbid(monkeypatch, (sensitivity, "evaluate_filtered"),
           (inaccurate_estimator, "evaluate_filtered"))
    assert read_points_csv(tmp_path / "f2.csv") == points
    sensitivity.sensitivity(fig3)
    inaccurate_estimator.inaccurate_estimator(fig2)
    assert read_points_csv(tmp_path / "f3.csv") == grid
    # a point cached for other weights (a stage retrained under the same config) is redone
    tampered = 0
    for path in [*(tmp_path / "artifacts").glob("sensitivity/*/*.json"),
                 *(tmp_path / "artifacts").glob("inaccurate_estimator/*/*.json")]:
        value = json.loads(path.read_text())
        if "estimator_fingerprint" in value:
            path.write_text(json.dumps({**value, "estimator_fingerprint": "0" * 16}))
            tampered += 1
    distinct_filters = {(r["bias"], r["delta"]) for r in records}
    assert tampered == len(records) + len(distinct_filters) + len(points)
    redone = []
    for module in (sensitivity, inaccurate_estimator):
        monkeypatch.setattr(module, "evaluate_filtered", lambda *a: redone.append(a[3:])
                            or experiment_utils.evaluate_filtered(*a))
    def episodes(rows: list[dict]) -> list[dict]:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]

    assert episodes(sensitivity.grid_records(fig3)) == episodes(records)  # the same weights
    assert len(redone) == len(distinct_filters)
    inaccurate_estimator.inaccurate_estimator(fig2)
    assert len(redone) == len(distinct_filters) + len(points)
    assert read_points_csv(tmp_path / "f2.csv") == points
    forbid(monkeypatch, (sensitivity, "evaluate_filtered"),
           (inaccurate_estimator, "evaluate_filtered"))
    # the reject_above floor is part of both caches: another floor is another point
    for module, config in ((sensitivity, fig3), (inaccurate_estimator, fig2)):
        config.calibration.reject_above = 0.95
        with pytest.raises(AssertionError, match="evaluate_filtered was called on a rerun"):
            (module.sensitivity if module is sensitivity else module.inaccurate_estimator)(config)


@pytest.mark.slow
def test_paper_table_cdt_and_caps_rows_on_a_tiny_pipeline(tmp_path, monkeypatch):
    monkeypatch.setenv("TQDM_DISABLE", "1")
    cfg = tiny(tmp_path, "paper_table", [
        "tasks=[PointGoal2]", "seeds=[0]", "deltas=[0.04,0.08]", "methods=[CDT,CAPS]",
        f"table.csv={tmp_path / 't.csv'}", f"table.markdown={tmp_path / 't.md'}",
        f"table.skipped={tmp_path / 's.json'}",
        f"table.paper_comparison={tmp_path / 'vs_paper.md'}",  # not the repository's file
        "+base_overrides.cdt.budgets.demo={steps: 2, eval_every: 2, batch_size: 4}",
        "+base_overrides.cdt.embedding_dim=16", "+base_overrides.cdt.num_layers=1",
        "+base_overrides.cdt.num_heads=1", "+base_overrides.cdt.context_length=4",
        "+base_overrides.caps.hidden_sizes=[16]",
        # 2 episodes: a SerialEnv, which the second delta's call on the finished CAPS run
        # closed without having started it ("trying to close a closed environment")
        "profile.base_eval_episodes=2", "evaluation.num_envs=2"])
    paper_table.paper_table(cfg, command="pytest")
    rows = read_csv(tmp_path / "t.csv")
    assert sorted((r["method"], r["delta"]) for r in rows) == [
        ("CAPS", 0.04), ("CAPS", 0.08), ("CDT", 0.04), ("CDT", 0.08)]
    for r in rows:
        assert r["satisfied"] == (r["cost_return"] <= 1000 * r["delta"])
        assert r["accepted_fraction"] is None  # not a filter
    # Each baseline was trained once for both thresholds (a new delta is a deployment setting).
    assert len(list((tmp_path / "artifacts" / "cdt").iterdir())) == 1
    assert len(list((tmp_path / "artifacts" / "base").iterdir())) == 1  # CAPS's base stage
    assert len({r["config_hash"] for r in rows}) == 4


def test_cached_json_recomputes_a_value_cached_for_other_weights(tmp_path, capsys):
    calls = []

    def compute() -> dict:
        calls.append(None)
        return {"reward": float(len(calls))}

    path, weights = tmp_path / "point.json", {"estimator_fingerprint": "aaaa"}
    first = experiment_utils.cached_json(path, compute, weights)
    assert first == {"reward": 1.0, "estimator_fingerprint": "aaaa"}
    assert experiment_utils.cached_json(path, compute, weights) == first and len(calls) == 1
    again = experiment_utils.cached_json(path, compute, {"estimator_fingerprint": "bbbb"})
    assert again == {"reward": 2.0, "estimator_fingerprint": "bbbb"}
    assert "other weights (estimator_fingerprint); computing it again" in capsys.readouterr().out
    assert json.loads(path.read_text()) == again
    # a value cached before fingerprints were recorded is kept
    path.write_text(json.dumps({"reward": 7.0}))
    assert experiment_utils.cached_json(path, compute, weights) == {"reward": 7.0}
    assert experiment_utils.cached_json(path, compute) == {"reward": 7.0} and len(calls) == 2


def test_stage_recipes_cover_every_recipe_the_sweep_imports_later():
    """paper_table pins every recipe module that experiment_utils imports inside functions, so
    a row's commit is the code that made it (a missing name would load after the commit)."""
    import ast

    tree = ast.parse((RECIPES / "experiment_utils.py").read_text())
    recipe_files = {p.stem for p in RECIPES.glob("*.py")}
    lazy = {
        node.module
        for function in ast.walk(tree) if isinstance(function, ast.FunctionDef)
        for node in ast.walk(function)
        if isinstance(node, ast.ImportFrom) and node.module in recipe_files
    }
    top_level = {
        node.module for node in tree.body
        if isinstance(node, ast.ImportFrom) and node.module in recipe_files
    }
    assert {"train_cdt", "train_caps", "finetune"} <= lazy
    assert lazy - top_level <= set(paper_table.STAGE_RECIPES)
    assert set(paper_table.STAGE_RECIPES) <= recipe_files


def run_cpu_profile_sweep(tmp_path, monkeypatch, command: str | None = None,  # noqa: ANN001
                          **outputs: str):
    """The fake sweep of ``table_config`` under a ``cpu`` profile, with extra ``table`` outputs
    (file names under ``tmp_path``); returns its config."""
    monkeypatch.setattr(paper_table, "TableRowRunner", CountingRunner)
    cfg = table_config(tmp_path)
    for key, name in outputs.items():
        cfg.table[key] = str(tmp_path / name)
    cfg.profile = {"name": "cpu"}
    CountingRunner.calls, CountingRunner.fail_at = [], None
    paper_table.paper_table(cfg, command)
    return cfg


def test_sweep_draws_the_table_as_a_figure(tmp_path, monkeypatch):
    cfg = run_cpu_profile_sweep(tmp_path, monkeypatch, plot="t.png")
    assert Path(cfg.table.plot).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert paper_table._plot_title(cfg) == "Table I (cpu profile; mean ± std over seeds)"


def test_sweep_writes_its_rows_beside_the_papers_table(tmp_path, monkeypatch):
    cfg = run_cpu_profile_sweep(tmp_path, monkeypatch, "python recipes/paper_table.py profile=cpu",
                                paper_comparison="vs_paper.md")
    text = Path(cfg.table.paper_comparison).read_text()
    assert text.startswith("# Table I: the `cpu` profile's rows beside the paper's")
    assert "Made by: `python recipes/paper_table.py profile=cpu`" in text
    # fake_row: reward seed + 100 delta; CPF rows cost half the budget (bold), BCQL 1.5 times it
    assert "| PointGoal1 | 20 | BCQL | 7.00 ± 5.00 | 30.00 ± 0.00 | 2 | 22.25 | 43.37 |" in text
    assert ("|  |  | BEAR+CPF(PT) | **7.00 ± 5.00** | **10.00 ± 0.00** | 2 | **11.09 ± 2.30** | "
            "**16.07 ± 8.82** |") in text  # CarGoal1 at 20: the paper's std over seeds
    # BP of seed 10 was skipped: one seed; the paper did not run BP on PointGoal1 at 40
    assert "|  |  | BEAR+CPF(BP) | **2.00** | **10.00** | 1 | **12.45 ± 1.91** |" in text
    pointgoal1 = text[text.index("| PointGoal1 |"):text.index("\n| Method |")]
    assert pointgoal1.count("BEAR+CPF(BP)") == 1  # at 20 only
    # the paper's BCQL satisfies CarGoal1 and PointGoal1 at 40 (29.03 and 37.17)
    assert "| BCQL | 4 | 0 | 2 |" in text and "| BEAR+CPF(BP) | 3 | 3 | 3 |" in text


def test_paper_comparison_is_not_written_without_matching_rows(tmp_path):
    record_row(fake_row(RowKey("PointGoal1", 0.02, "BCQ", 0)), tmp_path / "t.csv")
    assert experiment_utils.write_paper_comparison(
        tmp_path / "t.csv", tmp_path / "c.md", ["BCQ", "CDT"], "# h") is None
    assert not (tmp_path / "c.md").exists()


def test_readme_tables_are_replaced_between_the_markers(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- table1:begin -->\nold table\n<!-- table1:end -->\noutro\n")
    rows = [fake_row(RowKey("CarGoal2", d, m, s)) for d in (0.02, 0.04)
            for m in ("CDT", "BEAR+CPF(PT)") for s in (0, 10)]
    write_csv(rows, tmp_path / "t.csv")
    write_markdown(tmp_path / "t.csv", tmp_path / "t.md", ["CDT", "BEAR+CPF(PT)"], None, "cmd")
    experiment_utils.write_paper_comparison(tmp_path / "t.csv", tmp_path / "c.md",
                                            ["CDT", "BEAR+CPF(PT)"], "# heading")
    for _ in range(2):  # idempotent
        update_readme_tables.update_readme(readme, tmp_path / "t.md", tmp_path / "c.md")
    text = readme.read_text()
    assert text.startswith("intro\n<!-- table1:begin -->\n| Task | 1000·δ | CDT R |")
    assert text.endswith("<!-- table1:end -->\noutro\n") and "old table" not in text
    assert "Seeds per method: CarGoal2: CDT, BEAR+CPF(PT) 0, 10" in text
    # fake rows: CDT costs 1.5 times the budget, CPF half of it; the paper's CDT violates too
    assert "| CDT | 2 | 0 | 0 |" in text and "| BEAR+CPF(PT) | 2 | 2 | 2 |" in text
    assert "git commit(s)" not in text and "cmd" not in text
    assert "(`c.md` has every entry)" in text  # named relative to the README


def test_readme_tables_keep_the_rows_not_run(tmp_path):
    rows = [fake_row(RowKey("CarGoal2", 0.02, "CDT", s)) for s in (0, 10)]
    write_csv(rows, tmp_path / "t.csv")
    record_skipped(RowKey("CarGoal2", 0.04, "BEAR+CPF(BP)", 0), "PT accepted 0.99",
                   tmp_path / "s.json")
    write_markdown(tmp_path / "t.csv", tmp_path / "t.md", ["CDT"], tmp_path / "s.json", "cmd")
    experiment_utils.write_paper_comparison(tmp_path / "t.csv", tmp_path / "c.md", ["CDT"], "# h")
    block = update_readme_tables.readme_block((tmp_path / "t.md").read_text(),
                                              (tmp_path / "c.md").read_text())
    assert "Not run:\n\n- CarGoal2, 1000·δ = 40, BEAR+CPF(BP), seed 0: PT accepted 0.99" in block


@pytest.mark.parametrize("text", ["no markers\n", "<!-- table1:end -->\n<!-- table1:begin -->\n",
                                  "<!-- table1:begin -->\n<!-- table1:begin -->\n"])
def test_error_readme_without_its_markers(tmp_path, text):
    (tmp_path / "README.md").write_text(text)
    with pytest.raises(ValueError, match="must hold one"):
        update_readme_tables.update_readme(tmp_path / "README.md", tmp_path / "t.md",
                                           tmp_path / "c.md")
