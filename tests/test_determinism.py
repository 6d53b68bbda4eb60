"""Determinism: the same seed and config give the same dataset, bias and evaluation figures.

Each check is run twice from scratch and compared bit for bit (``torch.equal``), and a second
seed must give a different answer (so that a test could not pass by comparing constants).
"""
from __future__ import annotations

import dataclasses
import logging

import pytest
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.envs import TransformedEnv

from torchrl_cpf.data.generate_dataset import generate_dataset
from torchrl_cpf.data.toy_dataset import collect_toy_dataset
from torchrl_cpf.envs.default_action_transform import DefaultActionTransform
from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
from torchrl_cpf.evaluation.evaluate_policy import evaluate_policy
from torchrl_cpf.evaluation.guarantee_harness import GuaranteeCase, run_guarantee_case
from torchrl_cpf.modules.cpf_filter import CPFFilter
from torchrl_cpf.modules.first_order_lidar_estimator import first_order_lidar_estimator
from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
from torchrl_cpf.modules.toy_navigation_gaussian_actor import ToyNavigationGaussianActor
from torchrl_cpf.objectives.posterior_calibrator import PosteriorCalibrator
from torchrl_cpf.objectives.safety_margin_loss import SafetyMarginLoss

TOY = {"horizon": 40}


@pytest.fixture(autouse=True, scope="module")
def quiet_single_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    yield
    torch.set_num_threads(previous)


@pytest.fixture
def deterministic_algorithms():
    previous = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    yield
    torch.use_deterministic_algorithms(previous)


def assert_identical(a: TensorDictBase, b: TensorDictBase) -> None:
    keys = sorted(a.keys(True, True), key=str)
    assert keys == sorted(b.keys(True, True), key=str)
    for key in keys:
        assert torch.equal(a.get(key), b.get(key)), key


def test_toy_dataset_is_reproducible():
    first = collect_toy_dataset(6, seed=3, num_envs=4, env_kwargs=TOY)[:]
    again = collect_toy_dataset(6, seed=3, num_envs=4, env_kwargs=TOY)[:]
    assert_identical(first, again)
    other = collect_toy_dataset(6, seed=4, num_envs=4, env_kwargs=TOY)[:]
    assert not torch.equal(first["observation"], other["observation"])


def train_estimator(buffer, seed: int, steps: int = 150) -> SafetyMarginEstimator:
    env = ToyNavigationEnv(num_envs=1)
    torch.manual_seed(seed)
    estimator = SafetyMarginEstimator(
        env.observation_dim, 2, env.observation_layout().indices(["hazards_lidar"]),
        margins=env.hazard_lidar_threshold, hidden_sizes=[32, 32],
    )
    loss = SafetyMarginLoss(estimator, alpha_bce=0.1)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3)
    for _ in range(steps):
        losses = loss(buffer.sample(128))  # the replay buffer samples from torch's generator
        optimizer.zero_grad()
        (losses["loss_regression"] + losses["loss_bce"]).backward()
        optimizer.step()
    return estimator


def calibrate(estimator, buffer, delta: float = 0.05):
    calibrator = PosteriorCalibrator(estimator, buffer, epsilon=0.0, w_bar=2.0, xi=0.01)
    return calibrator.calibrate(delta)


def test_calibration_bias_is_reproducible(deterministic_algorithms):
    buffer = collect_toy_dataset(24, seed=0, env_kwargs=TOY)
    estimator = train_estimator(buffer, seed=0)
    first, again = calibrate(estimator, buffer), calibrate(estimator, buffer)
    assert first == again  # the whole certificate: bias, counts, bound
    retrained = train_estimator(buffer, seed=0)
    for (name, a), (_, b) in zip(estimator.named_parameters(), retrained.named_parameters()):
        assert torch.equal(a, b), name
    assert calibrate(retrained, buffer) == first
    assert first.bias == float(estimator.calibration_bias)
    other = train_estimator(buffer, seed=1)
    assert not torch.equal(other.module.trunk[-1].weight, estimator.module.trunk[-1].weight)
    assert calibrate(other, buffer).bias != first.bias


def filtered_evaluation(seed: int) -> tuple[dict, torch.Tensor]:
    base = ToyNavigationEnv(num_envs=4, horizon=30, seed=123)
    env = TransformedEnv(base, DefaultActionTransform())
    estimator = first_order_lidar_estimator(base)
    estimator.set_calibration_bias(-0.005)  # slightly optimistic: some costs, some rejections
    policy = TensorDictSequential(
        ToyNavigationGaussianActor(base, avoidance=0.0, scale=0.6),
        CPFFilter(GaussianGridCandidates(2, step=0.25), estimator),
    )
    results = evaluate_policy(env, policy, num_episodes=8, max_steps=30, seed=seed,
                              progress=False)
    summary = results.summary(delta=0.05, horizon=30)
    summary.pop("wall_time_s")
    return summary, torch.stack([results.reward_return, results.cost_return,
                                 results.accepted_mass_fraction])


def test_evaluation_figures_are_reproducible():
    summary, per_episode = filtered_evaluation(seed=7)
    again, per_episode_again = filtered_evaluation(seed=7)
    assert summary == again
    assert torch.equal(per_episode, per_episode_again)
    _, other = filtered_evaluation(seed=8)
    assert not torch.equal(per_episode, other)


def test_guarantee_case_is_reproducible():
    case = GuaranteeCase(dataset_episodes=16, estimator="undertrained", delta=0.08, w_bar=3.0,
                         deploy_episodes=6, horizon=30)

    def figures(result) -> dict:
        out = result.as_dict()
        out.pop("wall_time_s")
        return out

    first = figures(run_guarantee_case(case))
    assert figures(run_guarantee_case(case)) == first
    other = figures(run_guarantee_case(dataclasses.replace(case, deploy_seed=2)))
    assert other != first


def test_safety_gymnasium_dataset_does_not_depend_on_workers():
    serial = generate_dataset("PointGoal1", 2, seed=0, max_steps=50, workers=1, progress=False)
    parallel = generate_dataset("PointGoal1", 2, seed=0, max_steps=50, workers=2,
                                progress=False)
    assert_identical(serial, parallel)
    other = generate_dataset("PointGoal1", 1, seed=1, max_steps=50, workers=1, progress=False)
    assert not torch.equal(other["observation"], serial["observation"][:50])


@pytest.mark.slow
def test_safety_gymnasium_dataset_assembled_from_several_worker_chunks():
    # 6 episodes make two chunks (4 + 2) that finish in any order in the two workers
    serial = generate_dataset("PointGoal1", 6, seed=2, max_steps=30, workers=1, progress=False)
    parallel = generate_dataset("PointGoal1", 6, seed=2, max_steps=30, workers=2,
                                progress=False)
    assert_identical(serial, parallel)
