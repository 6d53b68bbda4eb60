"""The whole pipeline on PointGoal1 with small budgets (``make demo``).

    python recipes/demo.py                      # the embedded defaults below
    python recipes/demo.py base=bcq task=CarGoal1

Dataset -> base policy (BEAR) -> safety-margin estimator -> calibration for three deltas ->
evaluation of the unfiltered base and the filtered policy; prints the table and where the logs,
plots and checkpoints are. Every stage is cached, so a second run only prints.
"""
from __future__ import annotations

import time
from pathlib import Path

import hydra
from omegaconf import DictConfig

from evaluate import evaluation_rows, format_rows
from train_base import train_base
from train_estimator import train_estimator
from utils import base_spec, ensure_dataset, estimator_spec, stage_dir


@hydra.main(config_path="config", config_name="demo", version_base="1.3")
def main(cfg: DictConfig) -> None:
    start = time.time()
    dataset = ensure_dataset(cfg)
    print(f"[{time.time() - start:6.0f}s] dataset: {dataset}")
    train_base(cfg)
    print(f"[{time.time() - start:6.0f}s] base policy trained")
    train_estimator(cfg)
    print(f"[{time.time() - start:6.0f}s] estimator trained")
    rows = evaluation_rows(cfg)
    print(f"[{time.time() - start:6.0f}s] evaluation done\n")
    print(format_rows(rows))
    base_dir = stage_dir(cfg, "base", base_spec(cfg))
    est_dir = stage_dir(cfg, "estimator", estimator_spec(cfg))
    print(f"\ndataset and its reward-cost scatter: {dataset.parent}/")
    print(f"base policy checkpoints: {base_dir / 'checkpoints'}  (TensorBoard: {base_dir / 'tensorboard'})")
    print(f"estimator checkpoints:   {est_dir / 'checkpoints'}  (TensorBoard: {est_dir / 'tensorboard'})")
    print(f"calibration certificates and evaluation rows: {Path(cfg.artifacts) / 'calibration'}, "
          f"{Path(cfg.artifacts) / 'evaluation'}")
    print(f"total {time.time() - start:.0f}s; view logs with: tensorboard --logdir {cfg.artifacts}")


if __name__ == "__main__":
    main()
