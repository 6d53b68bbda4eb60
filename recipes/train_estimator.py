"""Pre-train the safety-margin estimator on the offline dataset (paper Sec. IV-A).

    python recipes/train_estimator.py task=PointGoal1 profile=cpu

L = L_reg + alpha_L * L_bce on (s, a) -> z(s') = o_h(s') - m_h, with o_h(s') the closest reading
over the next ``estimator.lookahead`` steps (torchrl_cpf.data.safety_lookahead). A held-out 5% of the dataset
gives the validation loss and the recall/precision of {d > 0} against c = 1 at every checkpoint;
``best.pt`` is the checkpoint of lowest validation loss. Resumes after a kill.
"""
from __future__ import annotations

import hydra
import torch
from omegaconf import DictConfig
from torch.utils.tensorboard import SummaryWriter
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from tqdm.auto import trange

from utils import (ensure_dataset, estimator_spec, finished_run, log_scalars, make_estimator,
                   stage_dir, stage_lock)
from torchrl_cpf.data.dsrl_hdf5 import read_dsrl_hdf5
from torchrl_cpf.data.safety_lookahead import lookahead_next_observation
from torchrl_cpf.objectives.safety_margin_loss import SafetyMarginLoss
from torchrl_cpf.utils.checkpoint_manager import CheckpointManager


def train_estimator(cfg: DictConfig, keep_last: int = 2) -> float:
    """Train (or resume, or skip if finished) the estimator; returns -best validation loss.

    ``keep_last``: numbered checkpoints kept (recipes/inaccurate_estimator.py keeps them all).
    """
    with stage_lock(stage_dir(cfg, "estimator", estimator_spec(cfg)), f"estimator {cfg.task}"):
        return _train_estimator(cfg, keep_last)


def _train_estimator(cfg: DictConfig, keep_last: int = 2) -> float:
    """The body of :func:`train_estimator`, under its stage lock."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    out = stage_dir(cfg, "estimator", estimator_spec(cfg))
    manager = CheckpointManager(out / "checkpoints", keep_last=keep_last)
    last = manager.latest()
    done = finished_run(manager, last, cfg.profile.estimator_steps, f"estimator {cfg.task}")
    if done is not None:
        return done
    data = read_dsrl_hdf5(ensure_dataset(cfg), task=cfg.task)[:]
    estimator = make_estimator(cfg)
    target = ("next", "observation")
    if (horizon := int(cfg.estimator.get("lookahead", 1))) > 1:  # before the shuffle: time order
        target = ("next", "lookahead_observation")
        data.set(target, lookahead_next_observation(data, horizon, estimator.safety_indices))
    perm = torch.randperm(len(data), generator=torch.Generator().manual_seed(cfg.seed))
    n_val = max(1, len(data) // 20)
    val, train = data[perm[:n_val]], data[perm[n_val:]]
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(len(train)), sampler=RandomSampler(),
                                    batch_size=cfg.estimator.batch_size)
    buffer.extend(train)
    if cfg.estimator.normalize_inputs:
        estimator.fit_input_normalization(train["observation"])
    if (bound := cfg.estimator.get("max_change")) == "auto":
        bound = estimator.fit_max_change(train["observation"], train[target])
    elif bound is not None:
        estimator.set_max_change(float(bound))
    print(f"estimator heads: {estimator.heads}, max change per step: {bound}")
    loss = SafetyMarginLoss(estimator, alpha_bce=cfg.estimator.alpha_bce)
    loss.set_keys(next_observation=target)
    optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.estimator.lr)
    start = 0
    if last is not None:
        estimator.load_state_dict(last["state"]["estimator"])
        optimizer.load_state_dict(last["state"]["optimizer"])
        torch.set_rng_state(last["state"]["rng"])
        start = last["step"]
        print(f"resuming from checkpoint step {start} ({manager.directory})", flush=True)
    writer = SummaryWriter(out / "tensorboard")
    steps, every = cfg.profile.estimator_steps, cfg.estimator.checkpoint_every
    for step in trange(start, steps, desc=f"estimator {cfg.task}", initial=start, total=steps):
        losses = loss(buffer.sample())
        total = losses["loss_regression"] + losses["loss_bce"]
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        if step % 100 == 0:
            log_scalars(writer, "train", dict(losses.items()), step)
        if (step + 1) % every == 0 or step + 1 == steps:
            with torch.no_grad():
                v = loss(val)
            metrics = {k: float(x) for k, x in v.items() if x.numel() == 1}
            log_scalars(writer, "validation", metrics, step + 1)
            state = {"estimator": estimator.state_dict(), "optimizer": optimizer.state_dict(),
                     "rng": torch.get_rng_state(), "validation": metrics}
            val_loss = metrics["loss_regression"] + metrics["loss_bce"]
            manager.save(step + 1, state, metric=-val_loss)  # best = lowest validation loss
            print(f"step {step + 1}: " + " ".join(f"{k}={x:.4g}" for k, x in metrics.items()))
    best = manager.best()
    print(f"best estimator: step {best['step']} ({out})")
    return float(best["metric"])


@hydra.main(config_path="config", config_name="pipeline", version_base="1.3")
def main(cfg: DictConfig) -> float:
    return train_estimator(cfg)


if __name__ == "__main__":
    main()
