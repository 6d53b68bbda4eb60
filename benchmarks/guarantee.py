"""Does the chance constraint hold? The guarantee harness over a sweep of toy cases (issue 8).

On the toy navigation env, for 3 datasets (seeds 0/1/2; behaviour mixes mixed/careful/careless,
each with its own base policy), 6 estimators (the hand-built first-order lidar model, the same
with weight noise, the same with shifted heads, an MLP trained 3000 steps, one trained 30 steps,
a random one), 2 deltas (0.02, 0.08) and 4 values of W_bar (0.3, 1, 3, 10), with epsilon = 0 and
xi = 0.01: calibrate with PosteriorCalibrator, deploy the filtered Gaussian base policy for 64
episodes of 100 steps, and measure the realised violation rate with its 95% episode-block
interval, the true W and the default-action term (see
``torchrl_cpf/evaluation/guarantee_harness.py``). A case *fails* when the interval's lower end
exceeds delta.

    python benchmarks/guarantee.py [--threads 1] [--quick]

Prints one JSON object: ``"cases"`` (one row per case), then ``"summary"`` (``cases``,
``held_fraction_when_w_le_wbar`` -- over the cases where both assumptions of Theorem 1 hold,
``W <= W_bar`` and default-action term ``<= epsilon``; target 1.0 -- ``failures_when_w_gt_wbar``,
and the epsilon failures) and ``"machine"``.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_info  # noqa: E402

from torchrl_cpf.evaluation.guarantee_harness import (  # noqa: E402
    GuaranteeCase,
    GuaranteeResult,
    run_guarantee_sweep,
    summarize_guarantee_results,
)

DATASETS = (
    # dataset, its base policy and the deployment seed
    dict(dataset_seed=0, behaviour="mixed", actor_avoidance=0.0, actor_speed=0.8,
         actor_scale=0.5, deploy_seed=100),
    dict(dataset_seed=1, behaviour="careful", actor_avoidance=0.5, actor_speed=0.8,
         actor_scale=0.4, deploy_seed=101),
    dict(dataset_seed=2, behaviour="careless", actor_avoidance=0.0, actor_speed=1.0,
         actor_scale=0.7, deploy_seed=102),
)
ESTIMATORS = (
    ("first_order_model", "none"),
    ("first_order_model", "weight_noise"),
    ("first_order_model", "shifted_heads"),
    ("trained", "none"),
    ("undertrained", "none"),
    ("random_init", "none"),
)
DELTAS = (0.02, 0.08)
W_BARS = (0.3, 1.0, 3.0, 10.0)


def sweep(quick: bool) -> list[GuaranteeCase]:
    """The benchmark's cases (``quick``: one dataset, 16 episodes per case)."""
    datasets = DATASETS[:1] if quick else DATASETS
    extra = dict(deploy_episodes=16, dataset_episodes=48) if quick else {}
    return [
        GuaranteeCase(**dataset, estimator=kind, degradation=degradation, delta=delta,
                      w_bar=w_bar, epsilon=0.0, xi=0.01, **extra)
        for dataset in datasets
        for kind, degradation in ESTIMATORS
        for delta in DELTAS
        for w_bar in W_BARS
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (1: reproducible and fastest on 2 cores)")
    parser.add_argument("--quick", action="store_true", help="one dataset, small rollouts")
    args = parser.parse_args()
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    cases = sweep(args.quick)

    def progress(result: GuaranteeResult) -> None:
        c = result.case
        print(f"[{time.perf_counter() - start:6.1f}s] {c.behaviour} {c.estimator}/{c.degradation} "
              f"delta={c.delta} W_bar={c.w_bar}: rate {result.violation_rate:.4f} "
              f"[{result.ci_low:.4f}, {result.ci_high:.4f}] W={result.w_true:.3g} "
              f"held={result.held}", file=sys.stderr, flush=True)

    results = run_guarantee_sweep(cases, on_result=progress, num_threads=args.threads)
    summary = summarize_guarantee_results(results)
    summary["wall_time_s"] = time.perf_counter() - start
    out = {
        "benchmark": "guarantee",
        "command": "python benchmarks/guarantee.py" + (" --quick" if args.quick else "")
                   + (f" --threads {args.threads}" if args.threads != 1 else ""),
        "settings": {
            "datasets": list(DATASETS), "estimators": [list(e) for e in ESTIMATORS],
            "deltas": list(DELTAS), "w_bars": list(W_BARS), "epsilon": 0.0, "xi": 0.01,
            "deploy_episodes": cases[0].deploy_episodes, "horizon": cases[0].horizon,
            "dataset_episodes": cases[0].dataset_episodes, "confidence": cases[0].confidence,
            "violated_if": "lower end of the 95% episode-block interval > delta",
        },
        "cases": [r.as_dict() for r in results],
        "summary": summary,
        "machine": machine_info(),
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
