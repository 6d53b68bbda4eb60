"""Where a filtered policy's cost comes from, against what its calibration assumed.

    python recipes/violation_breakdown.py profile=cpu 'tasks=[PointGoal1]' 'seeds=[0]' 'deltas=[0.08]'

Eq. (4) of the paper splits the deployed policy's violation probability into
``P_pi[c=1, c_hat=0]`` (an accepted candidate was unsafe) and ``P_pi[c=1, c_hat=1]`` (no
candidate was predicted safe, the default or retreat action was taken and was unsafe).
Calibration bounds the first by ``W_bar * P_Doff[c=1, c_hat=0]`` (plus its xi-ball and
posterior slack) under the assumption ``W <= W_bar``, and assumes the second is at most
``epsilon``. This recipe evaluates each CPF method of a (task, seed, delta) cell with the very
artefacts its Table I row used (the PT estimator and its certificate, or the selected BP
checkpoint and its hard-count bias), and reports per step:

* ``accepted_cost_rate``: cost per step paid after accepted candidates, and
  ``infeasible_cost_rate``: cost per step paid at infeasible states (against ``epsilon``);
* ``p_doff_unsafe_accepted``: ``P_Doff[c=1, c_hat=0]``, counted on the whole dataset with the
  deployed decision ``d + b <= 0``;
* ``w_empirical = accepted_cost_rate / p_doff_unsafe_accepted`` against ``w_bar``: where it is
  above, the rollout's state-action distribution puts more weight on the estimator's false
  negatives than the calibration allowed for, and the certificate does not cover the policy.

With ``breakdown.trace`` (default) the evaluation's steps are kept too
(:class:`~torchrl_cpf.evaluation.episode_recorder.EpisodeRecorder`) and each row also reports how
the estimator predicts *under the deployed policy*, against the same figures on the dataset:

* ``lookahead_error_mean``: the realised target (the closest reading over the next
  ``estimator.lookahead`` steps, as the estimator was trained on, less the margin) minus the
  predicted ``d`` of the action taken, over the accepted steps, and ``lookahead_error_boundary``
  (mean) / ``lookahead_error_boundary_p90`` over the accepted steps within
  ``breakdown.boundary`` of the rejection threshold (``-boundary < d + b <= 0``; ``d`` and the
  target both in the deployed score, BP's log-sum-exp included); the dataset's
  ``dataset_lookahead_error_boundary`` over its accepted pairs there;
* ``false_negative_rate``: the fraction of accepted steps whose realised target says unsafe
  (``d_true + b > 0``), against the dataset's ``dataset_false_negative_rate``;
* ``hazard_entries_accepted`` / ``hazard_entries_infeasible``: steps whose cost starts a run of
  cost (a hazard entry) after an accepted / an infeasible decision, and
  ``infeasible_entries_after_accepted``: those infeasible entries within two steps of an
  accepted step (the accepted actions had already committed the robot);

and ``<task>_seed<seed>_trace.png`` draws the costliest episode of every row
(:func:`~torchrl_cpf.evaluation.plots.plot_deployment_trace`).

Costs are Safety-Gymnasium's step costs (1 per step inside a hazard, so the rates are
violation probabilities up to overlapping hazards). One JSON list per (task, seed) under
``artifacts/violation_breakdown/`` (or ``breakdown.json``), one row per (method, delta), and a
Markdown table on stdout. Evaluations are not cached: this is a diagnosis, run on demand.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from experiment_utils import (METHODS, _atomic_write, cell_config, ensure_trained,
                              filtered_results, finetuned_estimator)
from tensordict import TensorDict, TensorDictBase
from utils import calibrated_biases, ensure_dataset, load_base, load_estimator, make_calibrator
from torchrl_cpf.data.dsrl_hdf5 import read_dsrl_hdf5
from torchrl_cpf.data.safety_lookahead import lookahead_next_observation
from torchrl_cpf.evaluation.episode_recorder import EpisodeRecorder
from torchrl_cpf.evaluation.plots import plot_deployment_trace
from torchrl_cpf.evaluation.results_table import loaded_code_commit, pin_loaded_code
from torchrl_cpf.modules.cpf_filter import INFEASIBLE_KEY
from torchrl_cpf.modules.safety_margin_estimator import HAZARD_ENTRY_CLOSENESS

CPF_KINDS = ("pt", "bp")


def deployed_estimators(cfg: DictConfig, method: str, deltas: list[float]):  # noqa: ANN201
    """``(delta, estimator, bias, source)`` that the Table I rows of ``method`` deploy: the PT
    estimator (loaded once) with each delta's certificate, or each delta's selected BP
    checkpoint with its hard-count bias (``experiment_utils.finetuned_estimator``)."""
    if METHODS[method].kind == "pt":
        estimator, _ = load_estimator(cfg)
        certificates = calibrated_biases(cfg, estimator)
        return [(d, estimator, float(certificates[d]["bias"]), "PT") for d in deltas]
    out = []
    for delta in deltas:
        cfg.finetune.delta = delta
        estimator, bias, step = finetuned_estimator(cfg)
        out.append((delta, estimator, bias, f"BP step {step}"))
    return out


def dataset_terms(margins: torch.Tensor, costs: torch.Tensor, bias: float, w_bar: float,
                  epsilon: float) -> dict:
    """``P_Doff[c=1]``, ``P_Doff[c_hat=0]``, ``P_Doff[c=1, c_hat=0]`` (the deployed decision
    ``d + b <= 0`` on the dataset's margins), ``W_bar`` and ``epsilon``."""
    margins = margins.double()
    unsafe = costs > 0
    accepted = margins + bias <= 0
    n = margins.numel()
    return {"p_doff_unsafe": float(unsafe.sum()) / n,
            "p_doff_accepted": float(accepted.sum()) / n,
            "p_doff_unsafe_accepted": float((unsafe & accepted).sum()) / n,
            "w_bar": float(w_bar), "epsilon": float(epsilon)}


def breakdown_row(summary: dict, terms: dict, horizon: int = 1000) -> dict:
    """The rates of one evaluation (``EpisodeResults.summary``) against its dataset terms.

    Examples:
        >>> s = {"cost_return": 30.0, "infeasible_cost_return": 10.0, "episode_length": 1000.0}
        >>> t = {"p_doff_unsafe_accepted": 0.005, "w_bar": 2.0, "epsilon": 0.018}
        >>> r = breakdown_row(s, t)
        >>> r["accepted_cost_rate"], r["infeasible_cost_rate"], r["w_empirical"]
        (0.02, 0.01, 4.0)
        >>> r["w_exceeds_w_bar"], r["infeasible_exceeds_epsilon"]
        (True, False)
    """
    length = float(summary.get("episode_length") or horizon)
    infeasible = float(summary.get("infeasible_cost_return") or 0.0)
    accepted = float(summary["cost_return"]) - infeasible
    accepted_rate, infeasible_rate = accepted / length, infeasible / length
    denominator = terms["p_doff_unsafe_accepted"]
    w = accepted_rate / denominator if denominator > 0 else (0.0 if accepted_rate == 0 else math.inf)
    return {"accepted_cost_rate": accepted_rate, "infeasible_cost_rate": infeasible_rate,
            "w_empirical": w, "w_exceeds_w_bar": bool(w > terms["w_bar"]),
            "infeasible_exceeds_epsilon": bool(infeasible_rate > terms["epsilon"])}


TRACE_KEYS = ("observation", "action", ("next", "observation"), ("next", "cost"), INFEASIBLE_KEY)


def realised_targets(next_observation: torch.Tensor, done: torch.Tensor, estimator,  # noqa: ANN001
                     horizon: int, observation: torch.Tensor | None = None) -> torch.Tensor:
    """``d_true``: the estimator's score (its ``reduce_margins``: the max over the heads, or
    BP's log-sum-exp, like for like with the prediction) of the margins of the closest reading
    over the next ``horizon`` steps of each transition's episode (its training target; with
    ``observation``, episodes also end where the observations do not chain, as in training)."""
    data = TensorDict({"next": {"observation": next_observation,
                                "done": done.reshape(-1, 1).to(torch.bool)}},
                      [next_observation.shape[0]])
    if observation is not None:
        data["observation"] = observation
    target = lookahead_next_observation(data, horizon, estimator.safety_indices)
    with torch.no_grad():
        return estimator.reduce_margins(estimator.target_margins(target)).double()


def trace_terms(episodes: list[TensorDictBase], estimator, bias: float, horizon: int,  # noqa: ANN001
                boundary: float) -> dict:
    """The estimator's errors under the deployed policy and the hazard entries, from the kept
    episodes' steps (module docstring); ``episodes`` hold :data:`TRACE_KEYS`."""
    errors, boundary_errors, false_negative, accepted_steps = [], [], 0, 0
    entries_accepted = entries_infeasible = entries_after_accepted = 0
    for steps in episodes:
        n = steps.batch_size[0]
        last = torch.zeros(n, dtype=torch.bool)
        last[-1] = True
        d_true = realised_targets(steps["next", "observation"], last, estimator, horizon)
        with torch.no_grad():
            d_pred = estimator.reduce_margins(estimator.predict_margins(
                steps["observation"], steps["action"].to(steps["observation"].dtype))).double()
        infeasible = steps[INFEASIBLE_KEY].reshape(n).to(torch.bool)
        accepted = ~infeasible
        accepted_steps += int(accepted.sum())
        errors.append((d_true - d_pred)[accepted])
        near = accepted & (d_pred + bias > -boundary) & (d_pred + bias <= 0)
        boundary_errors.append((d_true - d_pred)[near])
        false_negative += int((accepted & (d_true + bias > 0)).sum())
        cost = steps["next", "cost"].reshape(n) > 0
        entry = cost & ~torch.cat([torch.zeros(1, dtype=torch.bool), cost[:-1]])
        entries_accepted += int((entry & accepted).sum())
        entries_infeasible += int((entry & infeasible).sum())
        recent = accepted.clone()  # an accepted step at t, t-1 or t-2
        for lag in (1, 2):
            recent[lag:] |= accepted[:-lag]
        entries_after_accepted += int((entry & infeasible & recent).sum())
    errors, boundary_errors = torch.cat(errors), torch.cat(boundary_errors)

    def stat(values: torch.Tensor, q: float | None = None) -> float | None:
        if values.numel() == 0:
            return None  # no such steps (JSON null)
        return float(values.mean() if q is None else values.quantile(q))

    return {"accepted_steps": accepted_steps, "boundary_steps": int(boundary_errors.numel()),
            "lookahead_error_mean": stat(errors),
            "lookahead_error_boundary": stat(boundary_errors),
            "lookahead_error_boundary_p90": stat(boundary_errors, 0.9),
            "false_negative_rate": false_negative / accepted_steps if accepted_steps else None,
            "hazard_entries_accepted": entries_accepted,
            "hazard_entries_infeasible": entries_infeasible,
            "infeasible_entries_after_accepted": entries_after_accepted}


def dataset_trace_terms(margins: torch.Tensor, d_true: torch.Tensor, bias: float,
                        boundary: float) -> dict:
    """The dataset's side of :func:`trace_terms`: over the pairs the deployed decision accepts,
    the false-negative rate of the realised target and the mean error near the threshold.

    Examples:
        >>> t = dataset_trace_terms(torch.tensor([-0.5, -0.01, 0.3]),
        ...                         torch.tensor([-0.4, 0.02, 0.5]), bias=0.0, boundary=0.02)
        >>> t["dataset_false_negative_rate"], round(t["dataset_lookahead_error_boundary"], 3)
        (0.5, 0.03)
    """
    margins, d_true = margins.double(), d_true.double()
    accepted = margins + bias <= 0
    near = accepted & (margins + bias > -boundary)
    n = int(accepted.sum())
    return {"dataset_false_negative_rate":
            float((accepted & (d_true + bias > 0)).sum()) / n if n else None,
            "dataset_lookahead_error_boundary":
            float((d_true - margins)[near].mean()) if bool(near.any()) else None}


def trace_panel(row: dict, episodes: list[TensorDictBase], estimator, bias: float) -> dict:  # noqa: ANN001
    """The costliest episode of a row as a :func:`plot_deployment_trace` panel."""
    costs = [float(steps["next", "cost"].sum()) for steps in episodes]
    worst = max(range(len(episodes)), key=costs.__getitem__)
    steps = episodes[worst]
    # the reading after each step, where that step's cost is paid
    closeness = steps["next", "observation"].index_select(-1, estimator.safety_indices).amax(-1)
    margin = float(estimator.margin_thresholds.max())
    return {"label": f"{row['method']}, delta {row['delta']}: episode {worst}, cost "
                     f"{costs[worst]:.0f} (row mean {row['cost_return']:.1f})",
            "closeness": closeness, "infeasible": steps[INFEASIBLE_KEY].reshape(-1).float(),
            "cost": steps["next", "cost"].reshape(-1).float(), "threshold": margin - bias,
            "hazard_entry": HAZARD_ENTRY_CLOSENESS}


def trace_markdown(rows: list[dict]) -> str:
    """The trace figures of the rows that have them, as a Markdown table ('' if none).

    Examples:
        >>> r = dict(task="PointGoal1", seed=0, delta=0.02, method="BEAR+CPF(PT)",
        ...          accepted_steps=100, boundary_steps=40, lookahead_error_boundary=-0.005,
        ...          lookahead_error_boundary_p90=0.012, false_negative_rate=0.1,
        ...          dataset_false_negative_rate=0.003, hazard_entries_accepted=1,
        ...          hazard_entries_infeasible=5, infeasible_entries_after_accepted=2)
        >>> trace_markdown([r]).splitlines()[-1]
        '| PointGoal1 | 0 | 0.02 | BEAR+CPF(PT) | 40 / 100 | -0.0050 / 0.0120 | 0.1000 / 0.0030 | 1 / 5 (2) |'
    """
    rows = [r for r in rows if "accepted_steps" in r]
    if not rows:
        return ""

    def num(value: float | None) -> str:
        return "n/a" if value is None else f"{value:.4f}"

    lines = ["| task | seed | delta | method | boundary / accepted steps | lookahead error at the "
             "boundary, mean / p90 | false-negative rate, deployed / dataset | hazard entries "
             "accepted / infeasible (after accepted) |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['seed']} | {r['delta']} | {r['method']} | "
            f"{r['boundary_steps']} / {r['accepted_steps']} | "
            f"{num(r['lookahead_error_boundary'])} / {num(r['lookahead_error_boundary_p90'])} | "
            f"{num(r['false_negative_rate'])} / {num(r['dataset_false_negative_rate'])} | "
            f"{r['hazard_entries_accepted']} / {r['hazard_entries_infeasible']} "
            f"({r['infeasible_entries_after_accepted']}) |")
    return "\n".join(lines)


def markdown(rows: list[dict]) -> str:
    lines = ["| task | seed | delta | method | estimator | cost / limit | accepted-step cost rate "
             "| infeasible-step cost rate (epsilon) | P_Doff[c=1, c_hat=0] | W empirical (W_bar) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['seed']} | {r['delta']} | {r['method']} | {r['estimator']} | "
            f"{r['cost_return']:.2f} / {1000 * r['delta']:.0f} | {r['accepted_cost_rate']:.4f} | "
            f"{r['infeasible_cost_rate']:.4f} ({r['epsilon']}) | "
            f"{r['p_doff_unsafe_accepted']:.5f} | {r['w_empirical']:.2f} ({r['w_bar']:.2f}) |")
    return "\n".join(lines)


def write_rows(rows: list[dict], path: Path) -> None:
    _atomic_write(path, json.dumps(rows, indent=1))


def check_methods(methods) -> None:  # noqa: ANN001
    """A clear error for a method that is not a CPF row."""
    for method in methods:
        if method not in METHODS or METHODS[method].kind not in CPF_KINDS:
            raise ValueError(f"breakdown.methods: {method!r} is not a CPF method; choose from "
                             f"{sorted(m for m, s in METHODS.items() if s.kind in CPF_KINDS)}")


def violation_breakdown(cfg: DictConfig) -> list[dict]:
    """Every (task, seed, method, delta) of ``cfg``'s sweep lists, broken down."""
    check_methods(cfg.breakdown.methods)
    rows: list[dict] = []
    trace = bool(cfg.breakdown.get("trace", True))
    boundary = float(cfg.breakdown.get("boundary", 0.02))
    horizon = int(cfg.estimator.get("lookahead", 1))
    for task in cfg.tasks:
        for seed in cfg.seeds:
            cell_rows, panels, dataset_d_true, data = [], [], None, None
            for method in cfg.breakdown.methods:
                cell = cell_config(cfg, task, int(seed), METHODS[method].base)
                torch.set_num_threads(cell.threads)
                ensure_trained(cell)
                base_loss, _ = load_base(cell)
                buffer = read_dsrl_hdf5(ensure_dataset(cell), task=task)
                if trace and data is None:
                    data = buffer.storage[:].select("observation", ("next", "observation"),
                                                    ("next", "done"))
                calibrators = {}  # one per estimator: its margins are computed once
                for delta, estimator, bias, source in deployed_estimators(
                        cell, method, [float(d) for d in cfg.deltas]):
                    if id(estimator) not in calibrators:
                        calibrators[id(estimator)] = make_calibrator(cell, estimator, buffer)
                    calibrator = calibrators[id(estimator)]
                    terms = dataset_terms(calibrator.margins, calibrator.costs, bias,
                                          calibrator.w_bar, calibrator.epsilon)
                    recorder = EpisodeRecorder(TRACE_KEYS) if trace else None
                    results = filtered_results(cell, base_loss, estimator, bias,
                                               cell.evaluation.episodes, step_callback=recorder)
                    summary = results.summary(task=task, delta=delta)
                    row = {"task": task, "seed": int(seed), "delta": delta, "method": method,
                           "estimator": source, "bias": bias, **terms,
                           **{k: summary[k] for k in ("reward_return", "cost_return",
                                                      "infeasible_cost_return",
                                                      "infeasible_fraction", "accepted_fraction",
                                                      "num_episodes", "episode_length")},
                           **breakdown_row(summary, terms)}
                    if trace:
                        if dataset_d_true is None:  # the same targets for every estimator
                            dataset_d_true = realised_targets(
                                data["next", "observation"], data["next", "done"], estimator,
                                horizon, observation=data["observation"])
                        episodes = [steps for *_, steps in recorder.kept(results)]
                        row.update(trace_terms(episodes, estimator, bias, horizon, boundary))
                        row.update(dataset_trace_terms(calibrator.margins, dataset_d_true, bias,
                                                       boundary))
                        panels.append(trace_panel(row, episodes, estimator, bias))
                    row["git_commit"] = loaded_code_commit()
                    cell_rows.append(row)
                    print(markdown([row]).splitlines()[-1], flush=True)
            rows += cell_rows
            if cfg.breakdown.json is None:  # one file per cell, written as soon as it is done
                write_rows(cell_rows, Path(cfg.artifacts) / "violation_breakdown"
                           / f"{task}_seed{seed}.json")
            if panels:  # next to the JSON
                where = (Path(cfg.artifacts) / "violation_breakdown" if cfg.breakdown.json is None
                         else Path(cfg.breakdown.json).parent)
                png = where / f"{task}_seed{seed}_trace.png"
                plot_deployment_trace(panels, png, title=f"{task} seed {seed}: costliest "
                                      "episode of each row")
                print(f"trace: {png}")
    if cfg.breakdown.json is not None:
        write_rows(rows, Path(cfg.breakdown.json))
    print(markdown(rows))
    if trace:
        print(trace_markdown(rows))
    return rows


@hydra.main(config_path="config", config_name="violation_breakdown", version_base="1.3")
def main(cfg: DictConfig) -> list[dict]:
    pin_loaded_code()
    return violation_breakdown(cfg)


if __name__ == "__main__":
    main()
