"""Gradient steps per second of BCQ, BEAR, BCQL and BEARL: torchrl-cpf against OSRL.

Prints one JSON object. For each algorithm and thread count: our ms per gradient step and
steps/s, OSRL's (osrl-lib 0.1.0) under the same batch, sizes and thread count, and the ratio
(OSRL ms / our ms, i.e. how many times more steps per second we do); then ``"machine"`` and
``"summary"`` (``ratio_min``: the smallest ratio over the four algorithms and all thread counts,
for the first precision in ``--precision``). With ``--cdt``, CDT's training step too (issue 7):
``results.cdt`` against OSRL's ``CDTTrainer.train_one_step`` at OSRL's CDT sizes
(``benchmarks/cdt_throughput.py``, which also runs alone), and ``summary.cdt_ratio_min``.

Both steps' matrix-product FLOPs are counted by the same rule (``_matmul_flops.py``: forward
and backward, 2 per multiply-add; ``gflop_per_step`` and the achieved ``gflop_per_s`` of each
side, for the first precision), and ``machine.peak_matmul_gflop_s`` is the best rate of a
1024-cubed float32 product on the same threads (``peak_matmul_gflop_s_bfloat16`` too when
bfloat16 is the first precision). ``ratio_ceiling`` is OSRL's ms per step over the time our
step's products alone would take at that peak (with bfloat16 first, the larger of the two
peaks): no implementation of the same FLOPs beats it on this machine, and ``summary.ratio_ceiling_min`` is its
smallest value. ``machine.cpu_reduced_precision_flags`` says whether the CPU has bfloat16
instructions (``avx512_bf16``, ``amx_bf16``): without them bfloat16 products are emulated and
far slower than float32.

What one "gradient step" is, on both sides: every network of the algorithm takes one optimiser
step on one batch (VAE, critic ensemble(s), actor, BEAR's dual variable), the target networks
take a soft update, and (BCQL/BEARL) the PID Lagrangian advances. Ours is ``loss(batch)``, the
sum of the ``loss_*`` terms, one backward, one Adam step over all parameters, ``SoftUpdate``
and ``update_lagrangian``. OSRL's is ``BCQLTrainer.train_one_step`` / ``BEARLTrainer.
train_one_step``. Both use the same fixed batch (data loading is not timed).

OSRL has no unconstrained BCQ or BEAR. Our BCQ/BEAR are compared with OSRL's BCQL/BEARL
step with its cost-critic update (``cost_critic_loss``) left out: the VAE, critic and actor
updates and the target sync are run exactly as ``train_one_step`` runs them, and OSRL's actor
loss still evaluates its frozen cost critic and PID controller (a small part of its step), so
the reference does a little more work than an unconstrained BCQ/BEAR would; our BCQL/BEARL are
compared with OSRL's full ``train_one_step``.

Network sizes (``--sizes``) are OSRL's training defaults (``BCQLTrainConfig``/
``BEARLTrainConfig``, what the paper ran; the default): hidden [256, 256], VAE hidden 400 with
latent 2 x action_dim, ``num_q = num_qc = 2`` (OSRL's double critics, i.e. 4 Q networks per
ensemble, ``num_nets=4`` here); or the smaller constructor defaults of OSRL's classes
(``class-defaults``: hidden [128, 128], VAE 64, ``num_q = 1``, i.e. 2 Q networks). Always 10
target samples, BEAR's Gaussian kernel with 10 MMD samples, batch 512, observation width 60 and
action width 2 (PointGoal).

The shared CPU of a development machine is noisy, so the two implementations are timed in
alternating blocks (OSRL in a worker process of its own virtual environment, ours in this
process) and the median block is reported (``*_ms_per_step``) next to the fastest block.

OSRL is never part of this repository: give an environment that has it with
``--osrl-venv PATH`` (a venv whose ``bin/python`` imports ``osrl``), or let the script build one
with ``--install-osrl DIR`` (``pip install torch==2.13.0``, then ``--no-deps osrl-lib==0.1.0
fast-safe-rl==0.1.0``, the few packages they import, and a stub ``wandb`` module, since OSRL
imports wandb only for its logger). Without either, OSRL's side is skipped and only our figures
are printed.

Examples:
    $ python benchmarks/train_throughput.py --install-osrl /tmp/osrl-venv
    $ python benchmarks/train_throughput.py --osrl-venv /tmp/osrl-venv --threads 1 2 \\
          --precision float32 bfloat16
    $ python benchmarks/train_throughput.py --osrl-venv /tmp/osrl-venv --threads 1 \\
          --algorithms bcq --cdt --cdt-batch-size 64     # CDT's step too (issue 7)
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tensordict import TensorDict  # noqa: E402
from torchrl.objectives import SoftUpdate  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_info  # noqa: E402
from _matmul_flops import matmul_flops, peak_matmul_gflop_s  # noqa: E402

from torchrl_cpf.objectives.bcq_loss import BCQLoss  # noqa: E402
from torchrl_cpf.objectives.bear_loss import BEARLoss  # noqa: E402

ALGORITHMS = ("bcq", "bear", "bcql", "bearl")
# OSRL's training configs (BCQLTrainConfig/BEARLTrainConfig, what the paper ran) and the
# constructor defaults of its BCQL/BEARL classes (smaller: 128 units, VAE 64, num_q = 1).
SIZES = {
    "train-config": {"hidden_sizes": [256, 256], "vae_hidden_size": 400, "num_qvalue_nets": 4},
    "class-defaults": {"hidden_sizes": [128, 128], "vae_hidden_size": 64, "num_qvalue_nets": 2},
}
PRECISIONS = {"float32": None, "bfloat16": torch.bfloat16}
TARGET_RATIO = 3.0

# The worker that runs inside OSRL's environment: it only calls OSRL's public classes.
OSRL_WORKER = textwrap.dedent(
    '''
    import json, sys, time, warnings
    warnings.filterwarnings("ignore")
    import torch
    from osrl.algorithms.bcql import BCQL, BCQLTrainer
    from osrl.algorithms.bearl import BEARL, BEARLTrainer

    cfg = json.loads(sys.argv[1])
    sys.path.insert(0, sys.argv[2])  # benchmarks/: the same FLOP counter as our side
    from _matmul_flops import matmul_flops
    B, O, A = cfg["batch_size"], cfg["observation_dim"], cfg["action_dim"]
    torch.manual_seed(0)
    obs, next_obs = torch.randn(B, O), torch.randn(B, O)
    act = torch.rand(B, A) * 2 - 1
    rew, cost, done = torch.rand(B), (torch.rand(B) < 0.1).float(), torch.zeros(B)
    trainers = {}

    def trainer(algo, autocast=False):
        # one trainer per (algorithm, autocast): an autocast run that diverges never touches
        # the float32 reference's networks
        if (algo, autocast) not in trainers:
            hidden, nq = list(cfg["hidden_sizes"]), cfg["num_qvalue_nets"] // 2
            common = dict(state_dim=O, action_dim=A, max_action=1.0,
                          a_hidden_sizes=hidden, c_hidden_sizes=hidden,
                          vae_hidden_sizes=cfg["vae_hidden_size"], sample_action_num=10,
                          gamma=0.99, tau=0.005, beta=0.5, lmbda=0.75, PID=[0.1, 0.003, 0.001],
                          num_q=nq, num_qc=nq, cost_limit=10, episode_len=1000)
            if algo.startswith("bcq"):
                model = BCQL(phi=0.05, **common)
                t = BCQLTrainer(model, env=None, actor_lr=1e-3, critic_lr=1e-3, vae_lr=1e-3)
            else:
                model = BEARL(mmd_sigma=50, target_mmd_thresh=0.05, num_samples_mmd_match=10,
                              kernel="gaussian", start_update_policy_step=0, **common)
                t = BEARLTrainer(model, env=None, actor_lr=1e-3, critic_lr=1e-3,
                                 alpha_lr=1e-3, vae_lr=1e-3)
            trainers[algo, autocast] = t
        return trainers[algo, autocast]

    def step(algo, autocast=False):
        t = trainer(algo, autocast)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            if algo.endswith("l"):
                t.train_one_step(obs, next_obs, act, rew, cost, done)
            else:  # unconstrained: train_one_step without the cost-critic update
                m = t.model
                m.vae_loss(obs, act)
                m.critic_loss(obs, next_obs, act, rew, done)
                m.actor_loss(obs)
                m.sync_weight()

    print("@@" + json.dumps({"ready": True, "torch": torch.__version__}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        if "count" in req:  # the matrix-product FLOPs of one step (after one untimed step)
            step(req["count"])
            print("@@" + json.dumps({"flops": matmul_flops(lambda: step(req["count"]))}),
                  flush=True)
            continue
        torch.set_num_threads(req["threads"])
        try:
            for _ in range(req["warmup"]):
                step(req["algo"], req["autocast"])
            t0 = time.perf_counter()
            for _ in range(req["steps"]):
                step(req["algo"], req["autocast"])
        except Exception as error:  # e.g. a NaN under autocast: reported, not fatal
            if not req["autocast"]:
                raise
            trainers.pop((req["algo"], True), None)  # its networks may hold NaNs now
            print("@@" + json.dumps({"error": f"{type(error).__name__}: {error}"[:300]}),
                  flush=True)
            continue
        ms = (time.perf_counter() - t0) / req["steps"] * 1e3
        print("@@" + json.dumps({"ms_per_step": ms}), flush=True)
    '''
)

WANDB_STUB = (
    '"""Stand-in for wandb: OSRL imports it only for its WandbLogger (benchmark use only)."""\n'
    "run = None\n\n\n"
    "def init(*args, **kwargs):\n    return None\n\n\n"
    "def log(*args, **kwargs):\n    return None\n"
)


def install_osrl(directory: Path) -> Path:
    """Creates a venv at ``directory`` with osrl-lib 0.1.0; returns its python."""
    directory = directory.resolve()
    python = directory / "bin" / "python"
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(directory)], check=True)
    pip = [str(python), "-m", "pip", "install", "-q"]
    # torch first, pinned (the CPU build); then OSRL without its old pins, then what it imports.
    subprocess.run([*pip, "torch==2.13.0"], check=True)
    subprocess.run([*pip, "--no-deps", "osrl-lib==0.1.0", "fast-safe-rl==0.1.0"], check=True)
    subprocess.run(
        [*pip, "numpy<2", "gymnasium==0.28.1", "tqdm", "pyyaml", "scipy", "tensorboard"],
        check=True,
    )
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    stub = Path(site) / "wandb"
    if not (stub / "__init__.py").exists():
        stub.mkdir(parents=True, exist_ok=True)
        (stub / "__init__.py").write_text(WANDB_STUB)
    return python


class OSRLWorker:
    """OSRL's training step, run in a process of OSRL's own environment."""

    def __init__(self, python: Path, config: dict[str, Any]) -> None:
        self.stderr = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(
            [str(python), "-c", OSRL_WORKER, json.dumps(config), str(Path(__file__).parent)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self.stderr,
            text=True,
        )
        self.torch_version = self._reply()["torch"]

    def _reply(self) -> dict[str, Any]:
        # OSRL prints notices of its own on import; the worker's replies start with "@@".
        for line in self.proc.stdout:
            if line.startswith("@@"):
                return json.loads(line[2:])
        self.stderr.seek(0)
        raise RuntimeError(f"the OSRL worker stopped: {self.stderr.read()[-4000:]}")

    def time_block(self, algo: str, threads: int, steps: int, warmup: int,
                   autocast: bool = False) -> float | str:
        """ms per step; ``autocast``: under ``torch.autocast("cpu", dtype=torch.bfloat16)``,
        where a failure (OSRL's step producing NaNs) comes back as its message."""
        request = {"algo": algo, "threads": threads, "steps": steps, "warmup": warmup,
                   "autocast": autocast}
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        reply = self._reply()
        if "ms_per_step" not in reply and "error" not in reply:
            raise RuntimeError(f"unexpected reply of the OSRL worker: {reply}")
        return reply.get("ms_per_step", reply.get("error"))

    def count_flops(self, algo: str) -> int:
        """Matrix-product FLOPs of one of OSRL's steps (:mod:`_matmul_flops`)."""
        self.proc.stdin.write(json.dumps({"count": algo}) + "\n")
        self.proc.stdin.flush()
        return self._reply()["flops"]

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=60)
        self.stderr.close()


class OurStep:
    """One gradient step of our loss: forward, one backward, Adam, SoftUpdate, PID."""

    def __init__(self, algo: str, config: dict[str, Any], matmul_dtype: torch.dtype | None):
        torch.manual_seed(0)
        b, o, a = config["batch_size"], config["observation_dim"], config["action_dim"]
        self.batch = TensorDict(
            {
                "observation": torch.randn(b, o),
                "action": torch.rand(b, a) * 2 - 1,
                ("next", "observation"): torch.randn(b, o),
                ("next", "reward"): torch.rand(b, 1),
                ("next", "terminated"): torch.zeros(b, 1, dtype=torch.bool),
                ("next", "cost"): (torch.rand(b, 1) < 0.1).float(),
            },
            [b],
        )
        self.lagrangian = algo.endswith("l")
        cls = BCQLoss if algo.startswith("bcq") else BEARLoss
        self.loss = cls.make(
            o,
            a,
            lagrangian=self.lagrangian,
            matmul_dtype=matmul_dtype,
            hidden_sizes=tuple(config["hidden_sizes"]),
            vae_hidden_size=config["vae_hidden_size"],
            num_qvalue_nets=config["num_qvalue_nets"],
        )
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=1e-3, fused=True)
        self.updater = SoftUpdate(self.loss, tau=0.005)
        self.keys = self.loss.out_keys

    def __call__(self) -> None:
        out = self.loss(self.batch)
        total = sum(out[k] for k in self.keys)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.optimizer.step()
        self.updater.step()
        if self.lagrangian:
            self.loss.update_lagrangian(out["cost_value_estimate"])

    def time_block(self, threads: int, steps: int, warmup: int) -> float:
        torch.set_num_threads(threads)
        for _ in range(warmup):
            self()
        t0 = time.perf_counter()
        for _ in range(steps):
            self()
        return (time.perf_counter() - t0) / steps * 1e3


def time_cdt(args: argparse.Namespace, python: Path | None, results: dict[str, Any]) -> list[float]:
    """CDT's training step, ours and (with ``python``) OSRL's ``CDTTrainer.train_one_step``, at
    OSRL's CDT sizes (``cdt_throughput.SIZES``) for each thread count, into ``results["cdt"]``;
    returns the ratios OSRL ms / our ms."""
    import cdt_throughput

    ratios, entries = [], {}
    for threads in args.threads:
        config = cdt_throughput.run_config(args.cdt_batch_size, threads, args.steps,
                                           args.blocks, args.warmup, "cpu")
        ours = cdt_throughput.time_ours(args.cdt_batch_size, threads, args.steps, args.warmup,
                                        args.blocks, "cpu")
        entry: dict[str, Any] = {"ours": summarise(ours["blocks"])}
        if python is not None:
            osrl = cdt_throughput.time_osrl(python, config)
            entry["osrl"] = summarise(osrl["blocks"])
            entry["osrl_reference"] = "CDTTrainer.train_one_step"
            ratio = entry["osrl"]["ms_per_step"] / entry["ours"]["ms_per_step"]
            entry["ratio"] = round(ratio, 3)
            ratios.append(ratio)
        entries[f"threads_{threads}"] = entry
    results["cdt"] = {"batch_size": args.cdt_batch_size, "sizes": cdt_throughput.SIZES, **entries}
    return ratios


def summarise(blocks: list[float]) -> dict[str, float]:
    median = statistics.median(blocks)
    return {
        "ms_per_step": round(median, 3),
        "steps_per_s": round(1e3 / median, 3),
        "fastest_block_ms_per_step": round(min(blocks), 3),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--osrl-venv", type=Path, default=None, help="venv with osrl-lib 0.1.0")
    parser.add_argument("--install-osrl", type=Path, default=None, help="build that venv here")
    parser.add_argument("--algorithms", nargs="+", default=list(ALGORITHMS), choices=ALGORITHMS)
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument(
        "--precision",
        nargs="+",
        default=["float32", "bfloat16"],
        choices=list(PRECISIONS),
        help="our matmul precision(s); the first one is the headline (summary.ratio_min)",
    )
    parser.add_argument("--blocks", type=int, default=3, help="timed blocks per side")
    parser.add_argument(
        "--osrl-autocast", action="store_true",
        help="also time OSRL's step under torch.autocast('cpu', dtype=torch.bfloat16), the "
             "reduced precision OSRL's code can get without changes (osrl_autocast_bfloat16)")
    parser.add_argument("--steps", type=int, default=5, help="gradient steps per block")
    parser.add_argument("--warmup", type=int, default=2, help="untimed steps before a block")
    parser.add_argument(
        "--sizes",
        default="train-config",
        choices=list(SIZES),
        help="network sizes: OSRL's training config (default) or its class defaults",
    )
    parser.add_argument("--batch-size", type=int, default=512)
    parser.add_argument("--cdt", action="store_true",
                        help="also time CDT against OSRL's CDTTrainer (benchmarks/cdt_throughput.py)")
    parser.add_argument("--cdt-batch-size", type=int, default=64,
                        help="CDT segments per step (OSRL 2048; ~0.3-0.4 s per step at 64 on a core)")
    parser.add_argument("--observation-dim", type=int, default=60)
    parser.add_argument("--action-dim", type=int, default=2)
    args = parser.parse_args(argv)
    for name in ("blocks", "steps", "batch_size", "observation_dim", "action_dim",
                 "cdt_batch_size"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.warmup < 0:
        parser.error(f"--warmup must be >= 0, got {args.warmup}")
    if any(t < 1 for t in args.threads):
        parser.error(f"--threads must be >= 1, got {args.threads}")

    config = {
        "batch_size": args.batch_size,
        "observation_dim": args.observation_dim,
        "action_dim": args.action_dim,
        "sizes": args.sizes,
        **SIZES[args.sizes],
    }
    machine = machine_info()
    machine["load_average_start"] = list(os.getloadavg())

    python = None
    if args.install_osrl is not None:
        python = install_osrl(args.install_osrl)
    elif args.osrl_venv is not None:
        python = args.osrl_venv.resolve() / "bin" / "python"
        if not python.exists():
            parser.error(f"--osrl-venv {args.osrl_venv}: no {python}")
    worker = OSRLWorker(python, config) if python is not None else None

    results: dict[str, Any] = {}
    ratios: dict[str, list[float]] = {p: [] for p in args.precision}
    autocast_ratios: dict[str, list[float]] = {p: [] for p in args.precision}
    autocast_failures: list[str] = []  # algorithms whose OSRL step failed under autocast
    ratios_by_threads: dict[str, list[float]] = {}
    ceilings: list[float] = []
    gflop: dict[tuple[str, str], float] = {}  # (side, algo): per step, the same on any thread count
    peak = {t: peak_matmul_gflop_s(t) for t in args.threads}
    machine["peak_matmul_gflop_s"] = {f"threads_{t}": round(g, 1) for t, g in peak.items()}
    if PRECISIONS[args.precision[0]] is not None:  # the ceiling of the headline precision
        dtype = PRECISIONS[args.precision[0]]
        reduced = {t: peak_matmul_gflop_s(t, dtype=dtype) for t in args.threads}
        machine[f"peak_matmul_gflop_s_{args.precision[0]}"] = {
            f"threads_{t}": round(g, 1) for t, g in reduced.items()}
        # its steps keep some float32 products (the regressed outputs): the faster peak of the
        # two bounds every product, so the ceiling stays an upper bound on any CPU
        peak = {t: max(peak[t], reduced[t]) for t in args.threads}
    for threads in args.threads:
        per_algo: dict[str, Any] = {}
        for algo in args.algorithms:
            ours = {p: OurStep(algo, config, PRECISIONS[p]) for p in args.precision}
            our_blocks: dict[str, list[float]] = {p: [] for p in args.precision}
            osrl_blocks: list[float] = []
            autocast_blocks: list[float] = []
            for _ in range(args.blocks):  # alternate the sides: the machine's load drifts
                if worker is not None:
                    osrl_blocks.append(worker.time_block(algo, threads, args.steps, args.warmup))
                    if args.osrl_autocast:
                        autocast_blocks.append(worker.time_block(
                            algo, threads, args.steps, args.warmup, autocast=True))
                for p in args.precision:
                    our_blocks[p].append(ours[p].time_block(threads, args.steps, args.warmup))
            entry: dict[str, Any] = {
                "ours": {p: summarise(b) for p, b in our_blocks.items()},
            }
            first = args.precision[0]
            if ("ours", algo) not in gflop:
                gflop["ours", algo] = matmul_flops(ours[first]) / 1e9
            ours_gflop = gflop["ours", algo]
            entry["ours"][first].update(
                gflop_per_step=round(ours_gflop, 3),
                gflop_per_s=round(ours_gflop / entry["ours"][first]["ms_per_step"] * 1e3, 1),
            )
            if worker is not None:
                osrl = summarise(osrl_blocks)
                entry["osrl"] = osrl
                entry["osrl_reference"] = (
                    "BCQLTrainer.train_one_step" if algo == "bcql" else
                    "BEARLTrainer.train_one_step" if algo == "bearl" else
                    f"{algo.upper()}L step without its cost-critic update"
                )
                if ("osrl", algo) not in gflop:
                    gflop["osrl", algo] = worker.count_flops(algo) / 1e9
                osrl_gflop = gflop["osrl", algo]
                osrl.update(gflop_per_step=round(osrl_gflop, 3),
                            gflop_per_s=round(osrl_gflop / osrl["ms_per_step"] * 1e3, 1))
                # the ratio if our step were nothing but its matrix products at peak rate
                ceiling = osrl["ms_per_step"] / (ours_gflop / peak[threads] * 1e3)
                entry["ratio_ceiling"] = round(ceiling, 3)
                ceilings.append(ceiling)
                failed = [b for b in autocast_blocks if isinstance(b, str)]
                if failed:  # OSRL's step under bfloat16 autocast did not run through
                    entry["osrl_autocast_bfloat16"] = {"error": failed[0]}
                    if algo not in autocast_failures:
                        autocast_failures.append(algo)
                elif autocast_blocks:  # OSRL's step under bfloat16 autocast: a second reference
                    entry["osrl_autocast_bfloat16"] = summarise(autocast_blocks)
                for p in args.precision:
                    ratio = osrl["ms_per_step"] / entry["ours"][p]["ms_per_step"]
                    entry["ours"][p]["ratio"] = round(ratio, 3)
                    if autocast_blocks and not failed:
                        ratio_ac = (entry["osrl_autocast_bfloat16"]["ms_per_step"]
                                    / entry["ours"][p]["ms_per_step"])
                        entry["ours"][p]["ratio_vs_osrl_autocast"] = round(ratio_ac, 3)
                        autocast_ratios[p].append(ratio_ac)
                    ratios[p].append(ratio)
                    if p == args.precision[0]:
                        ratios_by_threads.setdefault(f"threads_{threads}", []).append(ratio)
            per_algo[algo] = entry
            del ours
        results[f"threads_{threads}"] = per_algo
    if worker is not None:
        machine["osrl_torch"] = worker.torch_version
        worker.close()
    cdt_ratios = time_cdt(args, python, results) if args.cdt else []
    machine["load_average_end"] = list(os.getloadavg())

    summary: dict[str, Any] = {"target_ratio": TARGET_RATIO, "headline_precision": args.precision[0]}
    if worker is not None:
        summary["ratio_min"] = round(min(ratios[args.precision[0]]), 3)
        summary["ratio_min_by_precision"] = {p: round(min(r), 3) for p, r in ratios.items()}
        summary["ratio_min_by_threads"] = {t: round(min(r), 3) for t, r in ratios_by_threads.items()}
        summary["meets_target"] = summary["ratio_min"] >= TARGET_RATIO
        # the largest ratio_min that our step's matrix products allow on this machine
        summary["ratio_ceiling_min"] = round(min(ceilings), 3)
        if args.osrl_autocast:  # over the algorithms whose OSRL step ran under autocast
            summary["ratio_min_vs_osrl_autocast_by_precision"] = {
                p: round(min(r), 3) if r else None for p, r in autocast_ratios.items()}
            summary["osrl_autocast_failed"] = autocast_failures
    else:
        summary["ratio_min"] = None
        summary["note"] = "OSRL not measured: pass --osrl-venv or --install-osrl"
    if cdt_ratios:  # not part of ratio_min, which is the four algorithms of the target
        summary["cdt_ratio_min"] = round(min(cdt_ratios), 3)
    report = {
        "benchmark": "train_throughput",
        "config": {**config, "blocks": args.blocks, "steps_per_block": args.steps},
        "results": results,
        "machine": machine,
        "summary": summary,
    }
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
