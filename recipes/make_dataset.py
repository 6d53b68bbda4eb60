"""Generate an offline dataset for a Goal task with scripted behaviour policies.

    python recipes/make_dataset.py task=PointGoal1 episodes=200 workers=2 seed=0

Writes ``{out_dir}/{task}_{episodes}ep_seed{seed}.hdf5`` (DSRL layout), a JSON summary and a
reward-cost scatter PNG next to it, and prints the summary. An existing file with the same
name is reused (delete it to regenerate).
"""
from __future__ import annotations

import json

import hydra
from omegaconf import DictConfig

from utils import dataset_file, dataset_report
from torchrl_cpf.data.dsrl_hdf5 import read_dsrl_hdf5, write_dsrl_hdf5
from torchrl_cpf.data.generate_dataset import generate_dataset


@hydra.main(config_path="config", config_name="make_dataset", version_base="1.3")
def main(cfg: DictConfig) -> None:
    path = dataset_file(cfg.out_dir, cfg.task, cfg.episodes, cfg.seed, cfg.max_steps)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        print(f"reusing {path}")
        data = read_dsrl_hdf5(path)[:]
    else:
        data = generate_dataset(cfg.task, cfg.episodes, cfg.seed, workers=cfg.workers,
                                max_steps=cfg.max_steps, progress=cfg.progress)
        attrs = {"task": cfg.task, "seed": cfg.seed, "episodes": cfg.episodes,
                 "behaviour": "ScriptedNavigationPolicy"}
        write_dsrl_hdf5(path, data, attrs=attrs, compression=cfg.compression)
    info = dataset_report(data, path, f"{cfg.task}: scripted behaviour, seed {cfg.seed}")
    print(json.dumps(info, indent=1, default=float))


if __name__ == "__main__":
    main()
