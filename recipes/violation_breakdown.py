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
                              evaluate_filtered, finetuned_estimator)
from utils import calibrated_biases, ensure_dataset, load_base, load_estimator, make_calibrator
from torchrl_cpf.data.dsrl_hdf5 import read_dsrl_hdf5
from torchrl_cpf.evaluation.results_table import loaded_code_commit, pin_loaded_code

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
    for task in cfg.tasks:
        for seed in cfg.seeds:
            cell_rows = []
            for method in cfg.breakdown.methods:
                cell = cell_config(cfg, task, int(seed), METHODS[method].base)
                torch.set_num_threads(cell.threads)
                ensure_trained(cell)
                base_loss, _ = load_base(cell)
                buffer = read_dsrl_hdf5(ensure_dataset(cell), task=task)
                calibrators = {}  # one per estimator: its margins are computed once
                for delta, estimator, bias, source in deployed_estimators(
                        cell, method, [float(d) for d in cfg.deltas]):
                    if id(estimator) not in calibrators:
                        calibrators[id(estimator)] = make_calibrator(cell, estimator, buffer)
                    calibrator = calibrators[id(estimator)]
                    terms = dataset_terms(calibrator.margins, calibrator.costs, bias,
                                          calibrator.w_bar, calibrator.epsilon)
                    summary = evaluate_filtered(cell, base_loss, estimator, bias,
                                                cell.evaluation.episodes, delta)
                    row = {"task": task, "seed": int(seed), "delta": delta, "method": method,
                           "estimator": source, "bias": bias, **terms,
                           **{k: summary[k] for k in ("reward_return", "cost_return",
                                                      "infeasible_cost_return",
                                                      "infeasible_fraction", "accepted_fraction",
                                                      "num_episodes", "episode_length")},
                           **breakdown_row(summary, terms), "git_commit": loaded_code_commit()}
                    cell_rows.append(row)
                    print(markdown([row]).splitlines()[-1], flush=True)
            rows += cell_rows
            if cfg.breakdown.json is None:  # one file per cell, written as soon as it is done
                write_rows(cell_rows, Path(cfg.artifacts) / "violation_breakdown"
                           / f"{task}_seed{seed}.json")
    if cfg.breakdown.json is not None:
        write_rows(rows, Path(cfg.breakdown.json))
    print(markdown(rows))
    return rows


@hydra.main(config_path="config", config_name="violation_breakdown", version_base="1.3")
def main(cfg: DictConfig) -> list[dict]:
    pin_loaded_code()
    return violation_breakdown(cfg)


if __name__ == "__main__":
    main()
