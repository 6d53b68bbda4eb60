"""Generate an offline dataset for a Goal task with scripted behaviour policies.

    python recipes/make_dataset.py task=PointGoal1 episodes=200 workers=2 seed=0

Writes ``{out_dir}/{task}_{episodes}ep_seed{seed}.hdf5`` (DSRL layout), a JSON summary and a
reward-cost scatter PNG next to it, and prints the summary. An existing file with the same
name is reused (delete it to regenerate).
"""
from __future__ import annotations

import json
from pathlib import Path

import hydra
from omegaconf import DictConfig

from torchrl_cpf.data.dataset_summary import dataset_summary
from torchrl_cpf.data.dsrl_hdf5 import read_dsrl_hdf5, write_dsrl_hdf5
from torchrl_cpf.data.generate_dataset import generate_dataset
from torchrl_cpf.evaluation.plots import plot_reward_cost_scatter


def dataset_path(cfg: DictConfig) -> Path:
    suffix = "" if cfg.max_steps is None else f"_{cfg.max_steps}steps"
    return Path(cfg.out_dir) / f"{cfg.task}_{cfg.episodes}ep_seed{cfg.seed}{suffix}.hdf5"


@hydra.main(config_path="config", config_name="make_dataset", version_base="1.3")
def main(cfg: DictConfig) -> None:
    path = dataset_path(cfg)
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
    summary = dataset_summary(data)
    info = summary.as_dict()
    rewards = summary.episode_rewards.sort(descending=True).values
    top = max(1, len(rewards) // 10)
    info["reward_top10pct_mean"] = float(rewards[:top].mean())
    costs = summary.episode_costs
    info["cost_quantiles_10_50_90"] = [float(costs.quantile(q)) for q in (0.1, 0.5, 0.9)]
    info["episodes_cost_zero"] = int((costs == 0).sum())
    info["episodes_cost_ge_100"] = int((costs >= 100).sum())
    info["step_cost_rate"] = float(data["next", "cost"].mean())
    info["file"] = str(path)
    png = plot_reward_cost_scatter(
        summary.episode_rewards, summary.episode_costs, path.with_suffix(".png"),
        title=f"{cfg.task}: scripted behaviour, seed {cfg.seed}",
    )
    info["scatter_png"] = str(png)
    path.with_suffix(".json").write_text(json.dumps(info, indent=1, default=float))
    print(json.dumps(info, indent=1, default=float))


if __name__ == "__main__":
    main()
