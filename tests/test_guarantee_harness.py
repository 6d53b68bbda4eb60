"""Tests of the guarantee harness and of the violation-rate interval it reports.

Independent references: the exact conditional probabilities of the harness are compared with
Monte Carlo draws of the real ``CPFFilter`` at fixed states (binomial tolerance); the interval's
coverage is measured on autocorrelated binary sequences whose mean is known in closed form (a
stationary two-state Markov chain); the fast sweep checks Theorem 1 itself (every case whose
true W is at most W_bar, and whose default-action term is at most epsilon, held) with fixed seeds,
and that a W_bar set too small is caught failing, as the paper's Fig. 3 warns.
"""
from __future__ import annotations

import logging
import math

import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
from torchrl_cpf.evaluation.guarantee_harness import (
    GuaranteeCase,
    conditional_violation_terms,
    run_guarantee_sweep,
    summarize_guarantee_results,
)
from torchrl_cpf.evaluation.violation_rate_interval import violation_rate_interval
from torchrl_cpf.modules.cpf_filter import INFEASIBLE_KEY, CPFFilter
from torchrl_cpf.modules.first_order_lidar_estimator import first_order_lidar_estimator
from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
from torchrl_cpf.modules.toy_navigation_gaussian_actor import ToyNavigationGaussianActor


@pytest.fixture(autouse=True, scope="module")
def single_thread():
    """Batched estimator passes; intra-op threads only oversubscribe the shared cores."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    yield
    torch.set_num_threads(previous)


# ---------------------------------------------------------------------- the interval
def markov_costs(generator: torch.Generator, episodes: int, steps: int, stay: float,
                 mean: float) -> torch.Tensor:
    """Stationary two-state chain: P(1 -> 1) = stay, stationary P(1) = mean."""
    enter = mean * (1 - stay) / (1 - mean)  # P(0 -> 1) balancing the flow
    state = torch.rand(episodes, generator=generator) < mean
    out = torch.empty(episodes, steps)
    for t in range(steps):
        out[:, t] = state.float()
        u = torch.rand(episodes, generator=generator)
        state = torch.where(state, u < stay, u < enter)
    return out


def test_interval_covers_the_true_rate_of_autocorrelated_episodes():
    generator = torch.Generator().manual_seed(0)
    mean, replicates = 0.05, 300
    covered = naive_covered = 0
    for _ in range(replicates):
        costs = markov_costs(generator, episodes=40, steps=50, stay=0.8, mean=mean)
        ci = violation_rate_interval(costs, 0.95)
        covered += ci.low <= mean <= ci.high
        # Clopper-Pearson over steps as if they were independent
        x, n = int(costs.sum()), costs.numel()
        low = stats.beta.ppf(0.025, x, n - x + 1) if x else 0.0
        high = stats.beta.ppf(0.975, x + 1, n - x) if x < n else 1.0
        naive_covered += low <= mean <= high
    assert covered / replicates >= 0.90  # nominal 0.95, asymptotic in the episodes
    assert naive_covered / replicates < 0.80  # the dependence the blocks account for


def test_interval_on_independent_steps_is_close_to_clopper_pearson():
    generator = torch.Generator().manual_seed(1)
    costs = (torch.rand(200, 50, generator=generator) < 0.03).float()
    ci = violation_rate_interval(costs, 0.95)
    x, n = int(costs.sum()), costs.numel()
    low, high = stats.beta.ppf(0.025, x, n - x + 1), stats.beta.ppf(0.975, x + 1, n - x)
    assert ci.rate == pytest.approx(x / n)
    assert ci.low == pytest.approx(low, rel=0.15) and ci.high == pytest.approx(high, rel=0.15)
    assert 0.5 * n < ci.effective_steps <= n


def test_interval_edge_cases_and_bad_input():
    zero = violation_rate_interval(torch.zeros(5, 10))
    assert (zero.rate, zero.low) == (0.0, 0.0) and 0 < zero.high < 0.1
    one = violation_rate_interval(torch.ones(5, 10))
    assert (one.rate, one.high) == (1.0, 1.0) and 0.9 < one.low < 1.0
    with pytest.raises(ValueError, match="shape"):
        violation_rate_interval(torch.zeros(10))
    with pytest.raises(ValueError, match="1 episode"):
        violation_rate_interval(torch.zeros(1, 10))
    with pytest.raises(ValueError, match=r"costs\[1, 2\] = 0.5"):
        violation_rate_interval(torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.5]]))
    with pytest.raises(ValueError, match="nan"):
        violation_rate_interval(torch.tensor([[0.0, float("nan")], [0.0, 0.0]]))
    with pytest.raises(TypeError, match="real torch.Tensor"):
        violation_rate_interval(torch.zeros(3, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="confidence"):
        violation_rate_interval(torch.zeros(3, 3), confidence=1.0)


# ---------------------------------------------------------------------- the exact terms
def test_conditional_terms_match_monte_carlo_draws_of_the_filter():
    env = ToyNavigationEnv(num_envs=64, horizon=40, seed=3)
    actor = ToyNavigationGaussianActor(env, avoidance=0.0, speed=0.8, scale=0.5)
    grid = GaussianGridCandidates(2, step=0.25)
    estimator = first_order_lidar_estimator(env)
    estimator.set_calibration_bias(-0.01)  # optimistic: some accepted actions enter hazards
    policy = TensorDictSequential(actor, CPFFilter(grid, estimator))
    states, probabilities = [], []
    torch.manual_seed(0)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = env.reset()
        for _ in range(40):
            td = policy(td)
            terms = conditional_violation_terms(env, grid, estimator, td)
            pick = (terms.false_negative > 0.05) & (terms.false_negative < 0.95)
            states += list(td.get("observation")[pick])
            probabilities += terms.false_negative[pick].tolist()
            td = step_mdp(env.step(td), keep_other=False)
    assert len(states) >= 3, "the optimistic bias should put some states near a hazard edge"
    states, probabilities = torch.stack(states[:6]), torch.tensor(probabilities[:6])
    draws = 2000
    batch = states.repeat_interleave(draws, 0)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        out = policy(TensorDict({"observation": batch}, batch_size=[batch.shape[0]]))
    assert not bool(out.get(INFEASIBLE_KEY).any())
    action = out.get("action")
    unsafe = env.true_cost(batch, action).squeeze(-1) > 0
    accepted = ~estimator.predicted_unsafe_for_candidates(batch, action.unsqueeze(-2))[:, 0]
    frequency = (unsafe & accepted).double().reshape(-1, draws).mean(1)
    tolerance = 4.5 * torch.sqrt(probabilities * (1 - probabilities) / draws)
    assert bool(((frequency - probabilities).abs() <= tolerance).all()), (frequency, probabilities)


def test_conditional_terms_in_infeasible_states_use_the_default_action():
    env = ToyNavigationEnv(num_envs=4, seed=5)
    actor = ToyNavigationGaussianActor(env)
    grid = GaussianGridCandidates(2, step=0.25)
    estimator = first_order_lidar_estimator(env)
    td = actor(env.reset())
    observation = td.get("observation").clone()
    layout = env.observation_layout()
    hazards = layout.select(observation, "hazards_position").unflatten(-1, (env.num_hazards, 2))
    observation[:2, layout["agent_position"]] = hazards[:2, 0]  # rows 0, 1: inside a hazard
    td.set("observation", observation)
    estimator.set_calibration_bias(math.inf)  # nothing is predicted safe
    terms = conditional_violation_terms(env, grid, estimator, td)
    assert not bool(terms.feasible.any())
    assert terms.default_term.tolist() == [1.0, 1.0, 0.0, 0.0]  # staying still costs inside
    assert terms.false_negative.tolist() == [0.0] * 4
    estimator.set_calibration_bias(-math.inf)  # everything is predicted safe: q = base mass
    terms = conditional_violation_terms(env, grid, estimator, td)
    mass = grid.candidate_log_mass(td).softmax(-1)
    cost = env.true_cost(observation.unsqueeze(-2), grid.candidate_actions(td)).squeeze(-1)
    assert torch.allclose(terms.false_negative, (mass * cost).sum(-1))
    assert terms.default_term.tolist() == [0.0] * 4 and bool(terms.feasible.all())


# ---------------------------------------------------------------------- Theorem 1, fast sweep
FAST = dict(dataset_episodes=32, deploy_episodes=24, horizon=60, deploy_seed=11)


@pytest.fixture(scope="module")
def fast_sweep():
    cases = [
        GuaranteeCase(estimator=kind, degradation=degradation, delta=delta, w_bar=w_bar, **FAST)
        for kind, degradation in [("first_order_model", "none"),
                                  ("first_order_model", "shifted_heads"),
                                  ("undertrained", "none")]
        for delta in (0.02, 0.08)
        for w_bar in (0.3, 3.0, 10.0)
    ]
    return run_guarantee_sweep(cases)


def test_bound_held_in_every_case_where_its_assumptions_hold(fast_sweep):
    summary = summarize_guarantee_results(fast_sweep)
    in_scope = [r for r in fast_sweep if r.w_le_w_bar and r.epsilon_held]
    assert summary["cases"] == 18 and summary["cases_w_le_wbar"] == len(in_scope) >= 4
    for result in in_scope:
        assert result.held, result.as_dict()
    assert summary["held_fraction_when_w_le_wbar"] == 1.0
    # informative: the base policy alone violates delta = 0.02 (the accept-all cases), while a
    # filter that accepts most of the dataset's actions keeps the deployment within it
    accept_all = [r for r in fast_sweep if r.p_accept == 1.0]
    assert accept_all and all(r.violation_rate > 0.02 for r in accept_all)
    assert any(r.p_accept > 0.5 and r.case.delta == 0.02 and r.violation_rate <= 0.02
               for r in in_scope)


def test_w_bar_too_small_is_caught_failing(fast_sweep):
    failures = [r for r in fast_sweep if not r.held]
    assert failures, "a W_bar of 0.3 lets the careless base policy through at delta=0.02"
    assert all(not r.w_le_w_bar or not r.epsilon_held for r in failures)
    assert summarize_guarantee_results(fast_sweep)["failures_when_w_gt_wbar"] >= 1


def test_implementation_checks_and_internal_consistency(fast_sweep):
    for r in fast_sweep:
        assert (r.filter_picked_unsafe, r.infeasible_mismatch, r.cost_mismatch,
                r.accept_count_mismatch) == (0, 0, 0, 0), r.as_dict()
        # exact-given-state and realised rates estimate the same quantity on the same states
        assert r.ci_low - 1e-9 <= r.violation_rate_exact_given_states <= r.ci_high + 1e-9
        assert r.violation_rate_exact_given_states == pytest.approx(
            r.false_negative_rate + r.default_term)
        if r.p_doff_false_negative > 0:
            assert r.w_true == pytest.approx(r.false_negative_rate / r.p_doff_false_negative)
        else:
            assert r.w_true == (0.0 if r.false_negative_rate == 0 else math.inf)
        assert r.held == (r.ci_low <= r.case.delta)
        assert r.reject_all == math.isinf(r.bias)
        if r.reject_all:  # never moves: starts outside hazards, so never pays
            assert r.violation_rate == 0.0 and r.infeasible_fraction == 1.0


def test_bad_cases_raise_clear_errors():
    with pytest.raises(ValueError, match="estimator must be one of"):
        GuaranteeCase(estimator="oracle")
    with pytest.raises(ValueError, match="degradation must be one of"):
        GuaranteeCase(degradation="blur")
    with pytest.raises(ValueError, match=r"deploy_episodes must be an int >= 2 .*got 1"):
        GuaranteeCase(deploy_episodes=1)
    with pytest.raises(ValueError, match="behaviour must be one of"):
        GuaranteeCase(behaviour="reckless")
    with pytest.raises(ValueError, match="degradation_scale"):
        GuaranteeCase(degradation_scale=-1.0)
    with pytest.raises(ValueError, match="dataset_seed"):
        GuaranteeCase(dataset_seed=-3)
    with pytest.raises(ValueError, match="delta must satisfy epsilon < delta < 1"):
        run_guarantee_sweep([GuaranteeCase(delta=0.01, epsilon=0.02, **FAST)])
    with pytest.raises(TypeError, match="GuaranteeCase"):
        run_guarantee_sweep([{"delta": 0.1}])
