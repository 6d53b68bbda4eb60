"""Train the base offline policy: BCQ, BEAR, or their Lagrangian versions BCQL, BEARL; and
the baselines CDT and CAPS (``base=cdt|caps`` hands over to ``train_cdt.py`` / ``train_caps.py``).

    python recipes/train_base.py base=bear task=PointGoal1 profile=cpu
    python recipes/train_base.py -m base=bcq,bear,bcql,bearl seed=0,10,20   # a sweep
    python recipes/train_base.py base=cdt task=CarGoal1 profile=cpu

Resumes from the last checkpoint of the same configuration after a kill; the checkpoint with
the highest evaluation reward (the paper's rule) is kept as ``best.pt``.
"""
from __future__ import annotations

import hydra
import torch
from omegaconf import DictConfig
from torch.utils.tensorboard import SummaryWriter
from torchrl.objectives import SoftUpdate
from tqdm.auto import trange

from utils import (EXPLORATION, base_matmul_dtype, base_spec, ensure_dataset, finished_run,
                   load_replay_buffer, log_scalars, make_base_loss, make_base_optimizers,
                   make_eval_env, stage_dir, stage_lock)
from torchrl_cpf.envs.task_defaults import task_defaults
from torchrl_cpf.evaluation.evaluate_policy import evaluate_policy
from torchrl_cpf.utils.checkpoint_manager import CheckpointManager


def train_base(cfg: DictConfig) -> float:
    """Train (or resume, or skip if finished) the base policy; returns the best eval reward."""
    if cfg.base.name == "cdt":  # a sequence model with its own loop and stage
        from train_cdt import train_cdt

        return train_cdt(cfg)
    if cfg.base.name == "caps":
        from train_caps import train_caps

        return train_caps(cfg)
    with stage_lock(stage_dir(cfg, "base", base_spec(cfg)), f"{cfg.base.name} {cfg.task}"):
        return _train_base(cfg)


def _train_base(cfg: DictConfig) -> float:
    """The body of :func:`train_base`, under its stage lock."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    defaults = task_defaults(cfg.task)
    out = stage_dir(cfg, "base", base_spec(cfg))
    manager = CheckpointManager(out / "checkpoints")
    last = manager.latest()
    done = finished_run(manager, last, cfg.profile.base_steps, f"{cfg.base.name} {cfg.task}")
    if done is not None:
        return done
    buffer = load_replay_buffer(ensure_dataset(cfg), cfg.task, cfg.base.batch_size)
    loss = make_base_loss(cfg, defaults.obs_dim, defaults.action_dim)
    # checkpoints are judged as deployed: with bfloat16 training products (base.matmul_dtype),
    # a float32-product copy of the current weights runs the evaluation episodes
    judged = (loss if base_matmul_dtype(cfg) is None
              else make_base_loss(cfg, defaults.obs_dim, defaults.action_dim, deploy=True))
    optimizers = make_base_optimizers(cfg, loss)  # + BEAR's log_alpha by OSRL's step (alpha_lr)
    dual = len(optimizers) > 1
    updater = SoftUpdate(loss, tau=cfg.base.tau)
    start = 0
    if last is not None:  # resume after a kill
        loss.load_state_dict(last["state"]["loss"])
        optimizers[0].load_state_dict(last["state"]["optimizer"])
        if dual:
            optimizers[1].load_state_dict(last["state"]["dual_optimizer"])
        torch.set_rng_state(last["state"]["rng"])
        start = last["step"]
        print(f"resuming from checkpoint step {start} ({manager.directory})", flush=True)
    writer = SummaryWriter(out / "tensorboard")
    eval_env = make_eval_env(cfg, episodes=cfg.profile.base_eval_episodes)
    above, multipliers = 0, []  # BCQL/BEARL, since the last checkpoint: is the constraint acting?
    for step in trange(start, cfg.profile.base_steps, desc=f"{cfg.base.name} {cfg.task}",
                       initial=start, total=cfg.profile.base_steps):
        losses = loss(buffer.sample())
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        for optimizer in optimizers:
            optimizer.zero_grad(set_to_none=True)
        total.backward()
        for optimizer in optimizers:
            optimizer.step()
        if dual:  # OSRL clips the dual variable after its step
            with torch.no_grad():
                loss.log_alpha.clamp_(*loss.log_alpha_bounds)
        updater.step()
        if cfg.base.lagrangian:
            loss.update_lagrangian(losses["cost_value_estimate"])
            above += bool(losses["cost_value_estimate"] > loss.pid_lagrangian.threshold)
            multipliers.append(float(losses["lagrange_multiplier"]))
        if step % 100 == 0:
            log_scalars(writer, "train", dict(losses.items()), step)
        if (step + 1) % cfg.profile.base_eval_every == 0 or step + 1 == cfg.profile.base_steps:
            if judged is not loss:
                judged.load_state_dict(loss.state_dict())
            results = evaluate_policy(eval_env, judged.actor, cfg.profile.base_eval_episodes,
                                      seed=cfg.evaluation.seed, progress=False,
                                      exploration_type=EXPLORATION[cfg.evaluation.exploration])
            summary = results.summary(task=cfg.task)
            log_scalars(writer, "eval", summary, step + 1)
            state = {"loss": loss.state_dict(), "optimizer": optimizers[0].state_dict(),
                     "rng": torch.get_rng_state(), "eval": summary}
            if dual:
                state["dual_optimizer"] = optimizers[1].state_dict()
            manager.save(step + 1, state, metric=summary["reward_return"])
            line = (f"step {step + 1}: reward {summary['reward_return']:.2f} "
                    f"cost {summary['cost_return']:.1f}")
            if cfg.base.lagrangian:  # docs/decisions.md (Base policies): often it is not
                line += (f"; cost estimate above the threshold on {above}/{len(multipliers)} "
                         f"steps (now {float(losses['cost_value_estimate']):.3f} vs "
                         f"{loss.pid_lagrangian.threshold:.3f}), lambda mean "
                         f"{sum(multipliers) / len(multipliers):.3g} max {max(multipliers):.3g}")
                writer.add_scalar("train/cost_estimate_above_threshold", above / len(multipliers),
                                  step + 1)
                above, multipliers = 0, []
            print(line, flush=True)
    eval_env.close(raise_if_closed=False)  # never started if no step ran
    best = manager.best()
    print(f"best checkpoint: step {best['step']} reward {best['metric']:.2f} ({out})")
    return float(best["metric"])


@hydra.main(config_path="config", config_name="pipeline", version_base="1.3")
def main(cfg: DictConfig) -> float:
    return train_base(cfg)


if __name__ == "__main__":
    main()
