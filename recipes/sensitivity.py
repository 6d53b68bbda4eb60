"""Fig. 3 of the paper: sensitivity of the filtered policy to epsilon and W_bar.

    python recipes/sensitivity.py profile=cpu                      # PointGoal2, BCQ
    python recipes/sensitivity.py 'sensitivity.epsilons=[0.012,0.018]' sensitivity.episodes=20

The base policy and the estimator are trained once per seed (or taken from the stage cache);
each (epsilon, W_bar numerator) cell only recalibrates the bias (cached per cell) and evaluates
the filtered policy for every delta. A point is the mean and std of the normalised reward and
normalised cost over seeds x deltas (the paper's nine values). Evaluations are cached under
``artifacts/sensitivity/``, once per (bias, delta): cells whose calibration gives the same bias
deploy the same filter and share it. The points go to ``sensitivity.csv``, the figure to
``sensitivity.png``.
"""
from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import hydra
import torch
from omegaconf import DictConfig
from tqdm.auto import tqdm

from experiment_utils import (cached_json, cell_config, ensure_trained, evaluate_filtered,
                              evaluation_spec, mean_std, write_points_csv)
from utils import (base_spec, calibrated_biases, calibration_min_bias, estimator_spec, load_base,
                   load_estimator, plain, result_fingerprints, stage_dir)
from torchrl_cpf.evaluation.plots import plot_sensitivity

COLUMNS = ("w_bar_numerator", "epsilon", "num_values", "reward_mean", "reward_std",
           "cost_mean", "cost_std", "satisfied_fraction")


class GridCell(NamedTuple):
    """One evaluation of the sweep."""

    seed: int
    epsilon: float
    w_bar_numerator: float
    delta: float


def sensitivity_grid(epsilons: Sequence[float], w_bar_numerators: Sequence[float],
                     deltas: Sequence[float], seeds: Sequence[int]) -> list[GridCell]:
    """Every evaluation, seed-major (one training per seed), then epsilon, numerator, delta.

    Raises:
        ValueError: an empty or duplicated list, epsilon < 0, a numerator <= 0, a delta
            outside (0, 1], an epsilon not below every delta (the calibration needs
            epsilon < delta; checked here, before any cell runs).

    Examples:
        >>> cells = sensitivity_grid([0.0, 0.018], [0.1], [0.02, 0.04], [0, 10])
        >>> len(cells), cells[0], cells[-1].seed
        (8, GridCell(seed=0, epsilon=0.0, w_bar_numerator=0.1, delta=0.02), 10)
    """
    for name, values in (("epsilons", epsilons), ("w_bar_numerators", w_bar_numerators),
                         ("deltas", deltas), ("seeds", seeds)):
        if not len(values):
            raise ValueError(f"sensitivity.{name} is empty")
        if len(set(values)) != len(values):
            raise ValueError(f"sensitivity.{name} has duplicates: {list(values)}")
    if any(e < 0 for e in epsilons):
        raise ValueError(f"sensitivity.epsilons must be >= 0, got {list(epsilons)}")
    if any(n <= 0 for n in w_bar_numerators):
        raise ValueError(f"sensitivity.w_bar_numerators must be > 0, got {list(w_bar_numerators)}")
    if any(not 0 < d <= 1 for d in deltas):
        raise ValueError(f"sensitivity.deltas must lie in (0, 1], got {list(deltas)}")
    if max(epsilons) >= min(deltas):
        raise ValueError(
            f"every epsilon must be below every delta (the calibration needs epsilon < delta), "
            f"got sensitivity.epsilons={list(epsilons)} and sensitivity.deltas={list(deltas)}")
    return [GridCell(int(s), float(e), float(n), float(d))
            for s, e, n, d in itertools.product(seeds, epsilons, w_bar_numerators, deltas)]


def aggregate_grid(records: Sequence[dict], epsilons: Sequence[float],
                   w_bar_numerators: Sequence[float]) -> list[dict]:
    """One point per (numerator, epsilon): mean and population std over its records' (seeds x
    deltas) normalised reward and cost, in numerator-major order (the plot's ``[W, E]``).

    Raises:
        ValueError: a grid cell without records.

    Examples:
        >>> recs = [dict(epsilon=0.0, w_bar_numerator=0.1, normalized_reward=r,
        ...              normalized_cost=c, satisfied=c <= 1) for r, c in [(0.2, 0.5), (0.4, 1.5)]]
        >>> p = aggregate_grid(recs, [0.0], [0.1])[0]
        >>> round(p["reward_mean"], 6), round(p["reward_std"], 6), p["cost_mean"]
        (0.3, 0.1, 1.0)
        >>> p["satisfied_fraction"]
        0.5
    """
    points = []
    for numerator in w_bar_numerators:
        for epsilon in epsilons:
            cell = [r for r in records if abs(r["epsilon"] - epsilon) < 1e-12
                    and abs(r["w_bar_numerator"] - numerator) < 1e-12]
            if not cell:
                raise ValueError(f"no records for epsilon={epsilon}, w_bar_numerator={numerator}")
            reward, reward_std = mean_std([r["normalized_reward"] for r in cell])
            cost, cost_std = mean_std([r["normalized_cost"] for r in cell])
            satisfied = sum(bool(r["satisfied"]) for r in cell) / len(cell)
            points.append(dict(w_bar_numerator=numerator, epsilon=epsilon, num_values=len(cell),
                               reward_mean=reward, reward_std=reward_std, cost_mean=cost,
                               cost_std=cost_std, satisfied_fraction=satisfied))
    return points


def grid_records(cfg: DictConfig) -> list[dict]:
    """Calibrate and evaluate every grid cell (cached), training once per seed."""
    s = cfg.sensitivity
    grid = sensitivity_grid(list(s.epsilons), list(s.w_bar_numerators), list(s.deltas),
                            list(s.seeds))
    records, loaded = [], {}
    for cell in tqdm(grid, desc="Fig. 3 cells"):
        c = cell_config(cfg, cfg.task, cell.seed, updates={
            "calibration.deltas": [float(d) for d in s.deltas],
            "calibration.epsilon": cell.epsilon,
            "calibration.w_bar_numerator": cell.w_bar_numerator})
        if cell.seed not in loaded:
            ensure_trained(c)
            base_loss, estimator = load_base(c)[0], load_estimator(c)[0]
            loaded = {cell.seed: (base_loss, estimator,
                                  result_fingerprints(base_loss, estimator))}
        base_loss, estimator, weights = loaded[cell.seed]
        spec = {"base": base_spec(c), "estimator": estimator_spec(c),
                "xi": c.calibration.xi, "episodes": int(s.episodes),
                "evaluation": evaluation_spec(c), "filter": plain(c.filter)}
        if (min_bias := calibration_min_bias(c)) is not None:
            spec["min_bias"] = min_bias  # the calibration's reject_above floor
        path = (stage_dir(c, "sensitivity", spec)
                / f"eps{cell.epsilon:g}_num{cell.w_bar_numerator:g}_delta{cell.delta:g}.json")

        def evaluate(c: DictConfig = c, cell: GridCell = cell, path: Path = path) -> dict:
            cert = calibrated_biases(c, estimator)[cell.delta]  # cached per (epsilon, W_bar)
            # cells calibrated to the same bias deploy the same filter (e.g. all at the
            # reject_above floor): evaluated once per (bias, delta)
            same_filter = path.parent / f"bias{float(cert['bias']).hex()}_delta{cell.delta:g}.json"
            summary = cached_json(same_filter, lambda: evaluate_filtered(
                c, base_loss, estimator, cert["bias"], int(s.episodes), cell.delta), weights)
            return {**cell._asdict(), "bias": cert["bias"], "bound": cert["bound"], **summary}

        # a cell cached for other weights (a stage retrained under the same config) is redone
        records.append(cached_json(path, evaluate, weights))
    return records


def sensitivity(cfg: DictConfig) -> Path:
    """Compute (or read from the cache) every cell, write the CSV and the PNG."""
    torch.set_num_threads(cfg.threads)
    s = cfg.sensitivity
    epsilons, numerators = [float(e) for e in s.epsilons], [float(n) for n in s.w_bar_numerators]
    points = aggregate_grid(grid_records(cfg), epsilons, numerators)
    write_points_csv(points, COLUMNS, s.csv)
    shape = (len(numerators), len(epsilons))

    def matrix(key: str) -> list[list[float]]:
        values = [p[key] for p in points]
        return [values[i * shape[1]:(i + 1) * shape[1]] for i in range(shape[0])]

    highlight = next((n for n in numerators if s.highlight is not None
                      and math.isclose(n, s.highlight)), None)
    return plot_sensitivity(epsilons, numerators, matrix("reward_mean"), matrix("reward_std"),
                            matrix("cost_mean"), matrix("cost_std"), s.png, highlight=highlight,
                            title=f"{cfg.task}, {cfg.base.name.upper()}+CPF(PT): "
                                  f"sensitivity to epsilon and W_bar")


@hydra.main(config_path="config", config_name="sensitivity", version_base="1.3")
def main(cfg: DictConfig) -> None:
    print(f"Fig. 3: {sensitivity(cfg)}")


if __name__ == "__main__":
    main()
