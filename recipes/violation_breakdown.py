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

from experiment_utils import METHODS, cell_config, ensure_trained, evaluate_filtered
from utils import (calibrated_biases, ensure_dataset, load_base, load_estimator,
                   make_calibrator, make_estimator, stage_dir)
from torchrl_cpf.data.dsrl_hdf5 import read_dsrl_hdf5
from torchrl_cpf.evaluation.results_table import loaded_code_commit, pin_loaded_code
from torchrl_cpf.utils.checkpoint_manager import CheckpointManager

CPF_KINDS = ("pt", "bp")


def deployed_estimator(cfg: DictConfig, method: str, delta: float):  # noqa: ANN201
    """The estimator and bias a Table I row of ``method`` deploys at ``delta``, and a label of
    where they come from (``PT`` or the BP step)."""
    from finetune import finetune_spec

    spec = METHODS[method]
    if spec.kind == "pt":
        estimator, _ = load_estimator(cfg)
        return estimator, float(calibrated_biases(cfg, estimator)[delta]["bias"]), "PT"
    cfg.finetune.delta = delta
    best = CheckpointManager(stage_dir(cfg, "finetune", finetune_spec(cfg)) / "checkpoints").best()
    if best is None:
        raise FileNotFoundError(f"no BP fine-tune of {cfg.task} seed {cfg.seed} delta {delta}: "
                                "run recipes/paper_table.py with this method first")
    estimator = make_estimator(cfg)
    estimator.load_state_dict(best["state"]["estimator"])
    estimator.output_mode = "logsumexp"  # as in the BP row (the margin BP trained and calibrated)
    estimator.temperature = float(cfg.finetune.margin_temperature)
    return estimator, float(best["state"]["certificate"]["bias"]), f"BP step {best['step']}"


def dataset_terms(cfg: DictConfig, estimator, bias: float) -> dict:  # noqa: ANN001
    """``P_Doff[c=1]``, ``P_Doff[c_hat=0]``, ``P_Doff[c=1, c_hat=0]`` and ``W_bar`` of the
    deployed decision ``d + b <= 0`` on the whole dataset."""
    buffer = read_dsrl_hdf5(ensure_dataset(cfg), task=cfg.task)
    calibrator = make_calibrator(cfg, estimator, buffer)
    margins = calibrator.refresh_margins().double()
    unsafe = calibrator.costs > 0
    accepted = margins + bias <= 0
    n = margins.numel()
    return {"p_doff_unsafe": float(unsafe.sum()) / n,
            "p_doff_accepted": float(accepted.sum()) / n,
            "p_doff_unsafe_accepted": float((unsafe & accepted).sum()) / n,
            "w_bar": float(calibrator.w_bar), "epsilon": float(calibrator.epsilon)}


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
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(rows, indent=1))
    tmp.replace(path)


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
                for delta in (float(d) for d in cfg.deltas):
                    estimator, bias, source = deployed_estimator(cell, method, delta)
                    terms = dataset_terms(cell, estimator, bias)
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
