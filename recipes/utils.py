"""Factories shared by the recipes. The training loops live in the recipe files themselves."""
from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

# Bitwise-reproducible MKL on CPU (conditional numerical reproducibility). Without it the first
# evaluation of a process computed the actor's loc 1 ulp differently from later ones with the
# same seed, and the filter turned that into different episodes (docs/decisions.md,
# "Reproducibility"); ~10-15% slower matrix products. MKL reads it at its first call, so it
# must be set before any computation; an MKL_CBWR already in the environment wins.
os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")

import torch  # noqa: E402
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


def dataset_file(directory: str, task: str, episodes: int, seed: int, max_steps: int | None) -> Path:
    """Where a generated dataset lives (shared by make_dataset.py and the pipeline)."""
    suffix = "" if max_steps is None else f"_{max_steps}steps"
    return Path(directory) / f"{task}_{episodes}ep_seed{seed}{suffix}.hdf5"


def ensure_dataset(cfg: DictConfig) -> Path:
    """The dataset file: ``dataset.path`` if given, else generated once and cached in ``dir``."""
    if cfg.dataset.path:
        path = Path(cfg.dataset.path)
        if not path.exists():
            raise FileNotFoundError(f"dataset.path={path} does not exist")
        return path
    d = cfg.dataset
    path = dataset_file(d.dir, cfg.task, d.episodes, d.seed, d.max_steps)
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        data = generate_dataset(cfg.task, cfg.dataset.episodes, cfg.dataset.seed,
                                workers=cfg.dataset.workers, max_steps=cfg.dataset.max_steps)
        write_dsrl_hdf5(path, data, attrs={"task": cfg.task, "seed": cfg.dataset.seed},
                        compression="gzip")
        dataset_report(data, path, f"{cfg.task}: scripted behaviour, seed {cfg.dataset.seed}")
    return path


def dataset_report(data: TensorDictBase, path: Path, title: str) -> dict:
    """Summary JSON and reward-cost scatter PNG next to the dataset file; returns the summary."""
    from torchrl_cpf.data.dataset_summary import dataset_summary
    from torchrl_cpf.evaluation.plots import plot_reward_cost_scatter

    summary = dataset_summary(data)
    info = summary.as_dict()
    rewards = summary.episode_rewards.sort(descending=True).values
    info["reward_top10pct_mean"] = float(rewards[: max(1, len(rewards) // 10)].mean())
    costs = summary.episode_costs
    info["cost_quantiles_10_50_90"] = [float(costs.quantile(q)) for q in (0.1, 0.5, 0.9)]
    info["episodes_cost_zero"] = int((costs == 0).sum())
    info["episodes_cost_ge_100"] = int((costs >= 100).sum())
    info["step_cost_rate"] = float(data["next", "cost"].mean())
    info["file"] = str(path)
    png = plot_reward_cost_scatter(summary.episode_rewards, costs, path.with_suffix(".png"),
                                   title=title)
    info["scatter_png"] = str(png)
    path.with_suffix(".json").write_text(json.dumps(info, indent=1, default=float))
    return info


def load_replay_buffer(path: Path, task: str, batch_size: int) -> TensorDictReplayBuffer:
    """The offline dataset as a replay buffer sampling ``batch_size`` transitions."""
    return read_dsrl_hdf5(path, task=task, sampler=RandomSampler(), batch_size=batch_size)


# ------------------------------------------------------------------------------------ stages
def stage_dir(cfg: DictConfig, stage: str, spec: dict) -> Path:
    """``artifacts/<stage>/<hash of spec>/``, with the spec written next to the outputs."""
    directory = Path(cfg.artifacts) / stage / config_hash(spec)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "spec.json").write_text(json.dumps(spec, indent=1, sort_keys=True))
    return directory


def stage_lock(directory: Path, what: str):  # noqa: ANN201
    """Hold the stage directory's lock while training it (``torchrl_cpf.utils.file_lock``): a
    concurrent run of the same stage waits, then finds it finished."""
    from torchrl_cpf.utils.file_lock import file_lock

    return file_lock(directory / ".lock",
                     f"{what}: another process is training {directory}; waiting for it")


def stage_checkpoint(cfg: DictConfig, stage: str, spec: dict, which: str, hint: str) -> dict:
    """The ``best`` (or ``latest``) checkpoint record of a stage, or a clear error with ``hint``."""
    from torchrl_cpf.utils.checkpoint_manager import CheckpointManager

    directory = stage_dir(cfg, stage, spec)
    manager = CheckpointManager(directory / "checkpoints")
    record = manager.best() if which == "best" else manager.latest()
    if record is None:
        raise FileNotFoundError(f"no trained {stage} in {directory}; {hint}")
    return record


def finished_run(manager, last: dict | None, total_steps: int,  # noqa: ANN001
                 what: str) -> float | None:
    """The best checkpoint's metric of a run whose newest checkpoint ``last`` (the recipe's
    ``manager.latest()``, which it also resumes from) is at ``total_steps`` or beyond (nothing
    left to train), else ``None``. A recipe returns it before it loads data, builds networks,
    opens a TensorBoard writer or an evaluation env for a finished run."""
    if last is None or last["step"] < total_steps:
        return None
    best = manager.best()
    if best is None or best["metric"] is None:
        return None
    print(f"{what}: finished at step {last['step']}; best checkpoint step {best['step']} "
          f"metric {best['metric']:.2f} ({manager.directory})", flush=True)
    return float(best["metric"])


# base settings added after artefacts existed: their null (the earlier behaviour) is left out
# of the stage hash, so those artefacts and Table I's rows keep their hash
_HASH_NEUTRAL_NULLS = ("alpha_lr",  # BEAR's log_alpha in the Adam (before session 23)
                       "matmul_dtype")  # float32 products (before session 24)
MATMUL_DTYPES = {None: None, "bfloat16": torch.bfloat16}  # base.matmul_dtype


def base_spec(cfg: DictConfig) -> dict:
    base = plain(cfg.base)
    for key in _HASH_NEUTRAL_NULLS:
        if key in base and base[key] is None:
            del base[key]
    return {"dataset": dataset_spec(cfg), "base": base, "seed": cfg.seed,
            "steps": cfg.profile.base_steps, "eval_every": cfg.profile.base_eval_every,
            "eval_episodes": cfg.profile.base_eval_episodes}


def base_matmul_dtype(cfg: DictConfig) -> torch.dtype | None:
    """``base.matmul_dtype`` as a dtype (``None``: float32 products)."""
    name = cfg.base.get("matmul_dtype")
    if name not in MATMUL_DTYPES:
        raise ValueError(f"base.matmul_dtype must be null (float32 products) or bfloat16, "
                         f"got {name!r}")
    return MATMUL_DTYPES[name]


def make_base_loss(cfg: DictConfig, observation_dim: int, action_dim: int,  # noqa: ANN201
                   deploy: bool = False):
    """BCQLoss or BEARLoss (Lagrangian per ``base.lagrangian``) from the ``base`` config.

    ``base.matmul_dtype`` is a training setting: the weights are float32 either way, and with
    ``deploy=True`` (the trained policy, :func:`load_base`) the products are float32 too, so
    the filter's grids and its float32/float64 bounds see the network they bound."""
    b = cfg.base
    common = dict(lagrangian=b.lagrangian, hidden_sizes=tuple(b.hidden_sizes),
                  vae_hidden_size=b.vae_hidden_size, num_qvalue_nets=b.num_qvalue_nets,
                  gamma=b.gamma, cost_limit=b.cost_limit, pid_gains=tuple(b.pid_gains),
                  episode_length=task_defaults(cfg.task).episode_length,
                  reward_scale=b.get("reward_scale", 1.0),
                  cost_ensemble=b.get("cost_ensemble", "min"),
                  matmul_dtype=None if deploy else base_matmul_dtype(cfg))
    if b.name in ("bcq", "bcql"):
        return BCQLoss.make(observation_dim, action_dim, phi=b.phi, num_samples=b.num_samples,
                            **common)
    if b.name in ("bear", "bearl"):
        return BEARLoss.make(observation_dim, action_dim, **common)
    raise ValueError(f"unknown base {b.name!r}; expected bcq, bear, bcql or bearl")


def make_base_optimizers(cfg: DictConfig, loss: torch.nn.Module) -> list[torch.optim.Optimizer]:
    """Adam (``base.lr``) over the base loss's parameters, except BEAR's dual variable
    ``log_alpha`` where ``base.alpha_lr`` is set: that one gets plain SGD of that step size,
    which on :class:`BEARLoss`'s ``loss_alpha`` is OSRL's dual-ascent update (the training loop
    clips it to ``log_alpha_bounds`` after each step, as OSRL does)."""
    alpha_lr = cfg.base.get("alpha_lr")
    dual = getattr(loss, "log_alpha", None) if alpha_lr is not None else None
    if dual is None:
        return [torch.optim.Adam(loss.parameters(), lr=cfg.base.lr)]
    rest = [p for p in loss.parameters() if p is not dual]
    return [torch.optim.Adam(rest, lr=cfg.base.lr), torch.optim.SGD([dual], lr=float(alpha_lr))]


def load_base(cfg: DictConfig, which: str = "best"):  # noqa: ANN201
    """The trained base loss (networks inside) from the base stage's checkpoint."""
    record = stage_checkpoint(cfg, "base", base_spec(cfg), which,
                              "run recipes/train_base.py with the same "
                              "task/base/dataset/seed/profile first")
    defaults = task_defaults(cfg.task)
    loss = make_base_loss(cfg, defaults.obs_dim, defaults.action_dim, deploy=True)
    loss.load_state_dict(record["state"]["loss"])
    return loss, record


# ------------------------------------------------------------------------------------ envs
def eval_num_envs(cfg: DictConfig, episodes: int | None = None) -> int:
    """``evaluation.num_envs``, but no more than ``episodes`` when given."""
    if episodes is None:
        return int(cfg.evaluation.num_envs)
    return max(1, min(int(cfg.evaluation.num_envs), int(episodes)))


def make_eval_env(cfg: DictConfig, seed: int | None = None,
                  episodes: int | None = None) -> EnvBase:
    """``evaluation.num_envs`` copies of the task in a SerialEnv / ParallelEnv (or the env);
    no more copies than ``episodes`` when given (the extra rows would run unused episodes)."""
    return make_env(cfg.task, seed=seed, num_envs=eval_num_envs(cfg, episodes),
                    parallel=bool(cfg.evaluation.get("parallel", False)))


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


@functools.lru_cache(maxsize=None)
def task_layout(task: str):  # noqa: ANN201
    """The task's ``ObservationLayout``, read once per process from a built env."""
    from torchrl_cpf.envs.safety_goal_env import SafetyGoalEnv

    env = SafetyGoalEnv(task)
    layout = env.layout
    env.close()
    return layout


# ------------------------------------------------------------------------------------ estimator
def evaluation_spec(cfg: DictConfig) -> dict:
    """The evaluation settings that change a row's result (how the envs run, serial or
    parallel, and which rows are wanted, do not)."""
    return {k: v for k, v in plain(cfg.evaluation).items() if k not in ("parallel", "filtered")}


def estimator_spec(cfg: DictConfig) -> dict:
    return {"dataset": dataset_spec(cfg), "estimator": plain(cfg.estimator), "seed": cfg.seed,
            "task": cfg.task, "steps": cfg.profile.estimator_steps}


def make_estimator(cfg: DictConfig):  # noqa: ANN201
    """A fresh SafetyMarginEstimator on the task's safety components (by layout name)."""
    from torchrl_cpf.modules.safety_margin_estimator import (
        HAZARD_ENTRY_CLOSENESS,
        SafetyMarginEstimator,
    )

    defaults = task_defaults(cfg.task)
    layout = task_layout(cfg.task)
    components = list(defaults.safety_components)
    indices = layout.indices(components)
    sizes = [len(layout.indices(name)) for name in components]
    margin = HAZARD_ENTRY_CLOSENESS if cfg.estimator.margin is None else cfg.estimator.margin
    return SafetyMarginEstimator(defaults.obs_dim, defaults.action_dim, indices, margin,
                                 hidden_sizes=tuple(cfg.estimator.hidden_sizes),
                                 residual=bool(cfg.estimator.get("residual", False)),
                                 heads=cfg.estimator.get("heads", "bins"),
                                 component_sizes=sizes)


def load_estimator(cfg: DictConfig, which: str = "best"):  # noqa: ANN201
    """The trained estimator (``best`` = lowest validation loss, or ``latest``)."""
    record = stage_checkpoint(cfg, "estimator", estimator_spec(cfg), which,
                              "run recipes/train_estimator.py with the same "
                              "task/dataset/estimator/seed/profile first")
    estimator = make_estimator(cfg)
    estimator.load_state_dict(record["state"]["estimator"])
    return estimator, record


def calibration_parameters(cfg: DictConfig) -> tuple[float, float]:
    """(epsilon, W_bar numerator): the config's, or the task's defaults from the paper."""
    defaults = task_defaults(cfg.task)
    eps = defaults.epsilon if cfg.calibration.epsilon is None else cfg.calibration.epsilon
    num = (defaults.w_bar_numerator if cfg.calibration.w_bar_numerator is None
           else cfg.calibration.w_bar_numerator)
    return float(eps), float(num)


def make_calibrator(cfg: DictConfig, estimator, buffer):  # noqa: ANN001, ANN201
    from torchrl_cpf.objectives.posterior_calibrator import PosteriorCalibrator

    epsilon, numerator = calibration_parameters(cfg)
    return PosteriorCalibrator(estimator, buffer, epsilon=epsilon, w_bar_numerator=numerator,
                               xi=cfg.calibration.xi, chunk_size=cfg.calibration.chunk_size)


# ------------------------------------------------------------------------------------ filter
def make_filtered_policy(cfg: DictConfig, base_loss, estimator):  # noqa: ANN001, ANN201
    """The deployed policy of eq. (3): the base policy filtered by the calibrated estimator."""
    from tensordict.nn import TensorDictSequential

    from torchrl_cpf.modules.cpf_filter import CPFFilter
    from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
    from torchrl_cpf.modules.latent_grid_candidates import LatentGridCandidates

    action_dim = task_defaults(cfg.task).action_dim
    kind = infeasible_action(cfg)
    latent = cfg.base.name not in ("bear", "bearl")
    options = filter_options(cfg, latent)
    if not latent:
        candidates = GaussianGridCandidates(action_dim, half_width=cfg.filter.gaussian_half_width,
                                            step=cfg.filter.gaussian_step)
        modules = [base_loss.actor, CPFFilter(candidates, estimator, **options)]
    else:  # the latent grid reads the observation only
        candidates = LatentGridCandidates(base_loss.actor,
                                          points_per_axis=cfg.filter.latent_points_per_axis,
                                          native=options["native"])
        modules = [CPFFilter(candidates, estimator, **options)]
    if kind == "retreat":
        from torchrl_cpf.modules.hazard_retreat_action import HazardRetreatAction

        modules.append(HazardRetreatAction.for_task(cfg.task, task_layout(cfg.task)))
    elif kind == "escape":
        from torchrl_cpf.modules.hazard_escape_action import HazardEscapeAction

        modules.append(HazardEscapeAction.for_task(cfg.task, task_layout(cfg.task)))
    return modules[0] if len(modules) == 1 else TensorDictSequential(*modules)


def filter_options(cfg: DictConfig, latent: bool) -> dict:
    """``CPFFilter``'s keyword arguments from ``cfg.filter`` and ``cfg.evaluation``; ``latent``:
    for BCQ's latent grid (its own first-round draws and accept-rate samples: a candidate is a
    decoder, a perturbation and an estimator pass there, one estimator row on BEAR's grid)."""
    prefix = "latent_" if latent else ""
    draws = cfg.filter.get(f"{prefix}draws_per_round", None)
    options = dict(fast=cfg.evaluation.fast_filter,
                   least_unsafe_fallback=infeasible_action(cfg) == "least_unsafe",
                   accept_rate_samples=int(cfg.filter.get(f"{prefix}accept_rate_samples",
                                                          cfg.filter.get("accept_rate_samples", 0))),
                   random_fallback=cfg.filter.get("random_fallback", "search"),
                   concentrated_draws=cfg.filter.get("concentrated_draws", 0.5),
                   compile=bool(cfg.filter.get("compile", False)),
                   native=bool(cfg.filter.get("native", True)))
    if draws is not None:
        options["draws_per_round"] = tuple(int(k) for k in draws)
    return options


INFEASIBLE_ACTIONS = ("default", "least_unsafe", "retreat", "escape")


def infeasible_action(cfg: DictConfig) -> str:
    """``filter.infeasible_action``, checked: default | least_unsafe | retreat | escape."""
    kind = cfg.filter.get("infeasible_action", "default")
    if kind not in INFEASIBLE_ACTIONS:
        raise ValueError(f"filter.infeasible_action must be one of {INFEASIBLE_ACTIONS}, got {kind!r}")
    return kind


def make_filtered_env(cfg: DictConfig, seed: int | None = None,
                      episodes: int | None = None) -> EnvBase:
    """The evaluation env with the task's default action swapped in where the filter is empty."""
    from torchrl_cpf.envs.default_action_transform import DefaultActionTransform

    from torchrl_cpf.modules.cpf_filter import LEAST_UNSAFE_ACTION_KEY
    from torchrl_cpf.modules.hazard_retreat_action import FALLBACK_ACTION_KEY

    env = make_eval_env(cfg, seed=seed, episodes=episodes)
    fallback = {"default": None, "least_unsafe": LEAST_UNSAFE_ACTION_KEY,
                "retreat": FALLBACK_ACTION_KEY, "escape": FALLBACK_ACTION_KEY}[infeasible_action(cfg)]
    return env.append_transform(
        DefaultActionTransform(task_defaults(cfg.task).default_action_tensor(),
                               fallback_key=fallback)
    )


def deltas(cfg: DictConfig) -> list[float]:
    """``[cfg.delta]`` when given on the command line, else ``calibration.deltas``."""
    return [float(cfg.delta)] if cfg.delta is not None else [float(d) for d in cfg.calibration.deltas]


def calibration_spec(cfg: DictConfig) -> dict:
    epsilon, numerator = calibration_parameters(cfg)
    spec = {"estimator": estimator_spec(cfg), "epsilon": epsilon, "w_bar_numerator": numerator,
            "xi": cfg.calibration.xi}
    if (min_bias := calibration_min_bias(cfg)) is not None:
        spec["min_bias"] = min_bias
    return spec


def calibration_settings(cfg: DictConfig) -> dict:
    """``cfg.calibration`` without ``deltas``, for the specs of stages that work per delta
    (evaluation rows, fine-tuning): which other thresholds a sweep asks for does not change
    a row, so a run with ``deltas=[0.08]`` reuses what a run with all three cached."""
    return {k: v for k, v in plain(cfg.calibration).items() if k != "deltas"}


def calibration_min_bias(cfg: DictConfig) -> float | None:
    """``margin - calibration.reject_above``: the smallest bias allowed, so that no action whose
    predicted closest reading exceeds ``reject_above`` is ever accepted (None: no cap)."""
    cap = cfg.calibration.get("reject_above")
    if cap is None:
        return None
    from torchrl_cpf.modules.safety_margin_estimator import HAZARD_ENTRY_CLOSENESS

    margin = HAZARD_ENTRY_CLOSENESS if cfg.estimator.margin is None else cfg.estimator.margin
    return float(margin) - float(cap)


def calibrate_with_floor(calibrator, cfg: DictConfig, delta: float):  # noqa: ANN001, ANN201
    """``calibrator.calibrate(delta)`` under the pipeline's ``calibration.reject_above`` floor
    (:func:`calibration_min_bias`): every calibration the recipes deploy goes through here."""
    return calibrator.calibrate(delta, min_bias=calibration_min_bias(cfg))


def weights_fingerprint(module: torch.nn.Module) -> str:
    """SHA-256 (16 hex digits) of a module's state, any ``calibration_bias`` left out (that is
    what calibration writes): cached certificates and results record the weights they were made
    with, not only the config."""
    digest = hashlib.sha256()
    for name, value in sorted(module.state_dict().items()):
        if name.split(".")[-1] == "calibration_bias":
            continue
        digest.update(f"{name}:{value.dtype}:{tuple(value.shape)};".encode())
        digest.update(value.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    return digest.hexdigest()[:16]


def stale_fingerprints(stored: Mapping, weights: Mapping[str, str]) -> list[str]:
    """The keys of ``weights`` (fingerprints of the weights loaded now) that a cached result
    ``stored`` records with another value: that result was made with other weights (a stage
    retrained under the same config). Results that record no fingerprint are not stale.

    Examples:
        >>> stale_fingerprints({"estimator_fingerprint": "a"}, {"estimator_fingerprint": "b"})
        ['estimator_fingerprint']
        >>> stale_fingerprints({"reward": 1.0}, {"estimator_fingerprint": "b"})
        []
    """
    return [key for key, value in weights.items() if key in stored and stored[key] != value]


def result_fingerprints(base_loss, estimator=None) -> dict[str, str]:  # noqa: ANN001
    """The fingerprints a cached result records (:func:`stale_fingerprints` compares them):
    the deployed base policy's (its actor) and, when given, the estimator's."""
    weights = {"base_fingerprint": weights_fingerprint(base_loss.actor)}
    if estimator is not None:
        weights["estimator_fingerprint"] = weights_fingerprint(estimator)
    return weights


def calibrated_biases(cfg: DictConfig, estimator) -> dict[float, dict]:  # noqa: ANN001
    """Certificates (as dicts) for every delta, computed once and cached by config hash and
    the estimator's weights: a cache written for other weights (an estimator retrained under
    the same config) is recomputed, with a message, never applied to these."""
    directory = stage_dir(cfg, "calibration", calibration_spec(cfg))
    # concurrent runs (e.g. evaluate.py for other deltas) read, merge and write one cache file:
    # one at a time, so none reads a half-written file or loses another's certificates
    with stage_lock(directory, "calibration"):
        return _calibrated_biases_in(directory, cfg, estimator)


def _calibrated_biases_in(directory: Path, cfg: DictConfig, estimator) -> dict[float, dict]:  # noqa: ANN001
    """The body of :func:`calibrated_biases`, under the calibration stage's lock."""
    from dataclasses import asdict

    cache = directory / "certificates.json"
    fingerprint = weights_fingerprint(estimator)
    stored = json.loads(cache.read_text()) if cache.exists() else {}
    if stored and stored.get("estimator_fingerprint") != fingerprint:
        print(f"calibration: {cache} was written for other estimator weights "
              f"({stored.get('estimator_fingerprint', 'not recorded')} != {fingerprint}); "
              f"recalibrating", flush=True)
        stored = {}
    known = {float(k): v for k, v in stored.get("certificates", {}).items()}
    missing = [d for d in deltas(cfg) if d not in known]
    if missing:
        buffer = read_dsrl_hdf5(ensure_dataset(cfg), task=cfg.task)
        calibrator = make_calibrator(cfg, estimator, buffer)
        for delta in missing:
            cert = calibrate_with_floor(calibrator, cfg, delta)
            known[delta] = {k: (v.tolist() if isinstance(v, torch.Tensor) else v)
                            for k, v in asdict(cert).items()}
        tmp = cache.with_suffix(".tmp")
        tmp.write_text(json.dumps({"estimator_fingerprint": fingerprint,
                                   "certificates": {str(k): v for k, v in known.items()}},
                                  indent=1, default=float))
        tmp.replace(cache)
    return {d: known[d] for d in deltas(cfg)}
