"""Fig. 2 of the paper: deployment with inaccurate (early) safety-margin estimators.

    python recipes/inaccurate_estimator.py task=PointGoal1 profile=cpu
    python recipes/inaccurate_estimator.py fig2.steps=30000 'fig2.seeds=[0,10,20]' fig2.episodes=20

The estimator is pre-trained for ``fig2.steps`` steps keeping every checkpoint (one per
``fig2.checkpoint_every`` steps; the same weights as the first steps of the pipeline's longer
run with the same seed); each checkpoint is calibrated for ``fig2.delta`` under the same
``calibration.reject_above`` floor as Table I's rows, and the filtered base policy (BEAR by
default) evaluated with ``fig2.episodes`` episodes. With ``fig2.include_selected`` the
pipeline's selected estimator (``profile.estimator_steps``) is added as the reference point.
Every point is cached under ``artifacts/inaccurate_estimator/``; the points go to ``fig2.csv``
(mean and std over seeds; over episodes with one seed) and the figure to ``fig2.png``.
"""
from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig
from tqdm.auto import tqdm

from experiment_utils import (cached_json, cell_config, ensure_trained, evaluate_filtered,
                              evaluation_spec, mean_std, stage_finished, write_points_csv)
from utils import (base_spec, calibrate_with_floor, calibrated_biases, calibration_min_bias,
                   calibration_parameters, ensure_dataset, estimator_spec, load_base,
                   load_estimator, make_calibrator, make_estimator, plain,
                   result_fingerprints, stage_dir)
from torchrl_cpf.data.dsrl_hdf5 import read_dsrl_hdf5
from torchrl_cpf.evaluation.plots import plot_reward_vs_cost

EARLY, SELECTED = "early checkpoints", "selected estimator"
COLUMNS = ("label", "step", "num_seeds", "reward_mean", "reward_std", "cost_mean", "cost_std",
           "bias_mean", "satisfied")


def aggregate_points(records: Sequence[dict], cost_limit: float) -> list[dict]:
    """One point per ``(label, step)``: mean and std over the seeds' mean returns (with a
    single seed, the std over its episodes), ``satisfied`` = mean cost <= ``cost_limit``.

    Examples:
        >>> recs = [dict(label="a", step=2, seed=s, reward_return=r, reward_return_std=9.0,
        ...              cost_return=c, cost_return_std=9.0, bias=0.5)
        ...         for s, r, c in [(0, 1.0, 10.0), (10, 3.0, 30.0)]]
        >>> p = aggregate_points(recs, cost_limit=20.0)[0]
        >>> p["reward_mean"], p["reward_std"], p["cost_mean"], p["satisfied"]
        (2.0, 1.0, 20.0, True)
    """
    groups: dict[tuple[str, int], list[dict]] = {}
    for record in records:
        groups.setdefault((record["label"], int(record["step"])), []).append(record)
    points = []
    for (label, step), group in groups.items():
        reward, reward_std = mean_std([g["reward_return"] for g in group])
        cost, cost_std = mean_std([g["cost_return"] for g in group])
        if len(group) == 1:
            reward_std, cost_std = group[0]["reward_return_std"], group[0]["cost_return_std"]
        points.append(dict(label=label, step=step, num_seeds=len(group), reward_mean=reward,
                           reward_std=reward_std, cost_mean=cost, cost_std=cost_std,
                           bias_mean=mean_std([g["bias"] for g in group])[0],
                           satisfied=cost <= cost_limit))
    return points


def evenly_spaced(items: Sequence, max_points: int | None) -> list:
    """At most ``max_points`` of ``items``, evenly spaced, the first and last always in
    (``None``: all of them).

    Examples:
        >>> evenly_spaced(list(range(2000, 32000, 2000)), 5)
        [2000, 10000, 16000, 24000, 30000]
        >>> evenly_spaced([1, 2, 3], None), evenly_spaced([1, 2, 3], 10)
        ([1, 2, 3], [1, 2, 3])
    """
    items = list(items)
    if max_points is None:
        return items
    if isinstance(max_points, bool) or not isinstance(max_points, int) or max_points < 2:
        raise ValueError(f"fig2.max_points must be an integer >= 2 (the first and last "
                         f"checkpoints) or null, got {max_points!r}")
    if len(items) <= max_points:
        return items
    last, k = len(items) - 1, max_points - 1
    return [items[(i * last + k // 2) // k] for i in range(k + 1)]


def checkpoint_records(cfg: DictConfig, seed: int) -> list[dict]:
    """Calibrate and evaluate every early checkpoint (and the selected estimator) of ``seed``."""
    from train_estimator import train_estimator

    f = cfg.fig2
    cell = cell_config(cfg, cfg.task, seed, updates={"calibration.deltas": [float(f.delta)]})
    ensure_trained(cell, estimator=bool(f.include_selected))
    early = cell_config(cell, cell.task, seed, updates={
        "profile.estimator_steps": int(f.steps),
        "estimator.checkpoint_every": int(f.checkpoint_every)})
    if not stage_finished(early, "estimator", estimator_spec(early), f.steps):
        train_estimator(early, keep_last=1_000_000)  # keep every checkpoint
    files = sorted((stage_dir(early, "estimator", estimator_spec(early)) / "checkpoints")
                   .glob("step_*.pt"))
    expected = -(-int(f.steps) // int(f.checkpoint_every))
    if len(files) < expected:
        warnings.warn(f"only {len(files)} of {expected} checkpoints are kept in {files[0].parent} "
                      "(trained earlier with fewer kept); delete it to retrain", stacklevel=2)
    epsilon, numerator = calibration_parameters(cell)
    spec = {"base": base_spec(cell), "estimator": estimator_spec(early), "delta": float(f.delta),
            "epsilon": epsilon, "w_bar_numerator": numerator, "xi": cell.calibration.xi,
            "episodes": int(f.episodes), "evaluation": evaluation_spec(cell),
            "filter": plain(cell.filter)}
    if (min_bias := calibration_min_bias(cell)) is not None:
        spec["min_bias"] = min_bias  # the same ``reject_above`` floor as Table I's rows
    out = stage_dir(cell, "inaccurate_estimator", spec)
    base_loss, _ = load_base(cell)
    buffer = read_dsrl_hdf5(ensure_dataset(cell), task=cell.task)

    def evaluate(estimator, bias: float, label: str, step: int) -> dict:  # noqa: ANN001
        summary = evaluate_filtered(cell, base_loss, estimator, bias, int(f.episodes), f.delta)
        return {"label": label, "step": step, "seed": seed, "bias": bias, **summary}

    def early_point(estimator, step: int) -> dict:  # noqa: ANN001
        cert = calibrate_with_floor(make_calibrator(cell, estimator, buffer), cell, float(f.delta))
        return {**evaluate(estimator, cert.bias, EARLY, step), "bound": cert.bound}

    records = []
    for path in tqdm(evenly_spaced(files, f.get("max_points")), desc=f"Fig. 2 seed {seed}"):
        record = torch.load(path, map_location="cpu", weights_only=False)
        estimator = make_estimator(cell)
        estimator.load_state_dict(record["state"]["estimator"])
        records.append(cached_json(out / f"{path.stem}.json",
                                   lambda e=estimator, r=record: early_point(e, r["step"]),
                                   result_fingerprints(base_loss, estimator)))
    if f.include_selected:
        estimator, record = load_estimator(cell)

        def selected_point() -> dict:
            cert = calibrated_biases(cell, estimator)[float(f.delta)]
            return {**evaluate(estimator, cert["bias"], SELECTED, record["step"]),
                    "bound": cert["bound"], "estimator_spec": estimator_spec(cell)}
        records.append(cached_json(out / f"selected_{cell.profile.estimator_steps}.json",
                                   selected_point, result_fingerprints(base_loss, estimator)))
    return records


def inaccurate_estimator(cfg: DictConfig) -> Path:
    """Compute (or read from the cache) every point, write the CSV and the PNG."""
    torch.set_num_threads(cfg.threads)
    f = cfg.fig2
    records = [r for seed in f.seeds for r in checkpoint_records(cfg, int(seed))]
    points = aggregate_points(records, cost_limit=1000.0 * f.delta)
    write_points_csv(points, COLUMNS, f.csv)
    return plot_reward_vs_cost(
        [(p["label"], p["reward_mean"], p["reward_std"], p["cost_mean"], p["cost_std"])
         for p in points], 1000.0 * f.delta, f.png, markers={EARLY: "o", SELECTED: "*"},
        title=f"{cfg.task}, {cfg.base.name.upper()}+CPF, early estimators (δ = {f.delta:g})")


@hydra.main(config_path="config", config_name="inaccurate_estimator", version_base="1.3")
def main(cfg: DictConfig) -> None:
    print(f"Fig. 2: {inaccurate_estimator(cfg)}")


if __name__ == "__main__":
    main()
