"""Fine-tune the estimator by back-propagation (Ours(BP), paper Sec. IV-D, eqs. 9-10).

    python recipes/finetune.py base=bear task=PointGoal1 finetune.delta=0.04

Starts from the selected pre-trained estimator with the max of eq. (2) replaced by a
log-sum-exp, keeps the base policy fixed, and every ``save_every`` steps recalibrates with HARD
counts (the guarantee comes from calibration, not from BP), evaluates the filtered policy and
saves a checkpoint; the checkpoint of highest reward is kept as ``best.pt`` and its saved bias is
the hard-count bias for ``finetune.delta``. Every calibration here keeps the pipeline's floor
``calibration.reject_above`` (as the PT calibration does): fine-tuning can shift all margins
together, and without the floor the recalibrated bias follows the shift and accepts predicted
readings inside the hazards (docs/decisions.md, Fine-tuning).
"""
from __future__ import annotations

import copy
import math

import hydra
import torch
from omegaconf import DictConfig
from torch.utils.tensorboard import SummaryWriter
from tqdm.auto import trange

from utils import (EXPLORATION, base_spec, calibrate_with_floor, calibration_settings,
                   ensure_dataset, estimator_spec, eval_num_envs, evaluation_spec,
                   finished_run, load_base, load_estimator, load_replay_buffer, log_scalars,
                   make_calibrator, make_filtered_env, make_filtered_policy, plain, stage_dir,
                   stage_lock)
from torchrl_cpf.evaluation.evaluate_policy import evaluate_policy
from torchrl_cpf.objectives.filter_finetune_loss import FilterFinetuneLoss
from torchrl_cpf.utils.checkpoint_manager import CheckpointManager


def finetune_spec(cfg: DictConfig) -> dict:
    """What identifies a fine-tuning run (its stage directory is ``artifacts/finetune/<hash>``):
    the filter too (its candidates are the objective's, and it picks the checkpoint by a
    filtered evaluation) and the evaluation settings of that pick."""
    return {"base": base_spec(cfg), "estimator": estimator_spec(cfg),
            "finetune": plain(cfg.finetune), "calibration": calibration_settings(cfg),
            "filter": plain(cfg.filter), "selection": selection_spec(cfg)}


def selection_spec(cfg: DictConfig) -> dict:
    """The evaluation settings of the checkpoint pick: ``evaluation`` without its episode count
    (the pick runs ``finetune.eval_episodes``) and with the envs it really steps."""
    spec = {k: v for k, v in evaluation_spec(cfg).items() if k != "episodes"}
    spec["num_envs"] = eval_num_envs(cfg, cfg.finetune.eval_episodes)
    return spec


def recalibrate(calibrator, cfg: DictConfig):  # noqa: ANN001, ANN201
    """The hard-count certificate for ``finetune.delta``, with the PT calibration's floor."""
    return calibrate_with_floor(calibrator, cfg, cfg.finetune.delta)


def finetune(cfg: DictConfig) -> float:
    """Fine-tune (or resume, or skip if finished) the pre-trained estimator by back-propagation
    (Ours(BP)); returns the best evaluation reward."""
    with stage_lock(stage_dir(cfg, "finetune", finetune_spec(cfg)),
                    f"BP {cfg.base.name} {cfg.task}"):
        return _finetune(cfg)


def _finetune(cfg: DictConfig) -> float:
    """The body of :func:`finetune`, under its stage lock."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    f = cfg.finetune
    out = stage_dir(cfg, "finetune", finetune_spec(cfg))
    manager = CheckpointManager(out / "checkpoints")
    last = manager.latest()
    done = finished_run(manager, last, f.steps, f"BP {cfg.base.name} {cfg.task}")
    if done is not None:
        return done
    base_loss, _ = load_base(cfg)
    estimator, _ = load_estimator(cfg)
    estimator.output_mode, estimator.temperature = "logsumexp", float(f.margin_temperature)
    buffer = load_replay_buffer(ensure_dataset(cfg), cfg.task, f.batch_size)
    calibrator = make_calibrator(cfg, estimator, buffer)
    calibrator.beta, calibrator.temperature = float(f.beta), float(f.acceptance_temperature)
    pretrained = copy.deepcopy(estimator)  # what the anchor keeps, also after a resume
    start = 0
    if last is not None:
        estimator.load_state_dict(last["state"]["estimator"])
        start = last["step"]
    calibrator.refresh_margins()
    cert = recalibrate(calibrator, cfg)  # the bias for the log-sum-exp margin
    if not math.isfinite(cert.bias):
        raise RuntimeError(f"calibration for delta={f.delta} rejects everything; BP is not "
                           "meaningful (report the PT result)")
    policy = make_filtered_policy(cfg, base_loss, estimator)
    # the filter's candidates (the policy may be [actor,] CPFFilter[, HazardRetreatAction])
    modules = list(policy.module) if hasattr(policy, "__getitem__") else [policy]
    candidates = next(m for m in modules if hasattr(m, "candidates")).candidates
    actor = base_loss.actor if cfg.base.name in ("bear", "bearl") else None
    critic = None
    if f.objective == "reward_value":  # a stand-alone copy of the trained reward critic
        critic = copy.deepcopy(base_loss.qvalue_network)
        base_loss.qvalue_network_params.detach().clone().to_module(critic)
    loss = FilterFinetuneLoss(estimator, candidates, calibrator, actor=actor,
                              objective=f.objective, critic=critic,
                              num_candidate_samples=f.num_candidate_samples,
                              objective_batch_size=f.objective_batch_size,
                              anchor_weight=f.anchor_weight, anchor_reference=pretrained)
    optimizer = torch.optim.Adam(loss.parameters(), lr=f.lr)
    if last is not None:
        optimizer.load_state_dict(last["state"]["optimizer"])
    writer = SummaryWriter(out / "tensorboard")
    for step in trange(start, f.steps, desc=f"BP {cfg.base.name} {cfg.task}", initial=start,
                       total=f.steps):
        losses = loss(buffer.sample())
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        if step % 50 == 0:
            log_scalars(writer, "train", dict(losses.items()), step)
        if (step + 1) % f.save_every == 0 or step + 1 == f.steps:
            calibrator.refresh_margins()  # ALWAYS recalibrate with hard counts
            cert = recalibrate(calibrator, cfg)
            env = make_filtered_env(cfg, episodes=f.eval_episodes)
            results = evaluate_policy(env, make_filtered_policy(cfg, base_loss, estimator),
                                      f.eval_episodes, seed=cfg.evaluation.seed, progress=False,
                                      exploration_type=EXPLORATION[cfg.evaluation.exploration])
            env.close()
            summary = results.summary(task=cfg.task, delta=f.delta)
            log_scalars(writer, "eval", {**summary, "bias": cert.bias, "bound": cert.bound}, step + 1)
            state = {"estimator": estimator.state_dict(), "optimizer": optimizer.state_dict(),
                     "certificate": cert.as_dict(), "eval": summary}
            manager.save(step + 1, state, metric=summary["reward_return"])
            print(f"step {step + 1}: bias {cert.bias:.4f} bound {cert.bound:.4f} reward "
                  f"{summary['reward_return']:.2f} cost {summary['cost_return']:.1f}")
    best = manager.best()
    print(f"best BP checkpoint: step {best['step']} reward {best['metric']:.2f} ({out})")
    return float(best["metric"])


@hydra.main(config_path="config", config_name="pipeline", version_base="1.3")
def main(cfg: DictConfig) -> float:
    return finetune(cfg)


if __name__ == "__main__":
    main()
