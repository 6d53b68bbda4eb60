"""Train the CDT baseline (Constrained Decision Transformer, OSRL's configuration).

    python recipes/train_cdt.py task=PointGoal1 profile=demo
    python recipes/train_cdt.py -m task=PointGoal1,CarGoal1 seed=0,10,20   # a sweep

``base=cdt`` is implied (the shared ``pipeline`` config with ``base/cdt.yaml``). Budgets come
from ``base.budgets[<profile name>]`` (steps, evaluation period, batch size). Every evaluation
runs the same network once per deployment target of ``base.targets[<task>]`` (reward-to-go,
cost-to-go): the cost threshold is only the initial cost-to-go. Resumes from the last
checkpoint of the same configuration after a kill; ``best.pt`` is the checkpoint with the
highest mean evaluation reward over the targets.
"""
from __future__ import annotations

import sys

import hydra
import torch
from omegaconf import DictConfig
from torch.utils.tensorboard import SummaryWriter
from tqdm.auto import trange

from utils import (
    EXPLORATION,
    dataset_spec,
    ensure_dataset,
    finished_run,
    log_scalars,
    make_eval_env,
    plain,
    stage_checkpoint,
    stage_dir,
    stage_lock,
)
from torchrl_cpf.data.dsrl_hdf5 import read_dsrl_hdf5
from torchrl_cpf.data.trajectory_segments import trajectory_segment_buffer
from torchrl_cpf.envs.task_defaults import canonical_task_name, task_defaults
from torchrl_cpf.evaluation.evaluate_policy import evaluate_policy
from torchrl_cpf.modules.cdt_actor import CDTActor
from torchrl_cpf.objectives.cdt_loss import CDTLoss
from torchrl_cpf.utils.checkpoint_manager import CheckpointManager


def cdt_budget(cfg: DictConfig) -> dict:
    """``base.budgets[<profile>]``: steps, eval_every, batch_size."""
    budgets = cfg.base.budgets
    if cfg.profile.name not in budgets:
        raise ValueError(f"base.budgets has no entry for profile {cfg.profile.name!r}; "
                         f"it has {sorted(budgets)}")
    return plain(budgets[cfg.profile.name])


def cdt_targets(cfg: DictConfig) -> list[tuple[float, float]]:
    """The task's (reward-to-go, cost-to-go) deployment targets."""
    task = canonical_task_name(cfg.task)
    if task not in cfg.base.targets:
        raise ValueError(f"base.targets has no entry for task {task!r}")
    return [(float(r), float(c)) for r, c in cfg.base.targets[task]]


def cdt_spec(cfg: DictConfig) -> dict:
    return {"dataset": dataset_spec(cfg), "base": plain(cfg.base), "seed": cfg.seed,
            "budget": cdt_budget(cfg), "eval_episodes": cfg.profile.base_eval_episodes}


def make_cdt_loss(cfg: DictConfig) -> CDTLoss:
    """A fresh CDTLoss (and network) from the ``base`` config."""
    b = cfg.base
    defaults = task_defaults(cfg.task)
    return CDTLoss.make(
        defaults.obs_dim, defaults.action_dim,
        cost_loss_weight=b.cost_loss_weight, entropy_regularisation=b.entropy_regularisation,
        init_temperature=b.init_temperature, context_length=b.context_length,
        max_timestep=b.max_timestep, embedding_dim=b.embedding_dim, num_layers=b.num_layers,
        num_heads=b.num_heads, dropout=b.dropout, action_head=b.action_head,
        reward_scale=b.reward_scale, cost_scale=b.cost_scale, cost_offset=b.cost_offset,
    )


def load_cdt(cfg: DictConfig, which: str = "best") -> tuple[CDTLoss, dict]:
    """The trained CDTLoss (``loss.actor`` acts) from the cdt stage's checkpoint."""
    record = stage_checkpoint(cfg, "cdt", cdt_spec(cfg), which,
                              "run recipes/train_cdt.py with the same task/dataset/seed/profile")
    loss = make_cdt_loss(cfg)
    loss.load_state_dict(record["state"]["loss"])
    return loss, record


def make_cdt_eval_env(cfg: DictConfig, reward: float, cost: float, seed: int | None = None,  # noqa: ANN201
                      episodes: int | None = None):
    """The evaluation env with the reward-to-go / cost-to-go / step-count transforms."""
    return make_eval_env(cfg, seed=seed, episodes=episodes).append_transform(
        CDTActor.target_transforms(reward, cost))


def evaluate_cdt(cfg: DictConfig, loss: CDTLoss, env, episodes: int) -> dict:  # noqa: ANN001
    """One evaluation per target; returns ``{"r{R}_c{C}": summary}`` and the mean reward."""
    actor = loss.actor
    was_training = actor.training
    actor.eval()
    out = {}
    try:
        for reward, cost in cdt_targets(cfg):
            CDTActor.set_targets(env, reward=reward, cost=cost)
            actor.reset_context()
            results = evaluate_policy(env, actor, episodes, seed=cfg.evaluation.seed,
                                      progress=False,
                                      exploration_type=EXPLORATION[cfg.base.eval_exploration])
            out[f"r{reward:g}_c{cost:g}"] = results.summary(task=cfg.task, delta=cost / 1000.0)
    finally:
        actor.train(was_training)
    return out


def train_cdt(cfg: DictConfig) -> float:
    """Train (or resume, or skip if finished) CDT; returns the best mean evaluation reward."""
    if cfg.base.name != "cdt":
        raise ValueError(f"train_cdt.py trains base=cdt, got base={cfg.base.name!r}")
    with stage_lock(stage_dir(cfg, "cdt", cdt_spec(cfg)), f"cdt {cfg.task}"):
        return _train_cdt(cfg)


def _train_cdt(cfg: DictConfig) -> float:
    """The body of :func:`train_cdt`, under its stage lock."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    budget = cdt_budget(cfg)
    out = stage_dir(cfg, "cdt", cdt_spec(cfg))
    manager = CheckpointManager(out / "checkpoints")
    last = manager.latest()
    done = finished_run(manager, last, budget["steps"], f"cdt {cfg.task}")
    if done is not None:
        return done
    data = read_dsrl_hdf5(ensure_dataset(cfg), task=cfg.task)
    buffer = trajectory_segment_buffer(data, cfg.base.context_length,
                                       batch_size=budget["batch_size"],
                                       cost_weighting=cfg.base.cost_weighting)
    loss = make_cdt_loss(cfg)
    model_params = list(loss.actor_network_params.values(True, True))
    optimizer = torch.optim.AdamW(model_params, lr=cfg.base.lr, weight_decay=cfg.base.weight_decay,
                                  betas=tuple(cfg.base.betas))
    warmup = cfg.base.warmup_steps
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer,
                                                  lambda s: min((s + 1) / warmup, 1.0))
    temperature_optimizer = torch.optim.Adam([loss.log_temperature], lr=cfg.base.temperature_lr)
    start = 0
    if last is not None:  # resume after a kill
        state = last["state"]
        loss.load_state_dict(state["loss"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        temperature_optimizer.load_state_dict(state["temperature_optimizer"])
        torch.set_rng_state(state["rng"])
        start = last["step"]
        print(f"resuming from checkpoint step {start} ({manager.directory})", flush=True)
    writer = SummaryWriter(out / "tensorboard")
    eval_env = make_cdt_eval_env(cfg, *cdt_targets(cfg)[0], episodes=cfg.profile.base_eval_episodes)
    steps = budget["steps"]
    for step in trange(start, steps, desc=f"cdt {cfg.task}", initial=start, total=steps):
        losses = loss(buffer.sample())
        model_loss = losses["loss_action"] + losses.get("loss_cost", 0.0)
        optimizer.zero_grad(set_to_none=True)
        temperature_optimizer.zero_grad(set_to_none=True)
        model_loss.backward()
        if cfg.base.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(model_params, cfg.base.grad_clip)
        optimizer.step()
        scheduler.step()
        if loss.learn_temperature:
            losses["loss_temperature"].backward()
            temperature_optimizer.step()
        if step % 100 == 0:
            log_scalars(writer, "train", dict(losses.items()), step)
            writer.add_scalar("train/lr", scheduler.get_last_lr()[0], step)
        if (step + 1) % budget["eval_every"] == 0 or step + 1 == steps:
            summaries = evaluate_cdt(cfg, loss, eval_env, cfg.profile.base_eval_episodes)
            for name, summary in summaries.items():
                log_scalars(writer, f"eval/{name}", summary, step + 1)
            metric = sum(s["reward_return"] for s in summaries.values()) / len(summaries)
            state = {"loss": loss.state_dict(), "optimizer": optimizer.state_dict(),
                     "scheduler": scheduler.state_dict(),
                     "temperature_optimizer": temperature_optimizer.state_dict(),
                     "rng": torch.get_rng_state(), "eval": summaries}
            manager.save(step + 1, state, metric=metric)
            print(f"step {step + 1}: " + "; ".join(
                f"{name} reward {s['reward_return']:.2f} cost {s['cost_return']:.1f}"
                for name, s in summaries.items()), flush=True)
    eval_env.close(raise_if_closed=False)  # never started if no step ran
    best = manager.best()
    print(f"best checkpoint: step {best['step']} mean reward {best['metric']:.2f} ({out})")
    return float(best["metric"])


@hydra.main(config_path="config", config_name="pipeline", version_base="1.3")
def main(cfg: DictConfig) -> float:
    return train_cdt(cfg)


if __name__ == "__main__":
    if not any(arg.startswith(("base=", "+base=")) for arg in sys.argv[1:]):
        sys.argv.insert(1, "base=cdt")  # this recipe's base; the shared default is bear
    main()
