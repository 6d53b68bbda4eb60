"""Evaluate the filtered policy (and the unfiltered base) for each delta.

    python recipes/evaluate.py base=bear task=PointGoal1 delta=0.02

Reward and cost returns over ``evaluation.episodes`` episodes, DSRL-normalised reward,
normalised cost C / (1000 delta), whether the constraint holds, the accepted-candidate fraction
and the infeasible-state fraction. Rows go to ``artifacts/evaluation/<hash>/rows/`` (cached:
a finished (method, delta) is not run again; one file per row, so runs for different deltas may
go side by side) and are printed as a table.
"""
from __future__ import annotations

import json

import hydra
import torch
from omegaconf import DictConfig
from torch.utils.tensorboard import SummaryWriter

from utils import (EXPLORATION, base_spec, calibrated_biases, calibration_settings, deltas,
                   estimator_spec, evaluation_spec, load_base, load_estimator, log_scalars,
                   make_eval_env, make_filtered_env, make_filtered_policy, plain, stage_dir,
                   result_fingerprints, stale_fingerprints)
from torchrl_cpf.evaluation.evaluate_policy import evaluate_policy
from torchrl_cpf.evaluation.results_table import config_hash, loaded_code_commit, pin_loaded_code


def evaluation_rows_spec(cfg: DictConfig) -> dict:
    """What identifies the evaluation stage (``artifacts/evaluation/<hash>``; the thresholds
    asked for are not part of it: each (method, delta) row is its own file)."""
    return {"base": base_spec(cfg), "estimator": estimator_spec(cfg),
            "evaluation": evaluation_spec(cfg), "calibration": calibration_settings(cfg),
            "filter": plain(cfg.filter)}


def current_weights(row: dict, weights: dict, row_dir: object) -> bool:
    """Whether a cached row was made with the weights loaded now: a row that records other
    weights (a base or estimator retrained under the same config) is evaluated again, with a
    message; rows from before the fingerprints were recorded are kept."""
    stale = stale_fingerprints(row, weights)
    if stale:
        print(f"evaluation: the cached row {row['method']} delta={row['delta']} in {row_dir} "
              f"was made with other weights ({', '.join(stale)}); evaluating it again",
              flush=True)
    return not stale


def evaluation_rows(cfg: DictConfig) -> list[dict]:
    spec = evaluation_rows_spec(cfg)
    out = stage_dir(cfg, "evaluation", spec)
    row_dir = out / "rows"  # one file per (method, delta): concurrent runs of other deltas are safe
    row_dir.mkdir(exist_ok=True)
    base_loss, _ = load_base(cfg)
    if cfg.evaluation.filtered:
        estimator, _ = load_estimator(cfg)
        certificates = calibrated_biases(cfg, estimator)
    else:  # the unfiltered base needs no estimator and no calibration
        estimator, certificates = None, {delta: None for delta in deltas(cfg)}
    weights = result_fingerprints(base_loss, estimator)
    rows = [row for row in (json.loads(p.read_text()) for p in sorted(row_dir.glob("*.json")))
            if current_weights(row, weights, row_dir)]
    done = {(r["method"], r["delta"]) for r in rows}
    writer = SummaryWriter(out / "tensorboard")
    exploration = EXPLORATION[cfg.evaluation.exploration]
    common = {"task": cfg.task, "seed": cfg.seed, "git_commit": loaded_code_commit(),
              "config_hash": config_hash(spec)}
    method = cfg.base.name.upper()
    unfiltered = None  # the base policy does not depend on delta: run it once
    wanted = [(method, False)] + [(f"{method}+CPF(PT)", True)] * bool(cfg.evaluation.filtered)
    for delta, cert in certificates.items():
        for name, filtered in wanted:
            if (name, delta) in done:
                continue
            if filtered:
                estimator.calibration_bias.fill_(cert["bias"])
                env = make_filtered_env(cfg, episodes=cfg.evaluation.episodes)
                policy = make_filtered_policy(cfg, base_loss, estimator)
            elif unfiltered is None:
                env, policy = make_eval_env(cfg, episodes=cfg.evaluation.episodes), base_loss.actor
            if filtered or unfiltered is None:
                results = evaluate_policy(env, policy, cfg.evaluation.episodes,
                                          seed=cfg.evaluation.seed, exploration_type=exploration,
                                          progress=True)
                env.close()
                if not filtered:
                    unfiltered = results
            else:
                results = unfiltered
            summary = results.summary(task=cfg.task, delta=delta)
            row = {**common, **summary, "method": name, "delta": delta,
                   "bias": cert["bias"] if filtered else None,
                   "bound": cert["bound"] if filtered else None,
                   "base_fingerprint": weights["base_fingerprint"]}
            if filtered:
                row["estimator_fingerprint"] = weights["estimator_fingerprint"]
            rows.append(row)
            log_scalars(writer, f"{name}/delta_{delta}", summary, 0)
            path = row_dir / f"{name}_{delta}.json"
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(row, indent=1, default=float))
            tmp.replace(path)
    names = {name for name, _ in wanted}
    return [r for r in rows if r["delta"] in deltas(cfg) and r["method"] in names]


def format_rows(rows: list[dict]) -> str:
    head = ("| method | 1000·δ | reward | cost | norm. reward | norm. cost | satisfied | "
            "accepted | accepted mass | infeasible |\n|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        def f(key: str, fmt: str = "{:.2f}") -> str:
            return "-" if r.get(key) is None else fmt.format(r[key])
        lines.append(
            f"| {r['method']} | {1000 * r['delta']:g} | {f('reward_return')} ± {f('reward_return_std')} "
            f"| {f('cost_return')} ± {f('cost_return_std')} | {f('normalized_reward', '{:.3f}')} "
            f"| {f('normalized_cost', '{:.3f}')} | {r['satisfied']} | "
            f"{f('accepted_fraction', '{:.3f}')} | {f('accepted_mass_fraction', '{:.3f}')} | "
            f"{f('infeasible_fraction', '{:.3f}')} |"
        )
    return "\n".join(lines)


@hydra.main(config_path="config", config_name="pipeline", version_base="1.3")
def main(cfg: DictConfig) -> None:
    pin_loaded_code()  # load all the code now and take its commit, before it runs for long
    torch.set_num_threads(cfg.threads)
    print(format_rows(evaluation_rows(cfg)))


if __name__ == "__main__":
    main()
