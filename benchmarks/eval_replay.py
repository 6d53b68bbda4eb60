"""The filter's cost on the states of a real filtered evaluation, both RANDOM fallbacks on the same
states (issue 6).

``benchmarks/filter_latency.py``'s ``eval_overhead`` compares whole evaluations, whose episodes
differ between two filter versions as soon as they draw their random numbers differently, so a
change of the filter also changes which states it meets. This script instead records the batched
states of one filtered PointGoal1 evaluation (``--episodes`` episodes, ``evaluation.num_envs``
envs in a SerialEnv, RANDOM exploration, the trained BEAR base filtered by the calibrated
estimator at ``--delta``; ``recipes/train_base.py`` and ``recipes/train_estimator.py`` with the
``--pipeline`` overrides first) and then replays every ``--every``-th recorded batch through a
fresh ``CPFFilter`` per configuration, alternating the configurations ``--reps`` times:

* ``native``: the default filter (``native=True``): the native first round, and the native
  sweep of the whole grid for the rows it leaves (session 26);
* ``search``: the PyTorch path (``native=False``) with ``random_fallback="search"``, the
  inverse-CDF search in mass order;
* ``full_grid``: the PyTorch path with ``random_fallback="full_grid"``, the exact safe set of the
  grid first.

All three draw from the same law, so their infeasible rows must agree (checked; the native
kernel's float32 sums may decide a candidate with ``d + b`` within rounding of 0 the other
way).

With ``base=bcq`` (or ``bcql``) the trained BCQ's latent grid is replayed instead, in four
configurations of the default filter: ``native`` (the bounds of its infeasibility proofs,
linear relaxation through the decoder and the estimator and intervals through the
perturbation, in the native kernel, ``native/linear_relaxation_bounds.c``, with the steps
between and after those kernels in the same calls, ``cpf_latent_action_boxes`` and
``cpf_margin_bounds`` in the same file, and the candidates' actions by
``native/bcq_candidate_actions.c``),
``unfused`` (the same kernels with those steps in PyTorch, as before session 32),
``pytorch_bounds`` (the bounds by PyTorch's operations, as before session 30) and
``pytorch_decode`` (the candidates' actions by the networks' PyTorch forward, as before
session 31). ``native``, ``unfused`` and ``pytorch_bounds`` must agree on the infeasible rows
and on every DETERMINISTIC decision (``--deterministic`` replays that mode too); with the same
proofs the RANDOM draws, and so its decisions, agree as well. ``pytorch_decode``'s actions differ in their last float32 bits,
so the summary reports the share of rows that chose the same candidate and the largest
difference between the actions.

    python benchmarks/eval_replay.py [--episodes 10] [--every 2] [--reps 2] [--threads 1]

Prints one JSON object ending with a ``"summary"`` entry: ``native_ms_per_batch``,
``search_ms_per_batch`` and ``full_grid_ms_per_batch`` (the smallest of the reps), ``speedup``
(full grid over search), ``native_speedup`` (search over native), and the mean
``("cpf", "num_evaluated")`` per state of each.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_info  # noqa: E402

from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from torchrl_cpf.modules.cpf_filter import CPFFilter  # noqa: E402
from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates  # noqa: E402

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
FALLBACKS = ("native", "search", "full_grid")
BCQ_CONFIGS = ("native", "unfused", "pytorch_bounds", "pytorch_decode")


def _record(cfg, base_loss, estimator, episodes: int) -> list[TensorDict]:
    """The filter's input batches (observation, loc, scale, action) of one filtered evaluation."""
    import utils as recipe_utils  # recipes/utils.py

    from torchrl_cpf.evaluation.evaluate_policy import evaluate_policy

    batches: list[TensorDict] = []

    def record(td, ended) -> None:  # noqa: ANN001
        flat = td.reshape(-1)
        batches.append(flat.select("observation", "loc", "scale", "action", strict=False).clone())

    env = recipe_utils.make_filtered_env(cfg, episodes=episodes)
    policy = recipe_utils.make_filtered_policy(cfg, base_loss, estimator)
    evaluate_policy(env, policy, episodes, seed=cfg.evaluation.seed, progress=False,
                    step_callback=record)
    env.close()
    return batches


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=10, help="episodes of the recorded run")
    parser.add_argument("--every", type=int, default=2, help="replay every n-th recorded batch")
    parser.add_argument("--reps", type=int, default=2, help="alternating passes per config")
    parser.add_argument("--delta", type=float, default=0.04)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--pipeline", nargs="*", default=["task=PointGoal1", "base=bear",
                                                          "profile=cpu"])
    parser.add_argument("--deterministic", action="store_true",
                        help="BCQ: also replay DETERMINISTIC and compare every decision")
    args = parser.parse_args()
    if args.episodes < 1 or args.every < 1 or args.reps < 1:
        parser.error("--episodes, --every and --reps must be >= 1")
    torch.set_num_threads(args.threads)

    from hydra import compose, initialize_config_dir

    sys.path.insert(0, str(RECIPES))
    import utils as recipe_utils  # recipes/utils.py

    with initialize_config_dir(str(RECIPES / "config"), version_base="1.3"):
        cfg = compose("pipeline", overrides=args.pipeline + [f"delta={args.delta}"])
    if cfg.base.name not in ("bear", "bearl", "bcq", "bcql"):
        parser.error("the replay builds BEAR's Gaussian grid or BCQ's latent grid: use "
                     "base=bear, bearl, bcq or bcql")
    try:
        base_loss, _ = recipe_utils.load_base(cfg)
        estimator, _ = recipe_utils.load_estimator(cfg)
    except FileNotFoundError as err:
        print(json.dumps({"summary": None, "reason": str(err)}))
        return
    bias = recipe_utils.calibrated_biases(cfg, estimator)[args.delta]["bias"]
    estimator.set_calibration_bias(bias)
    start = time.perf_counter()
    batches = _record(cfg, base_loss, estimator, args.episodes)[:: args.every]
    record_s = time.perf_counter() - start
    torch.set_num_threads(args.threads)  # the env's close may reset it
    if cfg.base.name in ("bcq", "bcql"):
        _replay_bcq(args, cfg, base_loss, estimator, batches, record_s)
        return

    grid = GaussianGridCandidates(recipe_utils.task_defaults(cfg.task).action_dim,
                                  half_width=cfg.filter.gaussian_half_width,
                                  step=cfg.filter.gaussian_step)
    times = {name: [] for name in FALLBACKS}
    evaluated, infeasible = {}, {}
    options = recipe_utils.filter_options(cfg, latent=False)  # the pipeline's filter
    for rep in range(args.reps):
        for name in FALLBACKS:
            filt = CPFFilter(grid, estimator, **{**options, "native": name == "native",
                                                 "random_fallback": "search" if name == "native"
                                                 else name})
            torch.manual_seed(rep)
            total, flags = 0, []
            with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
                begin = time.perf_counter()
                for batch in batches:
                    out = filt(batch.clone())
                    total += int(out["cpf", "num_evaluated"].sum())
                    flags.append(out["cpf", "infeasible"])
                times[name].append(time.perf_counter() - begin)
            evaluated[name] = total / sum(b.numel() for b in batches)
            infeasible[name] = torch.cat(flags)
    same = all(bool(torch.equal(infeasible["search"], infeasible[name])) for name in FALLBACKS)
    per_batch = {name: 1e3 * min(times[name]) / len(batches) for name in FALLBACKS}
    summary = {
        "native_ms_per_batch": per_batch["native"],
        "search_ms_per_batch": per_batch["search"],
        "full_grid_ms_per_batch": per_batch["full_grid"],
        "speedup": per_batch["full_grid"] / per_batch["search"],
        "native_speedup": per_batch["search"] / per_batch["native"],
        "native_evaluated_per_state": evaluated["native"],
        "search_evaluated_per_state": evaluated["search"],
        "full_grid_evaluated_per_state": evaluated["full_grid"],
        "same_infeasible_rows": same,
    }
    _print_result(args, batches, infeasible["search"], record_s, times, summary)


def _print_result(args, batches, infeasible, record_s, times, summary) -> None:  # noqa: ANN001
    print(json.dumps({
        "machine": machine_info(),
        "batches": len(batches),
        "states_per_batch": batches[0].numel() if batches else 0,
        "infeasible_fraction": float(infeasible.double().mean()),
        "record_s": record_s,
        "wall_s": times,
        "overrides": args.pipeline,
        "delta": args.delta,
        "summary": summary,
    }, indent=1))


def _replay_bcq(args, cfg, base_loss, estimator, batches, record_s) -> None:  # noqa: ANN001
    """BCQ's latent grid: the proofs' bounds in the native kernel against PyTorch's."""
    from torchrl_cpf.modules import (linear_relaxation_bounds, native_latent_action_boxes,
                                     safety_margin_estimator)
    from torchrl_cpf.modules.latent_grid_candidates import LatentGridCandidates

    native_bounds = (linear_relaxation_bounds._native_split_mlp_bounds,
                     linear_relaxation_bounds.native_interval_mlp_bounds)
    fused = (native_latent_action_boxes.native_latent_action_boxes,
             safety_margin_estimator.native_margin_bounds)

    def declined(*args, **kwargs) -> None:  # noqa: ANN002, ANN003
        return None

    def use(bounds: tuple, steps: tuple) -> None:
        (linear_relaxation_bounds._native_split_mlp_bounds,
         linear_relaxation_bounds.native_interval_mlp_bounds) = bounds
        (native_latent_action_boxes.native_latent_action_boxes,
         safety_margin_estimator.native_margin_bounds) = steps
    import utils as recipe_utils  # recipes/utils.py

    options = recipe_utils.filter_options(cfg, latent=True)  # the pipeline's BCQ filter
    modes = [("random", ExplorationType.RANDOM)]
    if args.deterministic:
        modes.append(("deterministic", ExplorationType.DETERMINISTIC))
    times = {f"{mode}_{name}": [] for mode, _ in modes for name in BCQ_CONFIGS}
    evaluated, infeasible, actions, indices = {}, {}, {}, {}
    try:
        for rep in range(args.reps):
            for mode, exploration in modes:
                for name in BCQ_CONFIGS:
                    key = f"{mode}_{name}"
                    use(native_bounds if name != "pytorch_bounds" else (declined, declined),
                        fused if name in ("native", "pytorch_decode") else (declined, declined))
                    grid = LatentGridCandidates(base_loss.actor,
                                                points_per_axis=cfg.filter.latent_points_per_axis,
                                                native=options["native"]
                                                and name != "pytorch_decode")
                    filt = CPFFilter(grid, estimator, **options)
                    torch.manual_seed(rep)
                    total, flags, chosen, picked = 0, [], [], []
                    with set_exploration_type(exploration), torch.no_grad():
                        begin = time.perf_counter()
                        for batch in batches:
                            out = filt(batch.clone())
                            total += int(out["cpf", "num_evaluated"].sum())
                            flags.append(out["cpf", "infeasible"])
                            chosen.append(out["action"])
                            picked.append(out["cpf", "candidate_index"])
                        times[key].append(time.perf_counter() - begin)
                    evaluated[key] = total / sum(b.numel() for b in batches)
                    infeasible[key], actions[key] = torch.cat(flags), torch.cat(chosen)
                    indices[key] = torch.cat(picked)
    finally:
        use(native_bounds, fused)
    per_batch = {key: 1e3 * min(value) / len(batches) for key, value in times.items()}
    summary = {}
    for mode, _ in modes:
        a = f"{mode}_native"

        def against(name: str, label: str, same: str, decisions: bool = True) -> None:
            """``name``'s ms per batch, ``native``'s speedup over it (``*_{label}_speedup``)
            and whether the two agree (``*_{same}same_*``)."""
            other = f"{mode}_{name}"
            summary[f"{other}_ms_per_batch"] = per_batch[other]
            summary[f"{mode}_{label}_speedup"] = per_batch[other] / per_batch[a]
            summary[f"{mode}_{same}same_infeasible_rows"] = bool(
                torch.equal(infeasible[a], infeasible[other]))
            if decisions:
                summary[f"{mode}_{same}same_decisions"] = bool(
                    torch.equal(actions[a], actions[other]))

        summary[f"{a}_ms_per_batch"] = per_batch[a]
        summary[f"{mode}_evaluated_per_state"] = evaluated[a]
        # the same proofs consume the same random numbers: RANDOM's draws agree too
        against("pytorch_bounds", "bounds", "")
        against("unfused", "fused", "fused_")  # the steps around the kernels in PyTorch
        # the candidates' actions by PyTorch's forward: the same networks, other float32 sums
        against("pytorch_decode", "decode", "decode_", decisions=False)
        c = f"{mode}_pytorch_decode"
        summary[f"{mode}_decode_same_candidates"] = float(
            (indices[a] == indices[c]).double().mean())  # share of rows choosing the same one
        summary[f"{mode}_decode_max_action_difference"] = float(
            (actions[a] - actions[c]).abs().max())
    _print_result(args, batches, infeasible["random_native"], record_s, times, summary)


if __name__ == "__main__":
    main()
