"""CPFFilter(compile=True) and the filter's once-per-call input checks (issue 6)."""
from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cpf.modules.cpf_filter import CPFFilter
from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator

OBS_DIM = 6


@pytest.fixture(autouse=True, scope="module")
def single_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def residual_estimator() -> SafetyMarginEstimator:
    torch.manual_seed(0)
    return SafetyMarginEstimator(OBS_DIM, 2, safety_indices=[2, 3, 4], margins=0.5,
                                 hidden_sizes=(32, 32), residual=True, heads="max",
                                 max_change=0.3)


def gaussian_states(n: int, seed: int) -> TensorDict:
    generator = torch.Generator().manual_seed(seed)
    loc = torch.randn(n, 2, generator=generator) * 0.5
    return TensorDict({
        "observation": torch.rand(n, OBS_DIM, generator=generator),
        "loc": loc,
        "scale": 0.2 + torch.rand(n, 2, generator=generator) * 0.5,
        "action": torch.tanh(loc),
    }, [n])


def test_compiled_filter_makes_the_eager_filters_decisions():
    """Same states, same seed: the compiled estimator kernel gives the eager decisions in
    every mode, at a bias where the states range from all safe to infeasible."""
    estimator = residual_estimator()
    grid = GaussianGridCandidates(2, half_width=1.0, step=0.1)  # 21 x 21
    td = gaussian_states(64, seed=1)
    with torch.no_grad():
        d = estimator.unsafe_logit_for_candidates(td["observation"], grid.candidate_actions(td))
    estimator.set_calibration_bias(-float(d.median()))
    # native=False: the native first round draws with its own random stream (same law)
    eager = CPFFilter(grid, estimator, native=False)
    compiled = CPFFilter(grid, estimator, compile=True)
    infeasible = 0
    for mode in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
        with set_exploration_type(mode):
            torch.manual_seed(5)
            a = eager(td.clone())
            torch.manual_seed(5)
            b = compiled(td.clone())
        assert torch.equal(a["cpf", "candidate_index"], b["cpf", "candidate_index"])
        assert torch.equal(a["cpf", "infeasible"], b["cpf", "infeasible"])
        torch.testing.assert_close(a["action"], b["action"])
        infeasible += int(a["cpf", "infeasible"].sum())
    assert 0 < infeasible < 2 * 64  # the bias leaves both kinds of state
    assert compiled._compiled_kernel is not None  # the compiled kernel did the evaluations
    assert compiled._compiled_bounds is not None  # and the compiled bounds the precheck
    clone = copy.deepcopy(compiled)  # a compiled filter copies (and compiles again on use)
    assert clone._compiled_kernel is None and clone._compiled_bounds is None and clone.compile


def test_compiled_bounds_follow_the_weights_and_hold_the_network():
    """The compiled precheck bounds read the weights as inputs: after an in-place change of
    a weight they are the eager bounds of the new network (a stale copy would be unsound)."""
    estimator = residual_estimator()
    grid = GaussianGridCandidates(2, half_width=1.0, step=0.1)
    td = gaussian_states(5, seed=2)
    compiled = CPFFilter(grid, estimator, compile=True)
    lo, hi = compiled._precheck_blocks(torch.device("cpu"))
    low, high = grid.shared_block_action_bounds(td, lo, hi)
    observation = td["observation"]
    for step in range(2):
        if step:
            with torch.no_grad():
                estimator.module.trunk[1].weight.mul_(1.5)
        lower, upper = compiled._bounds(observation, low, high)
        eager_lower, eager_upper = estimator.unsafe_logit_bounds(observation, low, high)
        torch.testing.assert_close(lower, eager_lower, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(upper, eager_upper, rtol=1e-12, atol=1e-12)
        with torch.no_grad():  # and they hold every candidate's d
            d = estimator.unsafe_logit_for_candidates(observation, grid.candidate_actions(td))
        member = compiled._precheck_block_table(torch.device("cpu"))[2]
        assert bool((d >= lower[:, member]).all() and (d <= upper[:, member]).all())


def test_max_change_survives_a_state_dict_round_trip_into_a_new_estimator():
    """The bounded change reads a cached float; load_state_dict must refresh it."""
    source = residual_estimator()
    source.set_max_change(0.05)
    target = SafetyMarginEstimator(OBS_DIM, 2, safety_indices=[2, 3, 4], margins=0.5,
                                   hidden_sizes=(32, 32), residual=True, heads="max")
    target.load_state_dict(source.state_dict())
    s, a = torch.rand(7, OBS_DIM), torch.rand(7, 9, 2) * 2 - 1
    with torch.no_grad():
        expected = source.unsafe_logit_for_candidates(s, a)
        torch.testing.assert_close(target.unchecked_unsafe_logit_for_candidates(s, a), expected)
        change = target._candidate_margins(s, a) - target._current_margins(s).unsqueeze(-2)
    assert float(change.abs().max()) <= 0.05 + 1e-6


def test_errors_compile_and_checked_inputs():
    estimator = residual_estimator()
    grid = GaussianGridCandidates(2, half_width=1.0, step=0.1)
    with pytest.raises(TypeError, match="compile must be a bool, got 1"):
        CPFFilter(grid, estimator, compile=1)

    class DuckEstimator(nn.Module):
        calibration_bias = torch.zeros(())

        def predicted_unsafe_for_candidates(self, observation, actions):
            return torch.zeros(actions.shape[:-1], dtype=torch.bool)

    with pytest.raises(TypeError, match="compile=True needs an estimator with unchecked_.*got DuckEstimator"):
        CPFFilter(grid, DuckEstimator(), compile=True)
    CPFFilter(grid, DuckEstimator())(gaussian_states(3, seed=0))  # duck estimators still work
    td = gaussian_states(3, seed=2)
    td["observation"][2, 4] = float("inf")
    with pytest.raises(ValueError, match=r"observation contains non-finite values \(inf at index \(2, 4\)"):
        CPFFilter(grid, estimator)(td)
    td = gaussian_states(3, seed=2).apply(lambda t: t.double())
    with pytest.raises(TypeError, match="observation has dtype torch.float64"):
        CPFFilter(grid, estimator)(td)
    td = gaussian_states(3, seed=2)
    td["observation"] = td["observation"].double()
    td["loc"] = td["loc"].float()
    with pytest.raises(TypeError, match="observation has dtype torch.float64"):
        CPFFilter(grid, estimator)(td)
    td = gaussian_states(3, seed=2)
    td["loc"], td["scale"] = td["loc"].double(), td["scale"].double()
    with pytest.raises(TypeError, match="action has dtype torch.float64, the estimator's parameters"):
        CPFFilter(grid, estimator)(td)
    wide = CPFFilter(GaussianGridCandidates(3, half_width=1.0, step=0.5), estimator)
    td = gaussian_states(3, seed=2)
    td["loc"], td["scale"], td["action"] = torch.zeros(3, 3), torch.ones(3, 3), torch.zeros(3, 3)
    with pytest.raises(ValueError, match="action must have last dimension 2.*got width 3"):
        wide(td)
