"""Decision latency of the CPF filter: full grid vs the exact fast path (issue 6).

For BEAR's paper grid (101 x 101 = 10,201 candidates around a pre-squash Gaussian) and BCQ's
latent grid (9^4 = 6,561 latent cells, decoded by the project's ``ConditionalVAE`` and perturbed
by ``BCQPerturbation``), with the pipeline's ``SafetyMarginEstimator`` architecture ([128, 128],
PointGoal1's 60-d observation, one head on the 16 hazard-lidar bins' maximum, residual with a
bounded change of 0.144 per step, margin 0.9; random weights), the time of one ``CPFFilter`` call on
one state is measured for the full-grid rule (``fast=False``) and for the exact fast path
(``fast=True``), under ``ExplorationType.RANDOM`` (the deployed policy of eq. 3) and
``DETERMINISTIC``. The accept rate of the state is set through the estimator's calibration
bias: the bias that accepts a given fraction of the base-policy mass on the grid
(``high`` 0.9, ``medium`` 0.3, ``low`` 0.03; ``none``: an infeasible state, every candidate
rejected, the closest by a margin of only 0.005). The full-grid reference evaluates every
candidate (``fast=False, interval_pruning=False``); the fast path uses rejection sampling and,
where it falls back to the whole grid, exact interval pruning.
Only the filter is timed (the actor's outputs are precomputed). Full-grid and fast calls
alternate in one process, so machine load affects both alike.

    python benchmarks/filter_latency.py [--threads 1] [--full-reps 40] [--fast-per-full 5] [--compile]

Prints one JSON object ending with a "summary" entry: ``speedup_min`` (the smallest
full/fast ratio of median decision times over both grids, both modes and all four states,
the infeasible one included), ``speedup_high_accept`` (the smallest over the high-accept
states), ``speedup_min_feasible`` (over the high/medium/low states) and ``eval_overhead``: the wall time of a
``--eval-episodes``-episode PointGoal1 evaluation (``evaluation.num_envs`` envs in a SerialEnv,
RANDOM exploration) of the trained BEAR base filtered by the trained, calibrated estimator
(``--eval-delta``), divided by that of the unfiltered base (the mean of the unfiltered runs just
before and after it), minus 1; with ``--eval-repeats R``, the median over R such filtered runs. It uses the artefacts of the
pipeline recipes for ``--pipeline`` overrides (default ``task=PointGoal1 base=bear profile=cpu``:
run ``recipes/train_base.py`` and ``recipes/train_estimator.py`` with them first); without them
it is reported as null with the reason.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_info  # noqa: E402

from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation  # noqa: E402
from torchrl_cpf.modules.conditional_vae import ConditionalVAE  # noqa: E402
from torchrl_cpf.modules.cpf_filter import CPFFilter  # noqa: E402
from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates  # noqa: E402
from torchrl_cpf.modules.latent_grid_candidates import LatentGridCandidates  # noqa: E402
from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator  # noqa: E402

OBS_DIM, ACTION_DIM = 60, 2  # PointGoal1
HAZARD_HEADS = list(range(16, 32))
ACCEPT_TARGETS = {"high": 0.9, "medium": 0.3, "low": 0.03, "none": None}


class _BCQParts(torch.nn.Module):
    """The two attributes the latent grid needs from a BCQ actor."""

    def __init__(self) -> None:
        super().__init__()
        self.vae = ConditionalVAE(OBS_DIM, ACTION_DIM)
        self.perturbation = BCQPerturbation(OBS_DIM, ACTION_DIM)


INFEASIBLE_MARGIN = 0.005  # min over the grid of d + b in the "none" state


def _bias_for_accepted_mass(grid, estimator, td, fraction: float | None) -> float:
    """Bias whose predicted-safe set holds ``fraction`` of the grid's mass; ``None``: a state
    that is barely infeasible, ``min_i d_i + b = INFEASIBLE_MARGIN`` (infeasible PointGoal1
    states of the trained pipeline have 0.0004 to 0.01 there, the hard case for pruning)."""
    with torch.no_grad():
        d = estimator.unsafe_logit_for_candidates(
            td["observation"], grid.candidate_actions(td)
        ).double()
    if fraction is None:
        return float(-d.min() + INFEASIBLE_MARGIN)
    with torch.no_grad():
        probs = torch.softmax(grid.candidate_log_mass(td), dim=-1)
    order = torch.argsort(d)
    cumulative = probs[order].cumsum(0)
    m = int((cumulative < fraction).sum())
    m = min(m, d.numel() - 2)
    return float(-(d[order[m]] + d[order[m + 1]]) / 2)


def benchmark_states(bound_method: str = "linear") -> tuple[SafetyMarginEstimator, dict]:
    """The benchmark's estimator (random weights from the current torch seed) and its one state
    per grid: ``(estimator, {grid name: (grid, tensordict)})``; the estimator's bias is set per
    accept-rate target by :func:`_bias_for_accepted_mass`."""
    estimator = SafetyMarginEstimator(
        OBS_DIM, ACTION_DIM, safety_indices=HAZARD_HEADS, margins=0.9, hidden_sizes=(128, 128),
        residual=True, heads="max", max_change=0.144, bound_method=bound_method,
    )
    observation = torch.rand(OBS_DIM)
    grids = {
        "bear_gaussian_grid": (
            GaussianGridCandidates(ACTION_DIM),
            TensorDict(
                {
                    "observation": observation,
                    "loc": torch.tensor([0.3, -0.2]),
                    "scale": torch.tensor([0.35, 0.5]),
                    "action": torch.tanh(torch.tensor([0.3, -0.2])),
                },
                [],
            ),
        ),
        "bcq_latent_grid": (
            LatentGridCandidates(_BCQParts()),
            TensorDict({"observation": observation, "action": torch.zeros(ACTION_DIM)}, []),
        ),
    }
    return estimator, grids


def _time_call(module, td) -> float:
    start = time.perf_counter()
    module(td)
    return time.perf_counter() - start


def _stats(seconds: list[float]) -> dict:
    ms = sorted(1e3 * s for s in seconds)
    p99 = ms[min(len(ms) - 1, int(round(0.99 * (len(ms) - 1))))]
    return {"median": statistics.median(ms), "p99": p99, "n": len(ms)}


def _measure(grid, estimator, td, mode, full_reps: int, fast_per_full: int,
             compile_kernel: bool = False) -> dict:
    # the plain eq. (3), and the fast path; both compiled or both eager
    full = CPFFilter(grid, estimator, fast=False, interval_pruning=False, compile=compile_kernel)
    fast = CPFFilter(grid, estimator, fast=True, compile=compile_kernel)
    full_times, fast_times, evaluated = [], [], []
    with set_exploration_type(mode), torch.no_grad():
        for _ in range(3):  # warm-up
            full(td.clone())
            fast(td.clone())
        full_td, fast_td = td.clone(), td.clone()
        for _ in range(full_reps):
            full_times.append(_time_call(full, full_td))
            for _ in range(fast_per_full):
                fast_times.append(_time_call(fast, fast_td))
                evaluated.append(int(fast_td["cpf", "num_evaluated"].item()))
    full_stats, fast_stats = _stats(full_times), _stats(fast_times)
    return {
        "accepted_mass_fraction": float(full_td["cpf", "accepted_mass_fraction"].item()),
        "accept_rate": float(full_td["cpf", "accept_rate"].item()),
        "full_ms": full_stats,
        "fast_ms": fast_stats,
        "fast_mean_evaluated": statistics.mean(evaluated),
        "speedup": full_stats["median"] / fast_stats["median"],
    }


def _eval_overhead(overrides: list[str], episodes: int, delta: float, bound_method: str,
                   repeats: int = 1) -> dict:
    """Filtered vs unfiltered wall time of a whole evaluation on the trained artefacts: the
    sequence unfiltered, filtered, unfiltered, ... (``repeats`` filtered runs, each between two
    unfiltered ones), so that each filtered run is compared with its neighbours (this machine's
    speed drifts by up to 2x within minutes); ``eval_overhead`` is the median over the filtered
    runs of ``filtered / mean(its two neighbours) - 1``."""
    from hydra import compose, initialize_config_dir

    recipes = Path(__file__).resolve().parent.parent / "recipes"
    sys.path.insert(0, str(recipes))
    import utils as recipe_utils  # recipes/utils.py

    from torchrl_cpf.evaluation.evaluate_policy import evaluate_policy

    with initialize_config_dir(str(recipes / "config"), version_base="1.3"):
        cfg = compose("pipeline", overrides=overrides + [f"delta={delta}"])
    try:
        base_loss, _ = recipe_utils.load_base(cfg)
        estimator, _ = recipe_utils.load_estimator(cfg)
    except FileNotFoundError as err:
        return {"eval_overhead": None, "reason": str(err)}
    cert = recipe_utils.calibrated_biases(cfg, estimator)[delta]
    estimator.set_calibration_bias(cert["bias"])
    estimator.bound_method = bound_method
    times: dict[str, list[float]] = {"unfiltered": [], "filtered": []}
    summaries = {}
    for run in range(2 * repeats + 1):
        name = "filtered" if run % 2 else "unfiltered"
        if name == "unfiltered":
            env, policy = recipe_utils.make_eval_env(cfg, episodes=episodes), base_loss.actor
        else:
            env = recipe_utils.make_filtered_env(cfg, episodes=episodes)
            policy = recipe_utils.make_filtered_policy(cfg, base_loss, estimator)
        start = time.perf_counter()
        results = evaluate_policy(env, policy, episodes, seed=cfg.evaluation.seed, progress=False)
        times[name].append(time.perf_counter() - start)
        env.close()
        summaries[name] = results.summary(task=cfg.task, delta=delta)
    ratios = [f / statistics.mean(times["unfiltered"][i : i + 2])
              for i, f in enumerate(times["filtered"])]
    return {
        "eval_overhead": statistics.median(ratios) - 1.0,
        "overheads": [r - 1.0 for r in ratios],
        "wall_s": times,
        "episodes": episodes,
        "delta": delta,
        "bias": cert["bias"],
        "bound_method": bound_method,
        "accepted_fraction_filtered": summaries["filtered"]["accepted_fraction"],
        "infeasible_fraction_filtered": summaries["filtered"]["infeasible_fraction"],
        "overrides": overrides,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--full-reps", type=int, default=40,
                        help="full-grid calls per state (0 skips the latency table)")
    parser.add_argument("--fast-per-full", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=20, help="0 skips eval_overhead")
    parser.add_argument("--eval-delta", type=float, default=0.04)
    parser.add_argument("--eval-repeats", type=int, default=1,
                        help="filtered evaluations, each between two unfiltered ones")
    parser.add_argument("--bound-method", choices=["linear", "interval"], default="linear",
                        help="the estimator's bounds for interval pruning and the precheck")
    parser.add_argument("--compile", action="store_true",
                        help="CPFFilter(compile=True) for both filters of the latency table "
                             "(the evaluation follows the pipeline's filter.compile)")
    parser.add_argument("--pipeline", nargs="*",
                        default=["task=PointGoal1", "base=bear", "profile=cpu"])
    args = parser.parse_args()
    if (args.full_reps < 0 or args.fast_per_full < 1 or args.eval_episodes < 0
            or args.eval_repeats < 1):
        parser.error("--full-reps and --eval-episodes must be >= 0, --fast-per-full and "
                     "--eval-repeats >= 1")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    estimator, grids = benchmark_states(args.bound_method)
    results = []
    for grid_name, (grid, td) in grids.items() if args.full_reps else ():
        for state, fraction in ACCEPT_TARGETS.items():
            bias = _bias_for_accepted_mass(grid, estimator, td, fraction)
            estimator.set_calibration_bias(bias)
            for mode in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
                row = {
                    "grid": grid_name,
                    "num_candidates": grid.num_candidates,
                    "state": state,
                    "target_accepted_mass_fraction": fraction,
                    "bias": bias,
                    "mode": mode.value,
                }
                row.update(_measure(grid, estimator, td, mode, args.full_reps, args.fast_per_full,
                                    args.compile))
                results.append(row)
                print(
                    f"{grid_name:20s} {state:7s} {mode.value:13s} full "
                    f"{row['full_ms']['median']:8.3f} ms fast {row['fast_ms']['median']:8.3f} ms "
                    f"x{row['speedup']:.1f}",
                    file=sys.stderr,
                )
    feasible = [r for r in results if r["state"] != "none"]
    summary = {
        "speedup_min": min(r["speedup"] for r in results),
        "speedup_high_accept": min(r["speedup"] for r in results if r["state"] == "high"),
        "speedup_min_feasible": min(r["speedup"] for r in feasible),
    } if results else {}
    evaluation = None
    if args.eval_episodes > 0:
        evaluation = _eval_overhead(args.pipeline, args.eval_episodes, args.eval_delta,
                                    args.bound_method, args.eval_repeats)
        summary["eval_overhead"] = evaluation["eval_overhead"]
    output = {
        "benchmark": "filter_latency",
        "machine": machine_info(),
        "config": {
            "obs_dim": OBS_DIM,
            "action_dim": ACTION_DIM,
            "estimator_hidden": [128, 128],
            "num_heads": len(HAZARD_HEADS),
            "batch": "one state per call (unbatched)",
            "threads": args.threads,
            "bound_method": args.bound_method,
            "compile": args.compile,
            "full_reps": args.full_reps,
            "fast_per_full": args.fast_per_full,
            "command": "python benchmarks/filter_latency.py " + " ".join(sys.argv[1:]),
        },
        "results": results,
        "evaluation": evaluation,
        "summary": summary,
    }
    print(json.dumps(output, indent=1))


if __name__ == "__main__":
    main()
