"""Environment throughput: reset latency (stock vs fast), steps/s raw vs through ``make_env``.

Raw is ``safety_gymnasium.make(id)`` stepped in a Python loop with pre-drawn actions, as a user
of Safety-Gymnasium would; ``make_env`` is the TorchRL env stepped by ``env.rollout`` with the
same actions. The two alternate episode by episode in one process, so machine load affects
both alike; each figure is the median over repetitions.

    python benchmarks/env_throughput.py [--task PointGoal1] [--reps 5]

Prints one JSON object ending with a "summary" entry.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_info  # noqa: E402

from torchrl_cpf.data.generate_dataset import generate_dataset  # noqa: E402
from torchrl_cpf.envs.make_env import make_env  # noqa: E402
from torchrl_cpf.envs.safety_goal_env import resolve_task  # noqa: E402
from torchrl_cpf.envs.safety_gymnasium_compat import import_safety_gymnasium  # noqa: E402


class _Replay:
    def __init__(self, actions: torch.Tensor) -> None:
        self.actions, self.i = actions, 0

    def __call__(self, td):  # noqa: ANN001, ANN204
        td.set("action", self.actions[self.i % len(self.actions)])
        self.i += 1
        return td


def _reset_times(env, n: int) -> list[float]:  # noqa: ANN001
    out = []
    for i in range(n):
        start = time.perf_counter()
        env.reset(seed=i)
        out.append(time.perf_counter() - start)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--task", default="PointGoal1")
    parser.add_argument("--reps", type=int, default=9)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--gen-episodes", type=int, default=4)
    args = parser.parse_args()
    torch.set_num_threads(1)
    task, env_id = resolve_task(args.task)
    sg = import_safety_gymnasium()

    raw = sg.make(env_id)
    raw.reset(seed=0)
    stock_reset = _reset_times(raw, 7)

    env = make_env(task, seed=0)
    env.reset()
    fast_reset = []
    for i in range(30):
        env.set_seed(i)
        start = time.perf_counter()
        env.reset()
        fast_reset.append(time.perf_counter() - start)

    actions = torch.rand(args.steps, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    actions_np = actions.numpy().astype(np.float64)
    raw_sps, ours_sps, builder_sps = [], [], []
    builder = raw.unwrapped
    for rep in range(args.reps):
        raw.reset(seed=rep)
        start = time.perf_counter()
        for a in actions_np:
            raw.step(a)
        raw_sps.append(args.steps / (time.perf_counter() - start))

        env.set_seed(rep)
        env.reset()
        start = time.perf_counter()
        env.rollout(args.steps, _Replay(actions), break_when_any_done=False, auto_reset=False,
                    tensordict=env.reset())
        ours_sps.append(args.steps / (time.perf_counter() - start))

        builder.reset(seed=rep)
        start = time.perf_counter()
        for a in actions_np:
            builder.step(a)
        builder_sps.append(args.steps / (time.perf_counter() - start))

    start = time.perf_counter()
    td = generate_dataset(task, args.gen_episodes, seed=0, workers=2, progress=False)
    gen_s = time.perf_counter() - start

    med = statistics.median
    result = {
        "benchmark": "env_throughput",
        "task": task,
        "reset_ms": {
            "stock_median": 1000 * med(stock_reset[1:]),
            "stock_first": 1000 * stock_reset[0],
            "fast_median": 1000 * med(fast_reset),
            "fast_p90": 1000 * float(np.percentile(fast_reset, 90)),
        },
        "steps_per_s": {
            "raw_safety_gymnasium_make": med(raw_sps),
            "raw_builder_unwrapped": med(builder_sps),
            "make_env_rollout": med(ours_sps),
            "per_rep_raw": raw_sps,
            "per_rep_make_env": ours_sps,
        },
        "generation": {
            "episodes": args.gen_episodes,
            "workers": 2,
            "transitions": int(td.shape[0]),
            "seconds_incl_worker_start": gen_s,
            "transitions_per_s": td.shape[0] / gen_s,
        },
        "machine": machine_info(),
        "summary": {
            "reset_ms_fast": 1000 * med(fast_reset),
            "reset_ms_stock": 1000 * med(stock_reset[1:]),
            # median over repetitions of the paired ratio (each pair ran back to back)
            "steps_ratio": med([o / r for o, r in zip(ours_sps, raw_sps)]),
            "steps_ratio_vs_unwrapped_builder": med(
                [o / b for o, b in zip(ours_sps, builder_sps)]
            ),
        },
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
