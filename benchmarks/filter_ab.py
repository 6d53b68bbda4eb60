"""Before/after latency of the filter against another checkout, call by call on one machine.

This machine's speed swings by up to 2x within minutes, so two benchmark runs made one after
the other can differ more than the change being measured. Here three worker processes build the
same states as ``benchmarks/filter_latency.py`` (same seed, same construction, checked by a
fingerprint of the estimator's weights and bias): one fast path per checkout (``--against`` and
this one) and this checkout's full grid. They take turns: every round times one decision of
each, in a fresh random order, so that both versions see the same machine and, with equal
shares of the rounds, the same cache history. Only one process runs at a time (the others wait
on a pipe); all are pinned to one core (``--cpu``: two cores of a VM can differ in speed), each
with ``--threads`` intra-op threads. Against a copy of itself it reads 0.95-1.06 (100 rounds,
a noisy hour); with the full grid in a fast path's process instead, 0.89-1.43. Every worker
builds the states with this checkout's ``filter_latency.py``, so the other checkout needs the
same public constructors (``CPFFilter``, the two grids, ``SafetyMarginEstimator``); a worker
that cannot import them stops the run with its traceback.

    python benchmarks/filter_ab.py --against /path/to/other/checkout [--reps 150] [--grids bear]

Prints one JSON object: per state and mode the median decision times, the fast paths' ratio
``against / this`` (above 1: this checkout is faster), both versions' full/fast speedups and
evaluation counts, and a ``"summary"`` with ``ratio_min`` / ``ratio_max`` over the states and
both versions' ``speedup_min`` and ``speedup_high_accept`` over the states measured.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
STATES = ("high", "medium", "low", "none")
GRIDS = {"bear": "bear_gaussian_grid", "bcq": "bcq_latent_grid"}


def _worker(threads: int, seed: int, bound_method: str, cpu: int | None) -> None:
    """Answer one JSON command per stdin line (``setup``, ``time``) with one JSON line."""
    if cpu is not None:  # all workers on one core: two cores of a VM can differ in speed
        os.sched_setaffinity(0, {cpu})
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    sys.path.insert(0, str(HERE))
    import filter_latency as fl  # this file's copy: the same states for both checkouts
    import torchrl_cpf
    from torchrl_cpf.modules.cpf_filter import CPFFilter

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    estimator, grids = fl.benchmark_states(bound_method)
    filters, td = {}, None
    import torchrl_cpf.modules.cpf_filter as filter_module  # where the filter itself came from

    # (an editable install supplies submodules a package lacks, so check the filter's own file)
    reply = {"package": str(Path(torchrl_cpf.__file__).resolve().parent.parent),
             "filter": str(Path(filter_module.__file__).resolve())}
    print(json.dumps(reply), flush=True)
    for line in sys.stdin:
        command = json.loads(line)
        if command["cmd"] == "setup":
            grid, state_td = grids[command["grid"]]
            bias = fl._bias_for_accepted_mass(grid, estimator, state_td,
                                              fl.ACCEPT_TARGETS[command["state"]])
            estimator.set_calibration_bias(bias)
            mode = ExplorationType(command["mode"])
            filters = {"fast": CPFFilter(grid, estimator),
                       "full": CPFFilter(grid, estimator, fast=False, interval_pruning=False)}
            td = {name: state_td.clone() for name in filters}
            with set_exploration_type(mode), torch.no_grad():
                for name, module in filters.items():
                    for _ in range(3):
                        module(td[name])
            weights = sum(float(p.double().sum()) for p in estimator.parameters())
            reply = {"fingerprint": [round(weights, 9), bias]}
        elif command["cmd"] == "time":
            name = command["which"]
            with set_exploration_type(mode), torch.no_grad():
                start = time.perf_counter()
                filters[name](td[name])
                seconds = time.perf_counter() - start
            reply = {"s": seconds, "evaluated": int(td[name]["cpf", "num_evaluated"].item())}
        else:
            raise ValueError(f"unknown command {command!r}")
        print(json.dumps(reply), flush=True)


class _Worker:
    """A worker process importing ``torchrl_cpf`` from ``root``."""

    def __init__(self, root: Path, args: argparse.Namespace) -> None:
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [str(root), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        self.process = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--worker",
             "--threads", str(args.threads), "--seed", str(args.seed),
             "--bound-method", args.bound_method]
            + ([] if args.cpu is None else ["--cpu", str(args.cpu)]),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        found = self._read()
        package, module = Path(found["package"]), Path(found["filter"])
        if package != root.resolve() or not module.is_relative_to(root.resolve()):
            self.close()
            raise SystemExit(f"the worker for {root} imported torchrl_cpf from {package} and its "
                             f"filter from {module}")

    def _read(self) -> dict:
        line = self.process.stdout.readline()
        if not line:
            raise SystemExit(f"a worker exited (code {self.process.wait()})")
        return json.loads(line)

    def ask(self, **command) -> dict:
        self.process.stdin.write(json.dumps(command) + "\n")
        self.process.stdin.flush()
        return self._read()

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.stdin.close()
            self.process.wait(timeout=60)


def _median_ms(seconds: list[float]) -> float:
    return 1e3 * statistics.median(seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--against", type=Path, help="root of the other checkout")
    parser.add_argument("--reps", type=int, default=150, help="rounds per state and mode")
    parser.add_argument("--grids", default="bear", help="comma-separated: bear, bcq")
    parser.add_argument("--states", default=",".join(STATES), help="comma-separated")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bound-method", choices=["linear", "interval"], default="linear")
    parser.add_argument("--cpu", type=int, default=None,
                        help="pin the workers to this core (default: the lowest core this "
                             "process may use; -1: no pinning)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        _worker(args.threads, args.seed, args.bound_method, args.cpu)
        return
    if args.cpu is None and hasattr(os, "sched_getaffinity"):
        args.cpu = min(os.sched_getaffinity(0))
    elif args.cpu == -1:
        args.cpu = None
    grids = [g.strip() for g in args.grids.split(",") if g.strip()]
    states = [s.strip() for s in args.states.split(",") if s.strip()]
    if args.against is None or not (args.against / "torchrl_cpf" / "__init__.py").is_file():
        parser.error(f"--against must be a checkout root holding torchrl_cpf/, got {args.against}")
    if args.reps < 1 or not grids or not states:
        parser.error("--reps must be >= 1 and --grids, --states non-empty")
    bad = [g for g in grids if g not in GRIDS] + [s for s in states if s not in STATES]
    if bad:
        parser.error(f"unknown grids or states {bad}; grids {sorted(GRIDS)}, states {STATES}")

    sys.path.insert(0, str(HERE))
    from _machine import machine_info

    # a third process runs the full grid, so that the two fast paths' processes take equal
    # shares of the rounds (a process that runs more often finds more of its state in cache)
    workers: list[_Worker] = []
    try:
        for root in (HERE.parent, args.against, HERE.parent):
            workers.append(_Worker(root, args))
    except BaseException:
        for worker in workers:
            worker.close()
        raise
    this, against, reference = workers
    order = random.Random(args.seed)
    results = []
    try:
        for grid in grids:
            for state in states:
                for mode in ("random", "deterministic"):
                    setup = dict(cmd="setup", grid=GRIDS[grid], state=state, mode=mode)
                    prints = {name: w.ask(**setup)["fingerprint"] for name, w in
                              (("this", this), ("against", against), ("full", reference))}
                    if len({json.dumps(p) for p in prints.values()}) != 1:
                        raise SystemExit(f"the checkouts built different states: {prints}")
                    timed = [("this", this, "fast"), ("against", against, "fast"),
                             ("full", reference, "full")]
                    seconds = {name: [] for name, _, _ in timed}
                    evaluated = {name: [] for name, _, _ in timed}
                    for _ in range(args.reps):
                        order.shuffle(timed)
                        for name, worker, which in timed:
                            answer = worker.ask(cmd="time", which=which)
                            seconds[name].append(answer["s"])
                            evaluated[name].append(answer["evaluated"])
                    ms = {name: _median_ms(values) for name, values in seconds.items()}
                    row = {
                        "grid": GRIDS[grid], "state": state, "mode": mode,
                        "median_ms": ms,
                        "ratio_against_over_this": ms["against"] / ms["this"],
                        "speedup_this": ms["full"] / ms["this"],
                        "speedup_against": ms["full"] / ms["against"],
                        "mean_evaluated": {n: statistics.mean(v) for n, v in evaluated.items()},
                    }
                    results.append(row)
                    print(f"{grid} {state:6s} {mode:13s} this {ms['this']:7.3f} ms against "
                          f"{ms['against']:7.3f} ms full {ms['full']:7.3f} ms "
                          f"against/this {row['ratio_against_over_this']:.3f}", file=sys.stderr)
    finally:
        for worker in (this, against, reference):
            worker.close()
    high = [r for r in results if r["state"] == "high"]
    summary = {
        "ratio_min": min(r["ratio_against_over_this"] for r in results),
        "ratio_max": max(r["ratio_against_over_this"] for r in results),
        "speedup_min_this": min(r["speedup_this"] for r in results),
        "speedup_min_against": min(r["speedup_against"] for r in results),
    }
    if high:
        summary["speedup_high_accept_this"] = min(r["speedup_this"] for r in high)
        summary["speedup_high_accept_against"] = min(r["speedup_against"] for r in high)
    print(json.dumps({
        "benchmark": "filter_ab",
        "machine": machine_info(),
        "config": {"against": str(args.against.resolve()), "this": str(HERE.parent),
                   "reps": args.reps, "threads": args.threads, "seed": args.seed,
                   "cpu": args.cpu,
                   "bound_method": args.bound_method,
                   "command": "python benchmarks/filter_ab.py " + " ".join(sys.argv[1:])},
        "results": results,
        "summary": summary,
    }, indent=1))


if __name__ == "__main__":
    main()
