"""Calibration at dataset scale: margins through a [256, 256] MLP from a memory-mapped replay
buffer, and the exact bias calibration, for N up to 2,000,000 transitions.

Prints ONE JSON object: per N the time to compute the margins (``PosteriorCalibrator``
chunked pass over a ``LazyMemmapStorage``), to build the count table, to calibrate the paper's
three deltas from known margins, and to recalibrate for a new delta; then ``"summary"``
(``calibrate_3_deltas_s``, ``recalibrate_s`` at the largest N, ``peak_rss_mb``) and
``"machine"``.

Usage::

    python benchmarks/calibration.py                      # N = 1e4, 1e5, 1e6, 2e6
    python benchmarks/calibration.py --sizes 10000 100000 --max-margin-n 100000

Examples:
    >>> import subprocess, sys, json  # doctest: +SKIP
    >>> out = subprocess.run([sys.executable, "benchmarks/calibration.py", "--sizes", "10000"],
    ...                      capture_output=True, text=True).stdout  # doctest: +SKIP
    >>> "summary" in json.loads(out)  # doctest: +SKIP
    True
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import resource
import statistics
import tempfile
import time
import warnings

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from torchrl_cpf.calibration.calibrate_bias import calibrate_bias
from torchrl_cpf.calibration.conservative_counts import ConservativeCounts
from torchrl_cpf.objectives.posterior_calibrator import PosteriorCalibrator

OBS_DIM, ACT_DIM, N_HEADS = 60, 2, 16  # PointGoal1: 60-d observation, 16 hazard-lidar heads
DELTAS = (0.02, 0.04, 0.08)
EPSILON, W_BAR_NUMERATOR, XI = 0.018, 0.10, 0.1


class MLPMarginStandIn(torch.nn.Module):
    """A [256, 256] MLP with ``N_HEADS`` margin heads, ``d = max_h z^h``; an informative skip
    term ``observation[0] - 1.5`` keeps the margins correlated with the synthetic cost."""

    def __init__(self) -> None:
        super().__init__()
        self.body = torch.nn.Sequential(
            torch.nn.Linear(OBS_DIM + ACT_DIM, 256), torch.nn.ReLU(),
            torch.nn.Linear(256, 256), torch.nn.ReLU(),
            torch.nn.Linear(256, N_HEADS),
        )

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        heads = 0.1 * self.body(torch.cat([observation, action], -1))
        return heads.amax(-1, keepdim=True) + observation[..., :1] - 1.5


def make_estimator() -> TensorDictModule:
    estimator = TensorDictModule(MLPMarginStandIn(), ["observation", "action"], ["unsafe_logit"])
    estimator.register_buffer("calibration_bias", torch.tensor(0.0))
    return estimator


def fill_memmap_buffer(n: int, directory: str, seed: int) -> TensorDictReplayBuffer:
    storage = LazyMemmapStorage(n, scratch_dir=directory)
    buffer = TensorDictReplayBuffer(storage=storage)
    gen = torch.Generator().manual_seed(seed)
    step = 200_000
    for start in range(0, n, step):
        m = min(step, n - start)
        obs = torch.randn(m, OBS_DIM, generator=gen)
        action = torch.rand(m, ACT_DIM, generator=gen) * 2 - 1
        cost = (obs[:, :1] + 0.3 * torch.randn(m, 1, generator=gen) > 1.6).float()
        buffer.extend(TensorDict({"observation": obs, "action": action,
                                  ("next", "cost"): cost}, [m]))
    return buffer


def timed(fn, repeats: int = 1):
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return result, times


def machine() -> dict:
    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu_model": model,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "load_average_1min_at_end": os.getloadavg()[0],
    }


def bench_one(n: int, directory: str, compute_margins: bool, chunk_size: int, seed: int) -> dict:
    buffer = fill_memmap_buffer(n, directory, seed)
    estimator = make_estimator()
    row: dict = {"n": n}
    if compute_margins:
        calibrator = PosteriorCalibrator(estimator, buffer, epsilon=EPSILON,
                                         w_bar_numerator=W_BAR_NUMERATOR, xi=XI,
                                         chunk_size=chunk_size)
        _, t = timed(calibrator.refresh_margins)
        row["margins_s"] = t[0]  # network pass over the memmap storage + count table
        row["margins_per_s"] = n / t[0]
        margins, costs = calibrator.margins, calibrator.costs
        cert, t = timed(lambda: calibrator.calibrate(0.05), repeats=5)
        row["calibrator_recalibrate_s"] = statistics.median(t)  # incl. writing the bias
        del calibrator  # free its count table before the timings below
    else:
        # margins too slow for this machine: synthesise them with the same statistics
        gen = torch.Generator().manual_seed(seed)
        obs0 = torch.randn(n, generator=gen)
        costs = (obs0 + 0.3 * torch.randn(n, generator=gen) > 1.6).float()
        margins = obs0 - 1.5 + 0.1 * torch.randn(n, generator=gen)
        row["margins_s"] = None
        row["margins_note"] = "margins synthesised (network pass skipped, --max-margin-n)"
    w_bar = W_BAR_NUMERATOR / (float(costs.sum()) / n)
    row["p_unsafe"] = float(costs.sum()) / n

    def three_deltas():
        table = ConservativeCounts(margins, costs, xi=XI)
        return table, [table.calibrate(d, epsilon=EPSILON, w_bar=w_bar) for d in DELTAS]

    times = []
    for _ in range(5):  # table built from the margins + the three deltas, median of 5
        table = certs = None
        (table, certs), t = timed(three_deltas)
        times += t
    row["calibrate_3_deltas_s"] = statistics.median(times)
    row["calibrate_3_deltas_s_all"] = times
    row["table_mb"] = table.nbytes / 2**20
    del table
    table, t = timed(lambda: ConservativeCounts(margins, costs, xi=XI))
    row["table_build_s"] = t[0]
    new_deltas = [0.03, 0.05, 0.06, 0.07, 0.09, 0.1, 0.12]
    recal = []
    for d in new_deltas:
        _, t = timed(lambda d=d: table.calibrate(d, epsilon=EPSILON, w_bar=w_bar))
        recal.append(t[0])
    row["recalibrate_s"] = statistics.median(recal)
    row["recalibrate_s_max"] = max(recal)
    _, t = timed(lambda: [calibrate_bias(margins, costs, delta=d, epsilon=EPSILON, w_bar=w_bar,
                                         xi=XI) for d in DELTAS])
    row["calibrate_bias_one_shot_3_deltas_s"] = t[0]
    row["certificates"] = [
        {"delta": c.delta, "bias": c.bias, "p_accept": c.p_accept,
         "posterior_xi": c.posterior_xi, "delta_prime": c.delta_prime, "bound": c.bound}
        for c in certs
    ]
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+",
                        default=[10_000, 100_000, 1_000_000, 2_000_000])
    parser.add_argument("--max-margin-n", type=int, default=2_000_000,
                        help="largest N whose margins go through the network")
    parser.add_argument("--chunk-size", type=int, default=65536)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    warnings.simplefilter("ignore")
    torch.manual_seed(args.seed)
    load_at_start = os.getloadavg()[0]
    rows = []
    for n in args.sizes:
        with tempfile.TemporaryDirectory() as directory:
            rows.append(bench_one(n, directory, n <= args.max_margin_n, args.chunk_size,
                                  args.seed))
    last = rows[-1]
    out = {
        "benchmark": "calibration",
        "deltas": list(DELTAS), "epsilon": EPSILON, "w_bar_numerator": W_BAR_NUMERATOR,
        "xi": XI, "chunk_size": args.chunk_size,
        "estimator": f"MLP [{OBS_DIM + ACT_DIM}, 256, 256, {N_HEADS}] + max over heads",
        "storage": "LazyMemmapStorage in a temporary directory",
        "sizes": rows,
        "summary": {
            "n": last["n"],
            "calibrate_3_deltas_s": last["calibrate_3_deltas_s"],
            "recalibrate_s": last["recalibrate_s"],
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "peak_rss_note": "whole run: includes the resident pages of the memory-mapped "
                             "dataset (N x 63 float32) touched while writing and reading it",
            "table_mb": last["table_mb"],
            "margins_s": last["margins_s"],
        },
        "load_average_1min_at_start": load_at_start,
        "machine": machine(),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
