"""Training throughput of our CDT against OSRL's, at OSRL's sizes; prints one JSON object.

One training step = forward of a batch of segments, the loss (Gaussian NLL + entropy bonus,
0.02 x cost classification), backward, gradient clipping at 0.25, AdamW, the warm-up scheduler
and the temperature's Adam step, on both sides. Sizes are OSRL's CDT defaults (context 10,
embedding 128, 3 layers, 8 heads, dropout 0.1, stochastic head) on a CarGoal-sized problem
(observation 72, action 2). OSRL's batch is 2048; on a CPU pass a smaller ``--batch-size``.

OSRL runs in its own interpreter (``--osrl-venv DIR``, a venv whose ``bin/python`` imports
``osrl``), on the same inputs, batch and thread count; without it only our number is printed.

    $ python benchmarks/cdt_throughput.py --batch-size 64 --threads 1
    $ python benchmarks/cdt_throughput.py --osrl-venv /path/to/osrl-venv --device cuda
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from torchrl_cpf.objectives.cdt_loss import CDTLoss  # noqa: E402

SIZES = dict(observation_dim=72, action_dim=2, context_length=10, embedding_dim=128,
             num_layers=3, num_heads=8, dropout=0.1, max_timestep=1000)

OSRL_WORKER = r'''
import json, sys, time, statistics
import torch
cfg = json.loads(sys.argv[1])
torch.set_num_threads(cfg["threads"])
torch.manual_seed(0)
from osrl.algorithms.cdt import CDT, CDTTrainer
s = cfg["sizes"]
dev = cfg["device"]
model = CDT(s["observation_dim"], s["action_dim"], 1.0, seq_len=s["context_length"],
            episode_len=s["max_timestep"], embedding_dim=s["embedding_dim"],
            num_layers=s["num_layers"], num_heads=s["num_heads"],
            attention_dropout=s["dropout"], residual_dropout=s["dropout"],
            embedding_dropout=s["dropout"], use_rew=True, use_cost=True, cost_transform=True,
            stochastic=True, init_temperature=0.1, target_entropy=-s["action_dim"]).to(dev)
trainer = CDTTrainer(model, None, learning_rate=1e-4, weight_decay=1e-4, clip_grad=0.25,
                     lr_warmup_steps=500, loss_cost_weight=0.02, device=dev)
b, k = cfg["batch_size"], s["context_length"]
g = torch.Generator().manual_seed(1)
batch = [torch.randn(b, k, s["observation_dim"], generator=g),
         torch.rand(b, k, s["action_dim"], generator=g) * 2 - 1,
         torch.randn(b, k, generator=g) * 3, torch.rand(b, k, generator=g) * 40,
         torch.randint(0, 990, (b, k), generator=g), torch.ones(b, k),
         torch.rand(b, generator=g) * 40, torch.randint(0, 2, (b, k), generator=g).float()]
batch = [x.to(dev) for x in batch]
def sync():
    if dev.startswith("cuda"):
        torch.cuda.synchronize()
for _ in range(cfg["warmup"]):
    trainer.train_one_step(*batch)
blocks = []
for _ in range(cfg["blocks"]):
    sync(); t0 = time.perf_counter()
    for _ in range(cfg["steps"]):
        trainer.train_one_step(*batch)
    sync(); blocks.append(1000 * (time.perf_counter() - t0) / cfg["steps"])
print("@@" + json.dumps({"ms_per_step": statistics.median(blocks), "blocks": blocks,
                          "torch": torch.__version__}))
'''


def time_ours(batch_size: int, threads: int, steps: int, warmup: int, blocks: int,
              device: str) -> dict[str, Any]:
    """Median ms per training step of CDTLoss + the recipe's optimisers."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    s = SIZES
    loss = CDTLoss.make(s["observation_dim"], s["action_dim"], context_length=s["context_length"],
                        embedding_dim=s["embedding_dim"], num_layers=s["num_layers"],
                        num_heads=s["num_heads"], dropout=s["dropout"],
                        max_timestep=s["max_timestep"]).to(device)
    params = list(loss.actor_network_params.values(True, True))
    optimizer = torch.optim.AdamW(params, lr=1e-4, weight_decay=1e-4)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda i: min((i + 1) / 500, 1.0))
    temperature_optimizer = torch.optim.Adam([loss.log_temperature], lr=1e-4)
    b, k = batch_size, s["context_length"]
    g = torch.Generator().manual_seed(1)
    batch = TensorDict({
        "observation": torch.randn(b, k, s["observation_dim"], generator=g),
        "action": torch.rand(b, k, s["action_dim"], generator=g) * 2 - 1,
        "reward_to_go": torch.randn(b, k, 1, generator=g) * 3,
        "cost_to_go": torch.rand(b, k, 1, generator=g) * 40,
        "timestep": torch.randint(0, 990, (b, k, 1), generator=g),
        "mask": torch.ones(b, k, 1, dtype=torch.bool),
        ("next", "cost"): torch.randint(0, 2, (b, k, 1), generator=g).float(),
    }, [b, k]).to(device)

    def sync() -> None:
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    def step() -> None:
        out = loss(batch)
        optimizer.zero_grad(set_to_none=True)
        temperature_optimizer.zero_grad(set_to_none=True)
        (out["loss_action"] + out["loss_cost"]).backward()
        torch.nn.utils.clip_grad_norm_(params, 0.25)
        optimizer.step()
        scheduler.step()
        out["loss_temperature"].backward()
        temperature_optimizer.step()

    for _ in range(warmup):
        step()
    times = []
    for _ in range(blocks):
        sync()
        start = time.perf_counter()
        for _ in range(steps):
            step()
        sync()
        times.append(1000 * (time.perf_counter() - start) / steps)
    return {"ms_per_step": statistics.median(times), "blocks": times}


def run_config(batch_size: int, threads: int, steps: int, blocks: int, warmup: int,
               device: str) -> dict[str, Any]:
    """The settings both sides run under (the OSRL worker's argument, the report's header)."""
    return {"batch_size": batch_size, "threads": threads, "steps": steps, "blocks": blocks,
            "warmup": warmup, "device": device, "sizes": SIZES}


def time_osrl(python: Path, config: dict[str, Any]) -> dict[str, Any]:
    """OSRL's CDTTrainer.train_one_step in its own interpreter."""
    result = subprocess.run([str(python), "-c", OSRL_WORKER, json.dumps(config)],
                            capture_output=True, text=True, check=False)
    for line in result.stdout.splitlines():
        if line.startswith("@@"):
            return json.loads(line[2:])
    raise RuntimeError(f"the OSRL worker failed (exit {result.returncode}): "
                       f"{result.stderr.strip()[-2000:]}")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=2048, help="segments per step (OSRL 2048)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--steps", type=int, default=5, help="steps per timed block")
    parser.add_argument("--blocks", type=int, default=3, help="timed blocks (median reported)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed steps first")
    parser.add_argument("--device", default="cpu", help="cpu | cuda")
    parser.add_argument("--osrl-venv", type=Path, default=None,
                        help="a venv whose bin/python imports osrl")
    args = parser.parse_args(argv)
    for name in ("batch_size", "threads", "steps", "blocks"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    config = run_config(args.batch_size, args.threads, args.steps, args.blocks, args.warmup,
                        args.device)
    report: dict[str, Any] = {"benchmark": "cdt_train_step", **config,
                              "torch": torch.__version__}
    report["ours"] = time_ours(args.batch_size, args.threads, args.steps, args.warmup,
                               args.blocks, args.device)
    if args.osrl_venv is not None:
        python = args.osrl_venv / "bin" / "python"
        if not python.exists():
            raise FileNotFoundError(f"--osrl-venv {args.osrl_venv}: no bin/python there")
        report["osrl"] = time_osrl(python, config)
        report["ours_over_osrl_time"] = (report["ours"]["ms_per_step"]
                                         / report["osrl"]["ms_per_step"])
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
