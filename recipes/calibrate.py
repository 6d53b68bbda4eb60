"""Calibrate the estimator's logit bias for each threshold delta (paper Sec. IV-C, eqs. 6-8).

    python recipes/calibrate.py task=PointGoal1 'calibration.deltas=[0.02,0.04,0.08]'

Margins over the whole dataset are computed once; each delta is then an exact search over the
sorted breakpoints (milliseconds). Prints every certificate and caches them by config hash.
"""
from __future__ import annotations

import json

import hydra
from omegaconf import DictConfig

from utils import calibrated_biases, load_estimator


@hydra.main(config_path="config", config_name="pipeline", version_base="1.3")
def main(cfg: DictConfig) -> None:
    estimator, _ = load_estimator(cfg)
    for delta, cert in calibrated_biases(cfg, estimator).items():
        print(f"delta = {delta}")
        print(json.dumps(cert, indent=1, default=float))


if __name__ == "__main__":
    main()
