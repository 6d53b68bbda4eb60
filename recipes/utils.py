"""Factories shared by the recipes. The training loops live in the recipe files themselves."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torch.utils.tensorboard import SummaryWriter
from torchrl.data import RandomSampler, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from torchrl_cpf.data.dsrl_hdf5 import read_dsrl_hdf5, write_dsrl_hdf5  # noqa: E402
from torchrl_cpf.data.generate_dataset import generate_dataset  # noqa: E402
from torchrl_cpf.envs.make_env import make_env  # noqa: E402
from torchrl_cpf.envs.task_defaults import task_defaults  # noqa: E402
from torchrl_cpf.evaluation.results_table import config_hash  # noqa: E402
from torchrl_cpf.objectives.bcq_loss import BCQLoss  # noqa: E402
from torchrl_cpf.objectives.bear_loss import BEARLoss  # noqa: E402

EXPLORATION = {"random": ExplorationType.RANDOM, "deterministic": ExplorationType.DETERMINISTIC}


def plain(cfg: DictConfig | dict) -> dict:
    """A resolved plain-dict copy of a config node."""
    return OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)


# ------------------------------------------------------------------------------------ data
def dataset_spec(cfg: DictConfig) -> dict:
    """What identifies the dataset: an explicit file, or the generator's settings."""
    if cfg.dataset.path:
        return {"path": str(Path(cfg.dataset.path).resolve())}
    return {"task": cfg.task, "episodes": cfg.dataset.episodes, "seed": cfg.dataset.seed,
            "max_steps": cfg.dataset.max_steps}


def ensure_dataset(cfg: DictConfig) -> Path:
    """The dataset file: ``dataset.path`` if given, else generated once and cached in ``dir``."""
    if cfg.dataset.path:
        path = Path(cfg.dataset.path)
        if not path.exists():
            raise FileNotFoundError(f"dataset.path={path} does not exist")
        return path
    suffix = "" if cfg.dataset.max_steps is None else f"_{cfg.dataset.max_steps}steps"
    path = Path(cfg.dataset.dir) / f"{cfg.task}_{cfg.dataset.episodes}ep_seed{cfg.dataset.seed}{suffix}.hdf5"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        data = generate_dataset(cfg.task, cfg.dataset.episodes, cfg.dataset.seed,
                                workers=cfg.dataset.workers, max_steps=cfg.dataset.max_steps)
        write_dsrl_hdf5(path, data, attrs={"task": cfg.task, "seed": cfg.dataset.seed},
                        compression="gzip")
    return path


def load_replay_buffer(path: Path, task: str, batch_size: int) -> TensorDictReplayBuffer:
    """The offline dataset as a replay buffer sampling ``batch_size`` transitions."""
    buffer = read_dsrl_hdf5(path, task=task, sampler=RandomSampler(), batch_size=batch_size)
    return buffer


# ------------------------------------------------------------------------------------ stages
def stage_dir(cfg: DictConfig, stage: str, spec: dict) -> Path:
    """``artifacts/<stage>/<hash of spec>/``, with the spec written next to the outputs."""
    directory = Path(cfg.artifacts) / stage / config_hash(spec)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "spec.json").write_text(json.dumps(spec, indent=1, sort_keys=True))
    return directory


def base_spec(cfg: DictConfig) -> dict:
    return {"dataset": dataset_spec(cfg), "base": plain(cfg.base), "seed": cfg.seed,
            "steps": cfg.profile.base_steps, "eval_every": cfg.profile.base_eval_every,
            "eval_episodes": cfg.profile.base_eval_episodes}


def make_base_loss(cfg: DictConfig, observation_dim: int, action_dim: int):  # noqa: ANN201
    """BCQLoss or BEARLoss (Lagrangian per ``base.lagrangian``) from the ``base`` config."""
    b = cfg.base
    common = dict(lagrangian=b.lagrangian, hidden_sizes=tuple(b.hidden_sizes),
                  vae_hidden_size=b.vae_hidden_size, num_qvalue_nets=b.num_qvalue_nets,
                  gamma=b.gamma, cost_limit=b.cost_limit, pid_gains=tuple(b.pid_gains),
                  episode_length=task_defaults(cfg.task).episode_length)
    if b.name in ("bcq", "bcql"):
        return BCQLoss.make(observation_dim, action_dim, phi=b.phi, num_samples=b.num_samples,
                            **common)
    if b.name in ("bear", "bearl"):
        return BEARLoss.make(observation_dim, action_dim, **common)
    raise ValueError(f"unknown base {b.name!r}; expected bcq, bear, bcql or bearl")


def load_base(cfg: DictConfig, which: str = "best"):  # noqa: ANN201
    """The trained base loss (networks inside) from the base stage's checkpoint."""
    from torchrl_cpf.utils.checkpoint_manager import CheckpointManager

    directory = stage_dir(cfg, "base", base_spec(cfg))
    manager = CheckpointManager(directory / "checkpoints")
    record = manager.best() if which == "best" else manager.latest()
    if record is None:
        raise FileNotFoundError(
            f"no trained base policy in {directory}; run recipes/train_base.py with the same "
            "task/base/dataset/seed/profile first"
        )
    defaults = task_defaults(cfg.task)
    loss = make_base_loss(cfg, defaults.obs_dim, defaults.action_dim)
    loss.load_state_dict(record["state"]["loss"])
    return loss, record


# ------------------------------------------------------------------------------------ envs
def make_eval_env(cfg: DictConfig, seed: int | None = None) -> EnvBase:
    """``evaluation.num_envs`` copies of the task in a SerialEnv (or the env itself)."""
    return make_env(cfg.task, seed=seed, num_envs=cfg.evaluation.num_envs)


def log_scalars(writer: SummaryWriter, prefix: str, values: dict[str, Any], step: int) -> None:
    """Every finite scalar in ``values`` to TensorBoard under ``prefix/``."""
    for key, value in values.items():
        if isinstance(value, TensorDictBase):
            continue
        if isinstance(value, torch.Tensor):
            if value.numel() != 1:
                continue
            value = value.item()
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            writer.add_scalar(f"{prefix}/{key}", value, step)
