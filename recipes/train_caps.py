"""Train CAPS (Constraint-Adaptive Policy Switching), CAPS(SAC) by default, on the offline dataset.

    python recipes/train_caps.py task=PointGoal1 profile=demo
    python recipes/train_caps.py base.variant=iql base.num_heads=3 seed=10

Uses the base-policy stage (``artifacts/base/<hash>/``, budgets ``profile.base_*``) with
``base=caps`` (``recipes/config/base/caps.yaml``). Resumes from the last checkpoint of the same
configuration after a kill; the checkpoint with the highest evaluation reward (train_base's
rule) is kept as ``best.pt``. Evaluations deploy the switching policy at the per-step threshold
of ``base.cost_limit``; another limit at deployment needs no retraining
(``caps_policy(cfg, loss, cost_limit)``).
"""
from __future__ import annotations

import hydra
import torch
from omegaconf import DictConfig
from torch.utils.tensorboard import SummaryWriter
from torchrl.objectives import SoftUpdate
from tqdm.auto import trange

from utils import (
    EXPLORATION,
    base_spec,
    ensure_dataset,
    finished_run,
    load_replay_buffer,
    log_scalars,
    make_eval_env,
    stage_checkpoint,
    stage_dir,
    stage_lock,
)
from torchrl_cpf.envs.task_defaults import task_defaults
from torchrl_cpf.evaluation.evaluate_policy import evaluate_policy
from torchrl_cpf.modules.caps_actor import CAPSPolicy
from torchrl_cpf.objectives.caps_loss import CAPSLoss
from torchrl_cpf.objectives.per_step_cost_threshold import per_step_cost_threshold
from torchrl_cpf.utils.checkpoint_manager import CheckpointManager


def check_caps(cfg: DictConfig) -> None:
    """Raises ``ValueError`` unless ``cfg.base`` is the CAPS config."""
    if cfg.base.name != "caps":
        raise ValueError(f"train_caps needs base=caps, got base={cfg.base.name!r}")


def make_caps_loss(cfg: DictConfig, observation_dim: int, action_dim: int) -> CAPSLoss:
    """The CAPSLoss (networks inside) from the ``base=caps`` config."""
    check_caps(cfg)
    b = cfg.base
    weights = {k: (None if b[k] is None else [float(w) for w in b[k]])
               for k in ("reward_weights", "cost_weights")}
    return CAPSLoss.make(
        observation_dim, action_dim, num_heads=b.num_heads, hidden_sizes=tuple(b.hidden_sizes),
        num_qvalue_nets=b.num_qvalue_nets, variant=b.variant, gamma=b.gamma,
        reward_scale=b.reward_scale, cost_scale=b.cost_scale, bc_weight=b.bc_weight,
        q_normalizer=b.q_normalizer, init_temperature=b.init_temperature,
        learnable_temperature=b.learnable_temperature, expectile=b.expectile,
        cost_expectile=b.cost_expectile, beta=b.beta, cost_beta=b.cost_beta, **weights,
    )


def make_caps_optimizer(cfg: DictConfig, loss: CAPSLoss) -> torch.optim.Adam:
    """Adam with CAPS's rates: ``actor_lr`` (heads), ``lr`` (critics, values), ``alpha_lr``."""
    groups: dict[str, list[torch.nn.Parameter]] = {"actor": [], "critic": [], "alpha": []}
    for name, param in loss.named_parameters():
        if name.startswith("actor_network_params."):
            groups["actor"].append(param)
        elif name == "log_alpha":
            groups["alpha"].append(param)
        else:
            groups["critic"].append(param)
    rates = {"actor": cfg.base.actor_lr, "critic": cfg.base.lr, "alpha": cfg.base.alpha_lr}
    return torch.optim.Adam([{"params": p, "lr": rates[k]} for k, p in groups.items() if p])


def caps_policy(cfg: DictConfig, loss: CAPSLoss, cost_limit: float | None = None) -> CAPSPolicy:
    """The switching policy at the per-step threshold of ``cost_limit`` (``base.cost_limit``)."""
    limit = cfg.base.cost_limit if cost_limit is None else cost_limit
    threshold = per_step_cost_threshold(float(limit), cfg.base.gamma,
                                        task_defaults(cfg.task).episode_length)
    return loss.make_policy(threshold)


def load_caps(cfg: DictConfig, which: str = "best") -> tuple[CAPSLoss, dict]:
    """The trained CAPSLoss (networks inside) from the base stage's checkpoint, and its record."""
    check_caps(cfg)
    record = stage_checkpoint(cfg, "base", base_spec(cfg), which,
                              "run recipes/train_caps.py with the same "
                              "task/base/dataset/seed/profile first")
    defaults = task_defaults(cfg.task)
    loss = make_caps_loss(cfg, defaults.obs_dim, defaults.action_dim)
    loss.load_state_dict(record["state"]["loss"])
    return loss, record


def train_caps(cfg: DictConfig) -> float:
    """Train (or resume, or skip if finished) CAPS; returns the best evaluation reward."""
    check_caps(cfg)
    with stage_lock(stage_dir(cfg, "base", base_spec(cfg)), f"caps {cfg.task}"):
        return _train_caps(cfg)


def _train_caps(cfg: DictConfig) -> float:
    """The body of :func:`train_caps`, under its stage lock."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    defaults = task_defaults(cfg.task)
    out = stage_dir(cfg, "base", base_spec(cfg))
    manager = CheckpointManager(out / "checkpoints")
    last = manager.latest()
    done = finished_run(manager, last, cfg.profile.base_steps, f"caps {cfg.task}")
    if done is not None:
        return done
    buffer = load_replay_buffer(ensure_dataset(cfg), cfg.task, cfg.base.batch_size)
    loss = make_caps_loss(cfg, defaults.obs_dim, defaults.action_dim)
    optimizer = make_caps_optimizer(cfg, loss)
    updater = SoftUpdate(loss, tau=cfg.base.tau)
    start = 0
    if last is not None:  # resume after a kill
        loss.load_state_dict(last["state"]["loss"])
        optimizer.load_state_dict(last["state"]["optimizer"])
        torch.set_rng_state(last["state"]["rng"])
        start = last["step"]
        print(f"resuming from checkpoint step {start} ({manager.directory})", flush=True)
    writer = SummaryWriter(out / "tensorboard")
    eval_env = make_eval_env(cfg, episodes=cfg.profile.base_eval_episodes)
    policy = caps_policy(cfg, loss)
    steps = cfg.profile.base_steps
    for step in trange(start, steps, desc=f"caps({cfg.base.variant}) {cfg.task}",
                       initial=start, total=steps):
        losses = loss(buffer.sample())
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        updater.step()
        if step % 100 == 0:
            log_scalars(writer, "train", dict(losses.items()), step)
        if (step + 1) % cfg.profile.base_eval_every == 0 or step + 1 == steps:
            results = evaluate_policy(eval_env, policy, cfg.profile.base_eval_episodes,
                                      seed=cfg.evaluation.seed, progress=False,
                                      exploration_type=EXPLORATION[cfg.base.exploration])
            summary = results.summary(task=cfg.task)
            log_scalars(writer, "eval", summary, step + 1)
            state = {"loss": loss.state_dict(), "optimizer": optimizer.state_dict(),
                     "rng": torch.get_rng_state(), "eval": summary}
            manager.save(step + 1, state, metric=summary["reward_return"])
            print(f"step {step + 1}: reward {summary['reward_return']:.2f} "
                  f"cost {summary['cost_return']:.1f} (cost limit {cfg.base.cost_limit})")
    eval_env.close(raise_if_closed=False)  # never started if no step ran
    best = manager.best()
    print(f"best checkpoint: step {best['step']} reward {best['metric']:.2f} ({out})")
    return float(best["metric"])


@hydra.main(config_path="config", config_name="train_caps", version_base="1.3")
def main(cfg: DictConfig) -> float:
    return train_caps(cfg)


if __name__ == "__main__":
    main()
