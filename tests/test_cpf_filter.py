from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cpf.modules import cpf_filter as cpf_filter_module
from torchrl_cpf.modules.cpf_filter import CPFFilter
from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
from torchrl_cpf.modules.latent_grid_candidates import LatentGridCandidates
from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator


@pytest.fixture(autouse=True, scope="module")
def single_thread():
    """Large batched evaluations here; intra-op threads only oversubscribe the shared cores."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


RANDOM = ExplorationType.RANDOM
DETERMINISTIC = ExplorationType.DETERMINISTIC
HALF_WIDTH, STEP = 2.0, 0.25  # a 17 x 17 test grid (the paper's 101 x 101 is used where noted)
OFFSETS = np.linspace(-HALF_WIDTH, HALF_WIDTH, 17)


# ---------------------------------------------------------------------- synthetic estimators
def hand_built_estimator(units, head_weights, head_bias, obs_dim=3) -> SafetyMarginEstimator:
    """An estimator with hand-set weights: hidden unit k = relu(w_s . s + w_a . a + b_k), copied
    through an identity second layer, heads = head_weights @ units + head_bias."""
    width = len(units)
    estimator = SafetyMarginEstimator(
        obs_dim, 2, safety_indices=list(range(len(head_bias))), margins=0.0,
        hidden_sizes=[width, width],
    )
    net = estimator.module
    with torch.no_grad():
        obs_weight, action_weight = net.first_layer.weights
        for k, (w_s, w_a, b) in enumerate(units):
            obs_weight[k] = torch.tensor(w_s, dtype=torch.float32)
            net.first_layer.bias[k] = b
            action_weight[k] = torch.tensor(w_a, dtype=torch.float32)
        net.trunk[1].weight.copy_(torch.eye(width))
        net.trunk[1].bias.zero_()
        net.trunk[3].weight.copy_(torch.tensor(head_weights, dtype=torch.float32))
        net.trunk[3].bias.copy_(torch.tensor(head_bias, dtype=torch.float32))
    return estimator


def quadrant_estimator() -> SafetyMarginEstimator:
    """z = [a_x - s_0, a_y - s_1]: predicted safe iff a_x <= s_0 - b and a_y <= s_1 - b."""
    units = [([-1, 0, 0], [1, 0], 10.0), ([0, -1, 0], [0, 1], 10.0)]
    return hand_built_estimator(units, [[1, 0], [0, 1]], [-10.0, -10.0])


def two_tailed_estimator() -> SafetyMarginEstimator:
    """z = s_0 - |a_x|: predicted safe iff |a_x| >= s_0 - b (a non-convex safe set)."""
    units = [([0, 0, 0], [1, 0], 0.0), ([0, 0, 0], [-1, 0], 0.0), ([1, 0, 0], [0, 0], 0.0)]
    return hand_built_estimator(units, [[-1, -1, 1]], [0.0])


# ---------------------------------------------------------------------- reference (numpy/scipy)
def axis_reference(mu, sigma, offsets=OFFSETS, step=STEP):
    points = mu + offsets
    mass = stats.norm.cdf(points + step / 2, mu, sigma) - stats.norm.cdf(points - step / 2, mu, sigma)
    return mass, np.tanh(points)


def quadrant_reference(mu, sigma, thresholds, offsets=OFFSETS, step=STEP):
    mx, ax = axis_reference(mu[0], sigma[0], offsets, step)
    my, ay = axis_reference(mu[1], sigma[1], offsets, step)
    mass = np.outer(mx, my).reshape(-1)
    safe = np.outer(ax <= thresholds[0], ay <= thresholds[1]).reshape(-1)
    return mass, safe


def midpoint_threshold(mu, index):
    """A threshold strictly between the squashed actions of grid points index and index + 1."""
    actions = np.tanh(mu + OFFSETS)
    return float(0.5 * (actions[index] + actions[index + 1]))


def states(n, mu, sigma, thresholds):
    observation = torch.tensor([thresholds[0], thresholds[1], 0.0], dtype=torch.float32)
    loc = torch.tensor(mu, dtype=torch.float32)
    return TensorDict(
        {
            "observation": observation.expand(n, 3).clone(),
            "loc": loc.expand(n, 2).clone(),
            "scale": torch.tensor(sigma, dtype=torch.float32).expand(n, 2).clone(),
            "action": torch.tanh(loc).expand(n, 2).clone(),
        },
        [n],
    )


def chi_square_pvalue(counts, probs):
    """Goodness of fit; cells with expected count < 5 are pooled into one, and a pool still
    expected below 5 joins the smallest kept cell (a stray draw in a pool expected at 0.004
    would otherwise reject a correct law)."""
    expected = probs / probs.sum() * counts.sum()
    keep = expected >= 5
    f_obs, f_exp = counts[keep].astype(float), expected[keep]
    if (~keep).any() and expected[~keep].sum() > 0:
        pool_obs, pool_exp = counts[~keep].sum(), expected[~keep].sum()
        if pool_exp >= 5 or f_exp.size < 2:
            f_obs, f_exp = np.append(f_obs, pool_obs), np.append(f_exp, pool_exp)
        else:
            smallest = int(np.argmin(f_exp))
            f_obs[smallest] += pool_obs
            f_exp = f_exp.copy()
            f_exp[smallest] += pool_exp
    return float(stats.chisquare(f_obs, f_exp).pvalue)


def make_filter(estimator, fast=True, grid=None, **kwargs):
    grid = grid if grid is not None else GaussianGridCandidates(2, half_width=HALF_WIDTH, step=STEP)
    return CPFFilter(grid, estimator, fast=fast, **kwargs)


def eager_filter(estimator, fast=True, grid=None, **kwargs):
    """:func:`make_filter` on the PyTorch path (``native=False``): for the tests of its rounds,
    searches and prechecks, which the native kernel's sweep of the whole grid replaces."""
    return make_filter(estimator, fast=fast, grid=grid, native=False, **kwargs)


def EagerCPFFilter(*args, **kwargs):  # noqa: N802 (reads as the class it builds)
    """``CPFFilter(..., native=False)`` (see :func:`eager_filter`)."""
    return CPFFilter(*args, native=False, **kwargs)


MU, SIGMA = (0.1, -0.2), (0.6, 0.6)
STATE_KINDS = {
    # threshold index on the x axis (the y threshold admits everything): mass of the safe set
    "most": (13, 5.0),  # ~0.99 of the mass is safe
    "few": (2, 5.0),  # ~0.01
    "very_few": (0, 5.0),  # ~1e-3: most rows reach the fallback
}


# ---------------------------------------------------------------------- RANDOM: eq. (3)
@pytest.mark.parametrize("kind", list(STATE_KINDS))
@pytest.mark.parametrize("fast", [False, True])
def test_random_action_distribution_is_the_renormalised_safe_mass(kind, fast):
    torch.manual_seed(1234)
    index, ty = STATE_KINDS[kind]
    thresholds = (midpoint_threshold(MU[0], index), ty)
    mass, safe = quadrant_reference(MU, SIGMA, thresholds)
    policy = make_filter(quadrant_estimator(), fast=fast)
    td = states(12_000, MU, SIGMA, thresholds)
    with set_exploration_type(RANDOM):
        policy(td)
    chosen = td["cpf", "candidate_index"][:, 0].numpy()
    assert not td["cpf", "infeasible"].any()
    assert safe[chosen].all()  # every action is predicted safe
    counts = np.bincount(chosen, minlength=mass.size)
    target = np.where(safe, mass, 0.0)
    assert chi_square_pvalue(counts[safe], target[safe]) > 1e-3
    # the written action is the chosen candidate's squashed grid point
    grid = policy.candidates
    expected_action = grid.candidate_actions(td, td["cpf", "candidate_index"])[:, 0]
    torch.testing.assert_close(td["action"], expected_action)
    # power check: the same samples reject a uniform law over the safe candidates
    assert chi_square_pvalue(counts[safe], np.ones(int(safe.sum()))) < 1e-6


def test_fast_and_full_grid_samples_are_the_same_law():
    torch.manual_seed(7)
    thresholds = (midpoint_threshold(MU[0], 2), midpoint_threshold(MU[1], 12))
    td_fast = states(12_000, MU, SIGMA, thresholds)
    td_full = td_fast.clone()
    with set_exploration_type(RANDOM):
        make_filter(quadrant_estimator(), fast=True)(td_fast)
        make_filter(quadrant_estimator(), fast=False)(td_full)
    n = 17 * 17
    a = np.bincount(td_fast["cpf", "candidate_index"][:, 0].numpy(), minlength=n)
    b = np.bincount(td_full["cpf", "candidate_index"][:, 0].numpy(), minlength=n)
    used = (a + b) >= 10
    table = np.stack([np.append(a[used], a[~used].sum()), np.append(b[used], b[~used].sum())])
    table = table[:, table.sum(0) > 0]
    assert stats.chi2_contingency(table).pvalue > 1e-3


@pytest.mark.parametrize("native", [False, True])
def test_random_on_the_paper_grid_fast_path(native):
    """The law on the paper's grid in a state with ~1% of the mass safe: the PyTorch path's
    rounds and search evaluate a fraction of the grid; the native path sweeps it."""
    torch.manual_seed(3)
    grid = GaussianGridCandidates(2)  # 101 x 101, step 0.04
    offsets = np.linspace(-2, 2, 101)
    mu, sigma = (0.3, 0.0), (0.5, 0.7)
    actions_x = np.tanh(mu[0] + offsets)
    tx = float(0.5 * (actions_x[20] + actions_x[21]))  # safe: x offsets <= -1.2 (~1% of mass)
    policy = CPFFilter(grid, quadrant_estimator(), native=native)
    td = states(10_000, mu, sigma, (tx, 5.0))
    with set_exploration_type(RANDOM):
        policy(td)
    mass, safe = quadrant_reference(mu, sigma, (tx, 5.0), offsets, 0.04)
    chosen = td["cpf", "candidate_index"][:, 0].numpy()
    assert safe[chosen].all()
    # bin by the x index of the chosen candidate (21 safe columns)
    column = chosen // 101
    counts = np.bincount(column, minlength=101)[:21]
    target = mass.reshape(101, 101).sum(1)[:21]
    assert chi_square_pvalue(counts, target) > 1e-3
    if not native:
        assert td["cpf", "num_evaluated"].double().mean().item() < 0.2 * grid.num_candidates


def test_all_safe_bias_gives_the_base_distribution():
    torch.manual_seed(11)
    estimator = quadrant_estimator()
    estimator.set_calibration_bias(-math.inf)
    td = states(20_000, MU, SIGMA, (-5.0, -5.0))  # without the bias nothing would be safe
    policy = make_filter(estimator)
    with set_exploration_type(RANDOM):
        policy(td)
    mass, _ = quadrant_reference(MU, SIGMA, (5.0, 5.0))
    counts = np.bincount(td["cpf", "candidate_index"][:, 0].numpy(), minlength=mass.size)
    assert chi_square_pvalue(counts, mass) > 1e-3
    first_round = policy.draws_per_round[0]
    # The first round always accepts (the whole-grid bound is only for the rejected rows).
    assert (td["cpf", "num_evaluated"] == first_round).all()


def test_bias_shifts_the_safe_set():
    # With bias b the safe set is a_x <= s_0 - b: bias 0.5 on threshold t + 0.5 equals bias 0 on t.
    torch.manual_seed(5)
    t = midpoint_threshold(MU[0], 8)
    shifted = quadrant_estimator()
    shifted.set_calibration_bias(0.5)
    td_a = states(3, MU, SIGMA, (t + 0.5, 5.5))
    td_b = states(3, MU, SIGMA, (t, 5.0))
    with set_exploration_type(DETERMINISTIC):
        make_filter(shifted, fast=False)(td_a)
        make_filter(quadrant_estimator(), fast=False)(td_b)
    assert torch.equal(td_a["cpf", "candidate_index"], td_b["cpf", "candidate_index"])
    torch.testing.assert_close(td_a["cpf", "accept_rate"], td_b["cpf", "accept_rate"])


# ---------------------------------------------------------------------- statistics
def test_full_grid_statistics_are_exact():
    thresholds = (midpoint_threshold(MU[0], 5), midpoint_threshold(MU[1], 10))
    td = states(2, MU, SIGMA, thresholds)
    with set_exploration_type(RANDOM):
        make_filter(quadrant_estimator(), fast=False, interval_leaf_size=16)(td)
    mass, safe = quadrant_reference(MU, SIGMA, thresholds)
    assert td["cpf", "accept_rate"][0].item() == pytest.approx(safe.mean(), rel=1e-6)
    assert td["cpf", "safe_mass"][0].item() == pytest.approx(mass[safe].sum(), rel=1e-5)
    assert td["cpf", "accepted_mass_fraction"][0].item() == pytest.approx(
        mass[safe].sum() / mass.sum(), rel=1e-5
    )
    assert td["cpf", "grid_outside_mass"][0].item() == pytest.approx(1 - mass.sum(), abs=1e-6)
    assert bool(td["cpf", "grid_evaluated"].all())
    assert td["cpf", "num_evaluated"][0].item() < 17 * 17  # interval pruning skipped blocks
    unpruned = states(2, MU, SIGMA, thresholds)
    with set_exploration_type(RANDOM):
        make_filter(quadrant_estimator(), fast=False, interval_pruning=False)(unpruned)
    assert unpruned["cpf", "num_evaluated"][0].item() == 17 * 17
    for key in ["accept_rate", "safe_mass", "accepted_mass_fraction", "infeasible"]:
        assert torch.equal(unpruned["cpf", key], td["cpf", key]), key
    # estimator calls split into chunks of 7 pairs (across and within rows): the same results
    chunked = states(2, MU, SIGMA, thresholds)
    with set_exploration_type(RANDOM):
        make_filter(quadrant_estimator(), fast=False, interval_pruning=False,
                    evaluation_chunk=7)(chunked)
    for key in ["accept_rate", "safe_mass", "accepted_mass_fraction", "infeasible"]:
        assert torch.equal(chunked["cpf", key], td["cpf", key]), key


def test_fast_path_statistics_estimate_the_accepted_mass():
    torch.manual_seed(2)
    thresholds = (midpoint_threshold(MU[0], 9), 5.0)
    td = states(4000, MU, SIGMA, thresholds)
    with set_exploration_type(RANDOM):
        make_filter(quadrant_estimator())(td)
    mass, safe = quadrant_reference(MU, SIGMA, thresholds)
    true_fraction = mass[safe].sum() / mass.sum()
    decided = ~td["cpf", "grid_evaluated"][:, 0]
    assert decided.all()  # half the mass is safe: never reaches the fallback
    estimate = td["cpf", "accepted_mass_fraction"][decided, 0].double()
    assert abs(estimate.mean().item() - true_fraction) < 0.01
    assert bool(torch.isnan(td["cpf", "accept_rate"][decided]).all())


@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC])
def test_accept_rate_samples_estimate_the_exact_accept_rate_without_changing_the_law(mode):
    torch.manual_seed(3)
    thresholds = (midpoint_threshold(MU[0], 7), midpoint_threshold(MU[1], 11))
    mass, safe = quadrant_reference(MU, SIGMA, thresholds)
    td = states(3000, MU, SIGMA, thresholds)
    with set_exploration_type(mode):  # the eager path (the native round: its own test file)
        make_filter(quadrant_estimator(), accept_rate_samples=16, native=False)(td)
    fast_rows = ~td["cpf", "grid_evaluated"][:, 0]
    assert fast_rows.all()
    estimate = td["cpf", "accept_rate"][:, 0].double()
    assert bool(torch.isfinite(estimate).all())
    # mean of 3000 binomial(16, p) / 16 estimates: standard error sqrt(p (1 - p) / 48000)
    p = safe.mean()
    assert abs(estimate.mean().item() - p) < 4 * np.sqrt(p * (1 - p) / 48000)
    # the decisions do not depend on the extra draws: the same law as without them
    torch.manual_seed(3)
    plain = states(3000, MU, SIGMA, thresholds)
    with set_exploration_type(mode):
        make_filter(quadrant_estimator(), native=False)(plain)
    if mode == DETERMINISTIC:
        assert torch.equal(td["cpf", "candidate_index"], plain["cpf", "candidate_index"])
    else:
        n = len(mass)
        counts = np.bincount(td["cpf", "candidate_index"][:, 0].numpy(), minlength=n)
        assert chi_square_pvalue(counts, np.where(safe, mass, 0.0)) > 1e-3
    assert (td["cpf", "num_evaluated"] == plain["cpf", "num_evaluated"] + 16).all()
    # full-grid rows keep the exact value
    full = states(2, MU, SIGMA, thresholds)
    with set_exploration_type(mode):
        make_filter(quadrant_estimator(), fast=False, accept_rate_samples=16)(full)
    assert full["cpf", "accept_rate"][0].item() == pytest.approx(safe.mean(), rel=1e-6)


def test_parked_and_unparked_rows_reaching_the_fallback_keep_their_own_decisions():
    """Every row rejects its first round; the narrow infeasible rows skip the second round, the
    wide feasible ones take it: both must come back to the fallback as their own rows."""
    wide = states(5, MU, (0.6, 0.6), (midpoint_threshold(MU[0], 0), 5.0))  # ~1e-3 safe
    narrow = states(5, MU, (0.02, 0.02), (-5.0, -5.0))  # infeasible
    td0 = torch.cat([wide, narrow])[torch.tensor([0, 5, 1, 6, 2, 7, 3, 8, 4, 9])]
    expected = torch.tensor([False, True] * 5)
    for seed in range(20):
        torch.manual_seed(seed)
        td = td0.clone()
        with set_exploration_type(RANDOM):
            make_filter(quadrant_estimator())(td)
        assert torch.equal(td["cpf", "infeasible"][:, 0], expected), seed


def test_concentrated_rows_that_often_hit_keep_the_law():
    """A narrow policy with safe cells next to its mode: ~30% of the rows are decided by their
    first round, most others are concentrated. Parking a decided row (and skipping its safe
    draw) would bias the law: the safe cell of highest mass must keep its share of q."""
    mu, sigma = (0.1, -0.2), (0.12, 0.12)
    thresholds = (midpoint_threshold(mu[0], 7), midpoint_threshold(mu[1], 7))
    mass, safe = quadrant_reference(mu, sigma, thresholds)
    torch.manual_seed(0)
    td = states(6_000, mu, sigma, thresholds)
    with set_exploration_type(RANDOM):
        make_filter(quadrant_estimator())(td)
    chosen = td["cpf", "candidate_index"][:, 0].numpy()
    assert safe[chosen].all()
    decided_first = (td["cpf", "num_evaluated"][:, 0] == 16).double().mean().item()
    assert 0.15 < decided_first < 0.6
    q = np.where(safe, mass, 0.0) / mass[safe].sum()
    top = int(np.argmax(q))
    share = (chosen == top).mean()
    assert abs(share - q[top]) < 4 * np.sqrt(q[top] * (1 - q[top]) / chosen.size)


def test_a_row_decided_by_the_second_round_pools_both_rounds_draws():
    """``accepted_mass_fraction`` of a row that the second round decided is its safe draws over
    all 272 draws, whether or not another row of the batch was decided by the first round."""
    few = states(1, MU, SIGMA, (midpoint_threshold(MU[0], 2), 5.0))
    most = states(1, MU, SIGMA, (midpoint_threshold(MU[0], 13), 5.0))
    policy = eager_filter(quadrant_estimator())
    seen = 0
    for seed in range(200):
        for td in (few.clone(), torch.cat([few, most])):
            torch.manual_seed(seed)
            with set_exploration_type(RANDOM):
                policy(td)
            if int(td["cpf", "num_evaluated"][0]) == 16 + 256:  # decided by the second round
                seen += 1
                count = td["cpf", "accepted_mass_fraction"][0].double().item() * 272
                assert abs(count - round(count)) < 1e-3 and round(count) >= 1, seed
    assert seen > 50


def test_infeasible_rows_with_concentrated_draws_are_proved_before_the_second_round():
    """Every candidate unsafe by a wide margin: the precheck proves every row. A narrow policy's
    16 first draws hit one cell, so it is proved at once (16 draws and 16 block bounds); a wide
    policy's draws are spread, so it takes the second round first (where a feasible state
    with little safe mass is usually decided, without the bound call)."""
    torch.manual_seed(2)
    td = torch.cat([states(20, MU, (0.02, 0.02), (-5.0, -5.0)),
                    states(20, MU, (1.5, 1.5), (-5.0, -5.0))])
    with set_exploration_type(RANDOM):
        eager_filter(quadrant_estimator())(td)
    assert td["cpf", "infeasible"].all() and td["cpf", "grid_evaluated"].all()
    cost = td["cpf", "num_evaluated"][:, 0]
    assert (cost[:20] == 16 + 16).all() and (cost[20:] == 16 + 256 + 16).all()


def test_accept_rate_draws_of_the_first_round_give_way_to_the_exact_rate():
    """RANDOM evaluates the uniform accept-rate draws with its first round; the rows that the
    full grid decides afterwards report the exact rate instead, the others the estimate."""
    torch.manual_seed(9)
    thresholds = (midpoint_threshold(MU[0], 2), 5.0)  # ~1% of the mass is safe
    _, safe = quadrant_reference(MU, SIGMA, thresholds)
    td = states(400, MU, SIGMA, thresholds)
    policy = make_filter(quadrant_estimator(), accept_rate_samples=16, draws_per_round=(2,),
                         random_fallback="full_grid")
    with set_exploration_type(RANDOM):
        policy(td)
    rate = td["cpf", "accept_rate"][:, 0].double()
    on_grid = td["cpf", "grid_evaluated"][:, 0]
    assert 50 < int(on_grid.sum()) < 400  # both kinds of row
    torch.testing.assert_close(rate[on_grid], torch.full_like(rate[on_grid], safe.mean()),
                               rtol=1e-6, atol=0.0)
    sixteenths = rate[~on_grid] * 16
    assert torch.equal(sixteenths, sixteenths.round())


# ---------------------------------------------------------------------- RANDOM: the search fallback
def two_tailed_states(n, mu, sigma, level):
    """States of :func:`two_tailed_estimator`: predicted safe iff ``|a_x| >= level``."""
    return states(n, mu, sigma, (level, 0.0))


SEARCH_CASES = {
    # (estimator, state builder, mu, sigma, threshold): the safe set and how spread its mass is;
    # the quadrant's threshold is an x grid index (midpoint_threshold), the two-tailed one a level
    "quadrant_half": (quadrant_estimator, states, (0.1, -0.2), (0.6, 0.6), 8),
    "quadrant_tail": (quadrant_estimator, states, (0.1, -0.2), (0.6, 0.6), 3),
    "two_tailed_narrow": (two_tailed_estimator, two_tailed_states, (0.2, 0.0), (0.3, 0.9), 0.3),
    "two_tailed_wide": (two_tailed_estimator, two_tailed_states, (0.0, 0.1), (1.5, 1.5), 0.5),
}


def _search_case(name, n):
    make_estimator, build, mu, sigma, threshold = SEARCH_CASES[name]
    if make_estimator is quadrant_estimator:
        thresholds = (midpoint_threshold(mu[0], threshold), 5.0)
        mass, safe = quadrant_reference(mu, sigma, thresholds)
        return make_estimator(), build(n, mu, sigma, thresholds), mass, safe
    mx, ax = axis_reference(mu[0], sigma[0])
    my, _ = axis_reference(mu[1], sigma[1])
    mass = np.outer(mx, my).reshape(-1)
    safe = np.outer(np.abs(ax) >= threshold, np.ones(17, dtype=bool)).reshape(-1)
    return make_estimator(), build(n, mu, sigma, threshold), mass, safe


@pytest.mark.parametrize("chunk", [1, 4])
@pytest.mark.parametrize("case", list(SEARCH_CASES))
def test_random_search_fallback_is_the_renormalised_safe_mass(case, chunk):
    """One draw per row, then the mass-order search: most rows are decided by the inverse-CDF
    draw over several chunks (chunk 1: the 4, then 16 highest masses, then the other 269 of
    the 289 candidates in index order)."""
    torch.manual_seed(5)
    estimator, td, mass, safe = _search_case(case, 12_000)
    policy = eager_filter(estimator, draws_per_round=(1,), deterministic_chunk=chunk)
    with set_exploration_type(RANDOM):
        policy(td)
    chosen = td["cpf", "candidate_index"][:, 0].numpy()
    assert not td["cpf", "infeasible"].any() and safe[chosen].all()
    searched = td["cpf", "num_evaluated"][:, 0] > 1
    assert searched.double().mean() > 0.2  # the search decided a good share of the rows
    assert not td["cpf", "grid_evaluated"].any()  # none went to the full grid
    counts = np.bincount(chosen, minlength=mass.size)
    assert chi_square_pvalue(counts[safe], mass[safe]) > 1e-3
    # the searched rows alone follow the law too (the rounds' rejections do not bias them)
    searched_counts = np.bincount(chosen[searched.numpy()], minlength=mass.size)
    assert chi_square_pvalue(searched_counts[safe], mass[safe]) > 1e-3
    grid = policy.candidates
    torch.testing.assert_close(td["action"],
                               grid.candidate_actions(td, td["cpf", "candidate_index"])[:, 0])


def band_estimator() -> SafetyMarginEstimator:
    """Predicted safe iff ``s_0 <= |a_x| <= s_1`` and ``a_y <= s_2`` (three heads)."""
    units = [([0, 0, 0], [1, 0], 0.0), ([0, 0, 0], [-1, 0], 0.0), ([1, 0, 0], [0, 0], 0.0),
             ([0, 1, 0], [0, 0], 0.0), ([0, 0, -1], [0, 1], 10.0)]
    return hand_built_estimator(units, [[-1, -1, 1, 0, 0], [1, 1, 0, -1, 0], [0, 0, 0, 0, 1]],
                                [0.0, 0.0, -10.0])


def test_search_skips_each_rows_own_rejected_draws():
    """Two kinds of state interleaved in one batch, several passes of 7 rows: the draws that a
    row of kind A rejected are safe for kind B, so a search that skipped another row's draws
    would bias B (or call it infeasible)."""
    kinds = {"A": ((0.3, 5.0, 5.0), (0.15, 1.5)), "B": ((0.05, 0.3, -0.75), (1.5, 1.5))}
    torch.manual_seed(4)
    n = 16_000
    parts = []
    for observation, sigma in kinds.values():
        parts.append(TensorDict({
            "observation": torch.tensor(observation).expand(n, 3).clone(),
            "loc": torch.zeros(n, 2), "scale": torch.tensor(sigma).expand(n, 2).clone(),
            "action": torch.zeros(n, 2)}, [n]))
    perm = torch.randperm(2 * n)
    td = torch.cat(parts)[perm]
    kind_b = (perm >= n).numpy()
    policy = make_filter(band_estimator(), draws_per_round=(64,), deterministic_chunk=1,
                         max_pairs_per_pass=289 * 7)
    with set_exploration_type(RANDOM):
        policy(td)
    assert not td["cpf", "infeasible"].any()
    chosen = td["cpf", "candidate_index"][:, 0].numpy()
    searched = (td["cpf", "num_evaluated"][:, 0] > 64).numpy()
    for name, rows in (("A", ~kind_b), ("B", kind_b)):
        (s0, s1, s2), sigma = kinds[name]
        mx, ax = axis_reference(0.0, sigma[0])
        my, ay = axis_reference(0.0, sigma[1])
        grid_x, grid_y = np.meshgrid(ax, ay, indexing="ij")
        safe = ((np.abs(grid_x) >= s0) & (np.abs(grid_x) <= s1) & (grid_y <= s2)).reshape(-1)
        mass = np.outer(mx, my).reshape(-1)
        assert safe[chosen[rows]].all()
        assert (rows & searched).sum() > 300, name  # both kinds reach the search
        counts = np.bincount(chosen[rows & searched], minlength=mass.size)
        assert chi_square_pvalue(counts[safe], mass[safe]) > 1e-3, name


def test_search_and_full_grid_fallbacks_are_the_same_law():
    torch.manual_seed(8)
    estimator, td_search, mass, safe = _search_case("two_tailed_wide", 12_000)
    td_grid = td_search.clone()
    with set_exploration_type(RANDOM):
        eager_filter(estimator, draws_per_round=(1,))(td_search)
        eager_filter(estimator, draws_per_round=(1,), random_fallback="full_grid")(td_grid)
    assert td_grid["cpf", "grid_evaluated"].any() and not td_search["cpf", "grid_evaluated"].any()
    a = np.bincount(td_search["cpf", "candidate_index"][:, 0].numpy(), minlength=mass.size)
    b = np.bincount(td_grid["cpf", "candidate_index"][:, 0].numpy(), minlength=mass.size)
    used = (a + b) >= 10
    table = np.stack([np.append(a[used], a[~used].sum()), np.append(b[used], b[~used].sum())])
    assert stats.chi2_contingency(table[:, table.sum(0) > 0]).pvalue > 1e-3


def test_concentrated_rows_skip_the_later_rounds_and_keep_the_law():
    """A narrow policy whose mode is unsafe: the 16 first draws hit a few cells, so the rows go
    to the search without the 256 second-round draws, and the law is still eq. (3)."""
    mu, sigma = (0.1, -0.2), (0.12, 0.12)
    thresholds = (midpoint_threshold(mu[0], 6), 5.0)  # safe: x index <= 6, two cells off the mode
    mass, safe = quadrant_reference(mu, sigma, thresholds)
    evaluated = {}
    for fraction in (0.5, 0.0):
        torch.manual_seed(6)
        td = states(6_000, mu, sigma, thresholds)
        with set_exploration_type(RANDOM):
            eager_filter(quadrant_estimator(), concentrated_draws=fraction)(td)
        chosen = td["cpf", "candidate_index"][:, 0].numpy()
        assert not td["cpf", "infeasible"].any() and safe[chosen].all()
        counts = np.bincount(chosen, minlength=mass.size)
        assert chi_square_pvalue(counts[safe], mass[safe]) > 1e-3, fraction
        evaluated[fraction] = td["cpf", "num_evaluated"].double().mean().item()
    # nearly every row rejects its first round; without the second one it saves 256 evaluations
    assert evaluated[0.5] < evaluated[0.0] - 200


def test_steep_rows_are_searched_in_smaller_chunks_with_the_same_law(monkeypatch):
    """A policy far narrower than the grid cells (the first chunk holds all but a sliver of the
    mass) whose mode is unsafe: the search takes chunks of 4k, 8k, 16k instead of 4k, 16k,
    evaluates less, and the law is eq. (3) either way."""
    mu, sigma = (0.1, -0.2), (0.05, 0.05)
    thresholds = (midpoint_threshold(mu[0], 5), 5.0)  # safe: x index <= 5, three cells off
    mass, safe = quadrant_reference(mu, sigma, thresholds)
    evaluated = {}
    for steep in (True, False):
        if not steep:  # never steep: the standard chunks
            monkeypatch.setattr(cpf_filter_module, "_LOG_STEEP_REST_FRACTION", float("-inf"))
        torch.manual_seed(6)
        td = states(4_000, mu, sigma, thresholds)
        with set_exploration_type(RANDOM):
            eager_filter(quadrant_estimator(), deterministic_chunk=2)(td)
        chosen = td["cpf", "candidate_index"][:, 0].numpy()
        assert not td["cpf", "infeasible"].any() and safe[chosen].all()
        counts = np.bincount(chosen, minlength=mass.size)
        assert chi_square_pvalue(counts[safe], mass[safe]) > 1e-3, steep
        evaluated[steep] = td["cpf", "num_evaluated"].double().mean().item()
    assert evaluated[True] < evaluated[False] - 10


def test_steep_rows_report_the_safe_mass_found_without_tail_draws(monkeypatch):
    """A steep row's unsearched mass is far below the rounding of the safe mass found (the
    policy's cells fall by ~e^-80 per step), so its statistics take no tail draws: the same
    numbers as with them, 16 evaluations fewer, and the full grid's exact accepted mass
    fraction even without ``accept_rate_samples``."""
    mu, sigma = (0.0, 0.0), (0.01, 0.01)
    thresholds = (midpoint_threshold(mu[0], 7), 5.0)  # safe: x index <= 7, next to the mode
    runs = {}
    for name, samples, negligible, fast in (("skip", 16, None, True),
                                            ("draw", 16, float("-inf"), True),
                                            ("none", 0, None, True), ("grid", 0, None, False)):
        if negligible is not None:
            monkeypatch.setattr(cpf_filter_module, "_LOG_NEGLIGIBLE_REST", negligible)
        torch.manual_seed(4)
        td = states(200, mu, sigma, thresholds)  # one pass of rows: the same u for all runs
        with set_exploration_type(RANDOM):
            eager_filter(quadrant_estimator(), fast=fast, accept_rate_samples=samples,
                        deterministic_chunk=1)(td)
        runs[name] = td
        monkeypatch.undo()
    skip, draw = runs["skip"], runs["draw"]
    assert torch.equal(skip["cpf", "candidate_index"], draw["cpf", "candidate_index"])
    saved = draw["cpf", "num_evaluated"] - skip["cpf", "num_evaluated"]
    assert set(saved.unique().tolist()) <= {0, 16} and (saved == 16).float().mean() > 0.5
    searched = saved[:, 0] == 16
    for key in [("cpf", "accepted_mass_fraction"), ("cpf", "safe_mass")]:
        assert torch.equal(skip[key], draw[key]), key
    exact = runs["grid"]["cpf", "accepted_mass_fraction"][0, 0].item()
    assert 0 < exact < 1e-30  # representable in float32, and tiny
    for td in (skip, runs["none"]):
        fraction = td["cpf", "accepted_mass_fraction"][searched, 0]
        assert torch.allclose(fraction, torch.full_like(fraction, exact), rtol=1e-5, atol=0.0)


def test_small_but_not_negligible_unsearched_mass_still_takes_tail_draws():
    """The skip compares the unsearched mass ``T`` with the safe mass found ``C``, at ``e^-50``:
    here ``T ~ e^-38 C`` (and ``~ e^-76`` of the grid's mass), which can move ``C + T f``, so
    without ``accept_rate_samples`` the searched rows report NaN, and with them they draw."""
    mu, sigma = (0.0, 0.0), (0.015, 0.015)
    thresholds = (midpoint_threshold(mu[0], 7), 5.0)  # safe: x index <= 7, next to the mode
    evaluated = {}
    for samples in (0, 16):
        torch.manual_seed(4)
        td = states(200, mu, sigma, thresholds)
        with set_exploration_type(RANDOM):
            eager_filter(quadrant_estimator(), accept_rate_samples=samples,
                        deterministic_chunk=1)(td)
        assert not td["cpf", "infeasible"].any()
        fraction = td["cpf", "accepted_mass_fraction"][:, 0]
        if samples == 0:
            assert bool(fraction.isnan().all())
        else:
            assert bool(torch.isfinite(fraction).all())
        evaluated[samples] = td["cpf", "num_evaluated"][:, 0]
    # the uniform draws (16) and the tail draws (16) on every row
    assert torch.equal(evaluated[16] - evaluated[0], torch.full_like(evaluated[0], 32))


def test_wide_rows_keep_the_standard_search_chunks(monkeypatch):
    """Where the first chunk leaves much of the mass, the steep schedule never applies: the
    same seed gives the same decisions and evaluation counts with it disabled."""
    results = []
    for disabled in (False, True):
        if disabled:
            monkeypatch.setattr(cpf_filter_module, "_LOG_STEEP_REST_FRACTION", float("-inf"))
        torch.manual_seed(5)
        estimator, td, _, _ = _search_case("quadrant_tail", 3_000)
        with set_exploration_type(RANDOM):
            make_filter(estimator, draws_per_round=(1,), deterministic_chunk=1)(td)
        results.append(td)
    assert (results[0]["cpf", "num_evaluated"] > 21).any()  # searches past the second chunk
    for key in [("cpf", "candidate_index"), ("cpf", "num_evaluated")]:
        assert torch.equal(results[0][key], results[1][key])


@pytest.mark.parametrize("case", ["quadrant_tail", "two_tailed_narrow"])
def test_search_fallback_mass_statistics(case):
    """With accept_rate_samples, a searched row's accepted mass fraction is unbiased (found safe
    mass plus the unevaluated mass times the safe fraction of draws from it); without, it is
    exact where the search evaluated every candidate and NaN elsewhere."""
    torch.manual_seed(9)
    estimator, td, mass, safe = _search_case(case, 4_000)
    true_fraction = mass[safe].sum() / mass.sum()
    # chunks of 16, 64, the rest; the eager rounds (native=False), whose random stream this
    # seed was chosen with
    options = dict(draws_per_round=(1,), deterministic_chunk=4, native=False)
    plain = td.clone()
    with set_exploration_type(RANDOM):
        make_filter(estimator, accept_rate_samples=16, **options)(td)
        make_filter(estimator, **options)(plain)
    searched = td["cpf", "num_evaluated"][:, 0] > 1 + 16
    estimate = td["cpf", "accepted_mass_fraction"][searched, 0].double()
    assert searched.sum() > 1000 and bool(torch.isfinite(estimate).all())
    error = 4 * estimate.std().item() / math.sqrt(estimate.numel())
    assert abs(estimate.mean().item() - true_fraction) < error + 1e-6
    searched = plain["cpf", "num_evaluated"][:, 0] > 1
    values = plain["cpf", "accepted_mass_fraction"][searched, 0].double()
    known = torch.isfinite(values)
    assert 0 < known.sum() < 0.9 * values.numel()  # most searches stopped before the end
    assert torch.allclose(values[known], torch.full_like(values[known], true_fraction),
                          rtol=1e-5)
    np.testing.assert_allclose(
        plain["cpf", "safe_mass"][searched, 0].double()[known].numpy(), mass[safe].sum(),
        rtol=1e-5)


# ---------------------------------------------------------------------- DETERMINISTIC
def brute_force_deterministic(log_mass, safe):
    """Index of the safe candidate of largest mass, ties -> lowest index (-1 if none)."""
    out = []
    for lm, s in zip(log_mass, safe):
        if not s.any():
            out.append(-1)
            continue
        best = max(lm[i] for i in range(len(lm)) if s[i])
        out.append(min(i for i in range(len(lm)) if s[i] and lm[i] == best))
    return np.array(out)


@pytest.mark.parametrize("chunk", [1, 3, 16, 128])
def test_deterministic_fast_equals_full_grid_and_brute_force(chunk):
    g = torch.Generator().manual_seed(chunk)
    n = 300
    loc = torch.rand(n, 2, generator=g) * 2 - 1
    sigma = torch.rand(n, 1, generator=g) * 1.2 + 0.05
    scale = sigma.expand(n, 2).clone()  # equal scales: many exact mass ties
    threshold = torch.rand(n, 1, generator=g) * 1.05
    observation = torch.cat([threshold, torch.zeros(n, 2)], -1)
    td = TensorDict({"observation": observation, "loc": loc, "scale": scale}, [n])
    estimator = two_tailed_estimator()
    fast, full = td.clone(), td.clone()
    with set_exploration_type(DETERMINISTIC):
        make_filter(estimator, fast=True, deterministic_chunk=chunk)(fast)
        make_filter(estimator, fast=False)(full)
    # some rows get past the k and 5k highest masses (to the precheck and the search after it)
    chunks = chunk + (5 * chunk if 5 * chunk < 17 * 17 else 0)  # no second chunk past the grid
    assert (fast["cpf", "num_evaluated"] > chunks).any()
    assert torch.equal(fast["cpf", "candidate_index"], full["cpf", "candidate_index"])
    assert torch.equal(fast["cpf", "infeasible"], full["cpf", "infeasible"])
    torch.testing.assert_close(fast["action"], full["action"])
    # brute force over the grid's own masses and an independent safety rule |tanh(x)| >= t
    grid = GaussianGridCandidates(2, half_width=HALF_WIDTH, step=STEP)
    log_mass = grid.candidate_log_mass(td).numpy()
    actions = grid.candidate_actions(td).numpy()
    safe = np.abs(actions[..., 0]) >= threshold.numpy()
    expected = brute_force_deterministic(log_mass, safe)
    ambiguous = np.abs(np.abs(actions[..., 0]) - threshold.numpy()).min(-1) < 1e-5
    got = full["cpf", "candidate_index"][:, 0].numpy()
    assert (got[~ambiguous] == expected[~ambiguous]).all()
    assert full["cpf", "infeasible"].any() and (~full["cpf", "infeasible"]).any()


def tied_mass_states(n: int, seed: int, low: float, span: float) -> TensorDict:
    """``n`` states of the 2-d grid with means on the grid's own points and equal scales, so
    that masses tie in groups of 4 and 8, and thresholds ``s_0`` uniform in ``[low, low +
    span)`` (observation ``[s_0, 0, 0]``, for :func:`two_tailed_estimator` and the like)."""
    g = torch.Generator().manual_seed(seed)
    loc = (torch.randint(-2, 3, (n, 2), generator=g) * STEP).float()
    sigma = torch.rand(n, 1, generator=g) * 1.2 + 0.05
    threshold = torch.rand(n, 1, generator=g) * span + low
    return TensorDict({"observation": torch.cat([threshold, torch.zeros(n, 2)], -1), "loc": loc,
                       "scale": sigma.expand(n, 2).clone()}, [n])


@pytest.mark.parametrize("chunk", [1, 2, 3])
def test_deterministic_search_breaks_mass_ties_at_chunk_boundaries_by_index(chunk):
    """Means on the grid's own points and equal scales: masses tie in groups of 4 and 8, and
    the chunk boundaries of the highest-mass phases and of the search cut through tie groups;
    the answer is still the full grid's (highest mass, then lowest index)."""
    td = tied_mass_states(2000, seed=0, low=-0.5, span=1.6)
    fast, full = td.clone(), td.clone()
    with set_exploration_type(DETERMINISTIC):
        make_filter(two_tailed_estimator(), deterministic_chunk=chunk)(fast)
        make_filter(two_tailed_estimator(), fast=False)(full)
    assert (fast["cpf", "num_evaluated"] > 6 * chunk + 16).sum() > 300  # searched rows
    assert torch.equal(fast["cpf", "candidate_index"], full["cpf", "candidate_index"])
    assert torch.equal(fast["cpf", "infeasible"], full["cpf", "infeasible"])


@pytest.mark.parametrize("first, chunk", [(1, 4), (2, 8), (3, 8), (4, 16), (5, 64)])
def test_deterministic_first_chunk_breaks_mass_ties_by_index_as_the_full_grid(first, chunk):
    """The PyTorch path evaluates the ``first`` highest masses alone before the rest of the
    chunk. Means on the grid's points and equal scales: masses tie in groups of 4 and 8, so the
    head's boundary cuts through tie groups. A row is decided by the head only where a safe
    member's mass exceeds the next mass outside it; every answer is the full grid's and the
    brute force's (highest mass, then lowest index)."""
    td = tied_mass_states(1500, seed=first, low=-0.5, span=1.6)
    threshold = td["observation"][:, :1]
    fast, passes, whole_chunk, full = td.clone(), td.clone(), td.clone(), td.clone()
    with set_exploration_type(DETERMINISTIC):
        eager_filter(two_tailed_estimator(), deterministic_chunk=chunk,
                     deterministic_first_chunk=first)(fast)
        # passes of 3 rows (the grid's 289 candidates each): some decided by the head alone
        eager_filter(two_tailed_estimator(), deterministic_chunk=chunk,
                     deterministic_first_chunk=first, max_pairs_per_pass=289 * 3)(passes)
        eager_filter(two_tailed_estimator(), deterministic_chunk=chunk,
                     deterministic_first_chunk=chunk)(whole_chunk)
        eager_filter(two_tailed_estimator(), fast=False)(full)
    evaluated = fast["cpf", "num_evaluated"][:, 0]
    assert (evaluated == first).sum() > 100  # decided by the head
    assert (evaluated > first).sum() > 100  # the rest of the chunk, and further
    # where the head decides, the whole chunk decided too; elsewhere both evaluate as much
    by_head, whole = evaluated == first, whole_chunk["cpf", "num_evaluated"][:, 0]
    assert (whole[by_head] == chunk).all()
    assert torch.equal(evaluated[~by_head], whole[~by_head])
    for key in (("cpf", "candidate_index"), ("cpf", "infeasible")):
        assert torch.equal(passes[key], full[key])
        assert torch.equal(fast[key], full[key])
        assert torch.equal(whole_chunk[key], full[key])
    torch.testing.assert_close(fast["action"], full["action"])
    grid = GaussianGridCandidates(2, half_width=HALF_WIDTH, step=STEP)
    actions = grid.candidate_actions(td).numpy()
    safe = np.abs(actions[..., 0]) >= threshold.numpy()
    expected = brute_force_deterministic(grid.candidate_log_mass(td).numpy(), safe)
    ambiguous = np.abs(np.abs(actions[..., 0]) - threshold.numpy()).min(-1) < 1e-5
    got = fast["cpf", "candidate_index"][:, 0].numpy()
    assert (got[~ambiguous] == expected[~ambiguous]).all()


def test_deterministic_search_sorting_only_the_open_candidates_breaks_ties_by_index(monkeypatch):
    """Where the precheck and the chunks before it leave at most half of a row's grid open, the
    search sorts only the open candidates (gathered in index order); mass ties still go to the
    lowest index, as on the full grid. One state per call, means on grid points (ties)."""
    n = 400
    td = tied_mass_states(n, seed=1, low=0.6, span=0.3)
    # z = s_0 - |a_x|, s_0 - |a_y|: safe iff |a_x| >= s_0 - b and |a_y| >= s_0 - b, four corners
    # (mass ties between them where the mean is the grid's centre); the precheck proves every
    # block inside either band unsafe
    units = [([0, 0, 0], [1, 0], 0.0), ([0, 0, 0], [-1, 0], 0.0), ([0, 0, 0], [0, 1], 0.0),
             ([0, 0, 0], [0, -1], 0.0), ([1, 0, 0], [0, 0], 0.0)]
    corners = hand_built_estimator(units, [[-1, -1, 0, 0, 1], [0, 0, -1, -1, 1]], [0.0, 0.0])
    full = td.clone()
    with set_exploration_type(DETERMINISTIC):
        eager_filter(corners, fast=False)(full)
    compact = []
    original = CPFFilter._open_in_index_order
    monkeypatch.setattr(CPFFilter, "_open_in_index_order", staticmethod(
        lambda open_lm, width: compact.append(width) or original(open_lm, width)))
    filt = eager_filter(corners, deterministic_chunk=2)
    got = []
    with set_exploration_type(DETERMINISTIC):
        for row in range(n):
            got.append(int(filt(td[row].clone())["cpf", "candidate_index"]))
    assert len(compact) > 50  # rows that took the open-only sort
    assert got == full["cpf", "candidate_index"][:, 0].tolist()
    assert (full["cpf", "candidate_index"] >= 0).sum() > 100  # feasible rows


def test_deterministic_best_mass_against_scipy():
    thresholds = (midpoint_threshold(MU[0], 4), midpoint_threshold(MU[1], 11))
    td = states(1, MU, (0.6, 0.45), thresholds)
    with set_exploration_type(DETERMINISTIC):
        make_filter(quadrant_estimator())(td)
    mass, safe = quadrant_reference(MU, (0.6, 0.45), thresholds)
    chosen = td["cpf", "candidate_index"].item()
    assert safe[chosen]
    assert mass[chosen] == pytest.approx(mass[safe].max(), rel=1e-9)


def test_no_exploration_type_uses_the_default_mode():
    thresholds = (midpoint_threshold(MU[0], 6), 5.0)
    td = states(500, MU, SIGMA, thresholds)
    make_filter(quadrant_estimator())(td)  # exploration_type() is None -> DETERMINISTIC
    assert td["cpf", "candidate_index"].unique().numel() == 1
    torch.manual_seed(0)
    td2 = states(500, MU, SIGMA, thresholds)
    make_filter(quadrant_estimator(), default_interaction_type=RANDOM)(td2)
    assert td2["cpf", "candidate_index"].unique().numel() > 5


# ---------------------------------------------------------------------- infeasible states
@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC])
@pytest.mark.parametrize("fast", [False, True])
def test_infeasible_states_are_flagged_and_keep_the_actor_action(mode, fast):
    thresholds = (midpoint_threshold(MU[0], 6), 5.0)
    td = states(6, MU, SIGMA, thresholds)
    td["observation"][[1, 4], 0] = -2.0  # nothing is safe in rows 1 and 4
    td["action"] = torch.rand(6, 2) * 2 - 1
    actor_action = td["action"].clone()
    with set_exploration_type(mode):
        make_filter(quadrant_estimator(), fast=fast)(td)
    infeasible = td["cpf", "infeasible"][:, 0]
    assert infeasible.tolist() == [False, True, False, False, True, False]
    assert torch.equal(td["action"][infeasible], actor_action[infeasible])
    assert (td["cpf", "candidate_index"][infeasible] == -1).all()
    assert (td["cpf", "accept_rate"][infeasible] == 0).all()
    assert (td["cpf", "safe_mass"][infeasible] == 0).all()
    assert td["cpf", "grid_evaluated"][infeasible].all()
    assert (td["cpf", "candidate_index"][~infeasible] >= 0).all()


def test_infeasible_without_actor_action_takes_the_highest_mass_candidate():
    td = states(2, MU, SIGMA, (-2.0, -2.0)).exclude("action")
    make_filter(quadrant_estimator())(td)
    assert td["cpf", "infeasible"].all()
    torch.testing.assert_close(td["action"], torch.tanh(td["loc"]))  # the grid's centre cell


def test_reject_all_bias_is_infeasible_everywhere():
    estimator = quadrant_estimator()
    estimator.set_calibration_bias(math.inf)
    td = states(4, MU, SIGMA, (5.0, 5.0))
    with set_exploration_type(RANDOM):
        make_filter(estimator)(td)
    assert td["cpf", "infeasible"].all()


# ---------------------------------------------------------------------- batch shapes, composition
def test_batch_shapes_unbatched_and_two_dims():
    thresholds = (midpoint_threshold(MU[0], 6), 5.0)
    flat = states(6, MU, SIGMA, thresholds)
    flat["observation"][2, 0] = -2.0
    two_dims = flat.clone().reshape(2, 3)
    with set_exploration_type(DETERMINISTIC):
        make_filter(quadrant_estimator())(flat)
        make_filter(quadrant_estimator())(two_dims)
        single = make_filter(quadrant_estimator())(flat[0].clone())
    assert two_dims["action"].shape == (2, 3, 2)
    assert two_dims["cpf", "infeasible"].shape == (2, 3, 1)
    assert torch.equal(two_dims["cpf", "candidate_index"].reshape(6, 1), flat["cpf", "candidate_index"])
    assert single["action"].shape == (2,) and single["cpf", "infeasible"].shape == (1,)
    assert single["cpf", "candidate_index"].item() == flat["cpf", "candidate_index"][0].item()


@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC])
def test_one_state_equals_a_batch_of_one(mode):
    """An unbatched state (a deployed controller's call) takes the same draws and decision,
    with the same statistics, as the same state in a batch of one."""
    thresholds = (midpoint_threshold(MU[0], 6), 5.0)
    batch = states(1, MU, SIGMA, thresholds)
    single = batch[0].clone()
    with set_exploration_type(mode):
        torch.manual_seed(3)
        make_filter(quadrant_estimator())(batch)
        torch.manual_seed(3)
        make_filter(quadrant_estimator())(single)
    for key in batch.keys(True, True):
        expected, got = batch[key][0], single[key]
        assert got.shape == expected.shape, key
        assert torch.equal(got.nan_to_num(-7.0), expected.nan_to_num(-7.0)), key


def test_composition_with_a_bear_style_actor():
    class GaussianHead(nn.Module):
        def forward(self, observation):
            loc = observation[..., 1:3] * 0 + 0.2
            return loc, torch.full_like(loc, 0.5), torch.tanh(loc)

    actor = TensorDictModule(GaussianHead(), ["observation"], ["loc", "scale", "action"])
    filt = make_filter(quadrant_estimator())
    policy = TensorDictSequential(actor, filt)
    observation = torch.tensor([[0.0, 5.0, 0.0], [-3.0, 5.0, 0.0]])
    with set_exploration_type(RANDOM):
        td = policy(TensorDict({"observation": observation}, [2]))
    assert td["action"][0, 0].item() <= 0.0  # a_x <= 0 is the safe set in row 0
    assert td["cpf", "infeasible"][:, 0].tolist() == [False, True]
    assert set(filt.in_keys) == {"observation", "loc", "scale"}
    assert "action" in filt.out_keys and ("cpf", "infeasible") in filt.out_keys


class StandInVAE(nn.Module):
    latent_dim, latent_clip = 4, 0.5

    def decode(self, observation, z):
        return torch.tanh(2.0 * z[..., :2] + 0.7 * z[..., 2:] + observation[..., 2:3])


class StandInBCQActor(nn.Module):
    def __init__(self):
        super().__init__()
        self.vae = StandInVAE()

    def perturbation(self, observation, action):
        return (action + 0.05).clamp(-1, 1)

    def forward(self, observation):
        return self.perturbation(observation, self.vae.decode(observation, torch.zeros(*observation.shape[:-1], 4)))


@pytest.mark.parametrize("fast", [False, True])
def test_latent_grid_random_distribution(fast):
    torch.manual_seed(99)
    bcq = StandInBCQActor()
    grid = LatentGridCandidates(bcq, points_per_axis=3)
    actor = TensorDictModule(bcq, ["observation"], ["action"])
    policy = TensorDictSequential(actor, CPFFilter(grid, quadrant_estimator(), fast=fast))
    observation = torch.tensor([0.3, 0.1, 0.0]).expand(20_000, 3).clone()
    with set_exploration_type(RANDOM):
        td = policy(TensorDict({"observation": observation}, [20_000]))
    # reference: clipped-prior cell masses and the stand-in decoder, in numpy
    z = np.array([-0.5, 0.0, 0.5])
    axis = np.diff(stats.norm.cdf([-np.inf, -0.25, 0.25, np.inf]))
    latents = np.array(np.meshgrid(z, z, z, z, indexing="ij")).reshape(4, -1).T
    mass = np.prod(axis[np.searchsorted(z, latents)], axis=-1)
    actions = np.clip(np.tanh(2.0 * latents[:, :2] + 0.7 * latents[:, 2:]) + 0.05, -1, 1)
    safe = (actions[:, 0] <= 0.3) & (actions[:, 1] <= 0.1)
    assert 0 < safe.sum() < safe.size
    chosen = td["cpf", "candidate_index"][:, 0].numpy()
    assert safe[chosen].all()
    counts = np.bincount(chosen, minlength=safe.size)
    assert chi_square_pvalue(counts[safe], mass[safe]) > 1e-3


def test_latent_grid_deterministic_first_chunk_decides_at_the_corners():
    """The clipped prior's end cells hold its tails, so the 16 corners of the 3^4 latent grid
    tie at the highest mass: a safe corner decides the state with the first 16 candidates (the
    17th mass is lower), and every decision is the full grid's and the numpy reference's."""
    torch.manual_seed(3)
    bcq = StandInBCQActor()
    grid = LatentGridCandidates(bcq, points_per_axis=3)
    n = 400
    observation = torch.rand(n, 3) * 2.4 - 1.2
    td = TensorDict({"observation": observation}, [n])
    fast, full = td.clone(), td.clone()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        CPFFilter(grid, quadrant_estimator())(fast)
        CPFFilter(grid, quadrant_estimator(), fast=False)(full)
    assert torch.equal(fast["cpf", "candidate_index"], full["cpf", "candidate_index"])
    assert torch.equal(fast["cpf", "infeasible"], full["cpf", "infeasible"])
    # numpy: clipped-prior cell masses, the stand-in decoder, the quadrant rule
    z = np.array([-0.5, 0.0, 0.5])
    axis = np.diff(stats.norm.cdf([-np.inf, -0.25, 0.25, np.inf]))
    latents = np.array(np.meshgrid(z, z, z, z, indexing="ij")).reshape(4, -1).T
    log_mass = np.log(np.prod(axis[np.searchsorted(z, latents)], axis=-1))
    obs = observation.numpy()
    actions = np.clip(np.tanh(2.0 * latents[None, :, :2] + 0.7 * latents[None, :, 2:]
                              + obs[:, None, 2:3]) + 0.05, -1, 1)
    safe = (actions[..., 0] <= obs[:, None, 0]) & (actions[..., 1] <= obs[:, None, 1])
    corner = (np.abs(latents) == 0.5).all(-1)
    expected = brute_force_deterministic(np.broadcast_to(log_mass, safe.shape), safe)
    margin = np.minimum(np.abs(actions[..., 0] - obs[:, None, 0]),
                        np.abs(actions[..., 1] - obs[:, None, 1])).min(-1)
    clear = margin > 1e-5
    assert clear.sum() > 300
    assert (fast["cpf", "candidate_index"][:, 0].numpy()[clear] == expected[clear]).all()
    by_corner = safe[:, corner].any(-1)
    assert 50 < by_corner.sum() < n
    evaluated = fast["cpf", "num_evaluated"][:, 0].numpy()
    assert (evaluated[by_corner] == 16).all() and (evaluated[~by_corner] > 16).all()


@pytest.mark.parametrize("first", [16, 40])
@pytest.mark.parametrize("options", [
    dict(max_pairs_per_pass=81 * 7),  # passes of 7 states
    dict(least_unsafe_fallback=True),
    dict(accept_rate_samples=4),
])
def test_latent_grid_deterministic_first_chunk_with_real_bcq_networks(first, options):
    """Small real BCQ networks (decoder and perturbation), a residual estimator whose bias
    leaves about half the states infeasible, heads of 16 and 40 with the filter's other
    options: every decision is the full grid's."""
    from torchrl_cpf.modules.bcq_actor import BCQActor
    from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
    from torchrl_cpf.modules.conditional_vae import ConditionalVAE

    torch.manual_seed(2)
    actor = BCQActor(ConditionalVAE(6, 2, hidden_size=32), BCQPerturbation(6, 2, hidden_sizes=[32]),
                     num_samples=1)
    est = SafetyMarginEstimator(6, 2, [3, 4, 5], margins=0.5, hidden_sizes=[32, 32],
                                residual=True)
    grid = LatentGridCandidates(actor, points_per_axis=3)
    td = TensorDict({"observation": torch.randn(60, 6)}, [60])
    with torch.no_grad():
        d = est.unsafe_logit_for_candidates(td["observation"], grid.candidate_actions(td))
    est.set_calibration_bias(-float(d.amin(-1).median()))
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        fast = CPFFilter(grid, est, deterministic_first_chunk=first, **options)(td.clone())
        full = CPFFilter(grid, est, fast=False, **options)(td.clone())
    infeasible = full["cpf", "infeasible"][:, 0]
    assert 10 < int(infeasible.sum()) < 50
    assert torch.equal(fast["cpf", "infeasible"], full["cpf", "infeasible"])
    assert torch.equal(fast["cpf", "candidate_index"], full["cpf", "candidate_index"])
    torch.testing.assert_close(fast["action"], full["action"])  # decoder rounding by batch
    if options.get("least_unsafe_fallback"):
        torch.testing.assert_close(fast["cpf", "least_unsafe_action"],
                                   full["cpf", "least_unsafe_action"])
    assert (fast["cpf", "num_evaluated"][:, 0][~infeasible] < 64).any()  # decided by the head


@pytest.mark.parametrize("mode", [RANDOM, ExplorationType.DETERMINISTIC])
def test_latent_grid_precheck_proves_infeasible_states_from_decoder_bounds(mode):
    """A BCQ state whose every candidate is rejected by a small margin: the fast path proves it
    from the decoder's action boxes (a few bounds) exactly as the full grid flags it; with the
    action range [-1, 1]^2 instead (box_splits=0) it has to decode and test the whole grid."""
    from torchrl_cpf.modules.bcq_actor import BCQActor
    from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
    from torchrl_cpf.modules.conditional_vae import ConditionalVAE

    torch.manual_seed(5)
    actor = BCQActor(ConditionalVAE(6, 2, hidden_size=32), BCQPerturbation(6, 2, hidden_sizes=[32]),
                     num_samples=1)
    est = SafetyMarginEstimator(6, 2, safety_indices=[0, 1], hidden_sizes=[32], residual=True)
    observation = torch.randn(6, 6)
    td = TensorDict({"observation": observation}, [6])
    tight = LatentGridCandidates(actor, points_per_axis=5)
    d = est.unsafe_logit_for_candidates(observation, tight.candidate_actions(td)).detach()
    n = tight.num_candidates
    for row in range(6):  # each state alone, infeasible by 0.02
        one = td[row : row + 1]
        est.set_calibration_bias(float(-d[row].min()) + 0.02)
        with set_exploration_type(mode):
            full = CPFFilter(tight, est, fast=False, interval_pruning=False)(one.clone())
            fast = CPFFilter(tight, est)(one.clone())
            wide = CPFFilter(LatentGridCandidates(actor, points_per_axis=5, box_splits=0), est)(
                one.clone())
        for out in (full, fast, wide):
            assert out["cpf", "infeasible"].all() and (out["cpf", "candidate_index"] == -1).all()
        # the first round (16 draws: the proof comes before the 256 later draws) or the first
        # chunk (64 candidates), then the whole latent box's bound and, where it does not
        # prove the state, the 2^4 sub-boxes' bounds
        first = 16 if mode == RANDOM else 64
        assert int(fast["cpf", "num_evaluated"]) in (first + 1, first + 1 + 16)
        assert int(wide["cpf", "num_evaluated"]) >= n


def small_bcq_problem(row: int = 2):
    """Small real BCQ networks and estimator (seed 0), a 625-candidate latent grid, a state
    (``row`` 2: some of the 16 latent sub-boxes' bounds rule their candidates out) and its
    candidates' ``d``."""
    from torchrl_cpf.modules.bcq_actor import BCQActor
    from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
    from torchrl_cpf.modules.conditional_vae import ConditionalVAE

    torch.manual_seed(0)
    actor = BCQActor(ConditionalVAE(6, 2, hidden_size=32), BCQPerturbation(6, 2, hidden_sizes=[32]),
                     num_samples=1)
    torch.manual_seed(0)
    est = SafetyMarginEstimator(6, 2, [3, 4, 5], margins=0.5, hidden_sizes=[32, 32],
                                residual=True)
    est.fit_input_normalization(torch.randn(100, 6) * 2 + 1)
    observation = torch.randn(6, 6)[row : row + 1]
    grid = LatentGridCandidates(actor, points_per_axis=5)
    td = TensorDict({"observation": observation}, [1])
    with torch.no_grad():
        d = est.unsafe_logit_for_candidates(observation, grid.candidate_actions(td))[0]
    return grid, est, td, d


class NoMembership(LatentGridCandidates):
    """The latent grid without box membership: the search cannot skip the unsafe boxes."""

    def box_membership(self, splits, dtype, device):  # noqa: ANN001, ANN201
        return None


def unsafe_box_candidates(grid, est, td):
    """Bool [n]: the candidates of the sub-boxes whose lower bound of d clears -b."""
    low, high = grid.grid_action_boxes(td, 2)
    bound = est.unsafe_logit_bounds(td["observation"], low, high)[0][0]  # [16]
    unsafe = bound + est.calibration_bias.double() > 0
    member = grid.box_membership(2, torch.float32, torch.device("cpu"))
    return (unsafe.unsqueeze(-1) & member).any(0), unsafe


@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC])
def test_latent_grid_search_skips_the_candidates_of_sub_boxes_proven_unsafe(mode):
    """An infeasible BCQ state (by 1e-4) that the boxes cannot prove but where 9 of the 16
    sub-boxes are proven unsafe: the search decodes only the other boxes' candidates, and
    flags the state as the full grid does."""
    grid, est, td, d = small_bcq_problem()
    est.set_calibration_bias(float(-d.min()) + 1e-4)
    ruled_out, unsafe = unsafe_box_candidates(grid, est, td)
    assert 0 < int(unsafe.sum()) < 16 and ruled_out.any() and not ruled_out.all()
    assert (d[ruled_out] + est.calibration_bias > 0).all()  # the bounds are sound here
    no_skip = NoMembership(grid_actor(grid), points_per_axis=5)
    with set_exploration_type(mode):
        full = CPFFilter(grid, est, fast=False, interval_pruning=False)(td.clone())
        torch.manual_seed(1)
        fast = CPFFilter(grid, est)(td.clone())
        torch.manual_seed(1)
        plain = CPFFilter(no_skip, est)(td.clone())
    for out in (full, fast, plain):
        assert out["cpf", "infeasible"].all() and (out["cpf", "candidate_index"] == -1).all()
    skipped, searched = int(fast["cpf", "num_evaluated"]), int(plain["cpf", "num_evaluated"])
    # the ruled-out candidates that the draws (RANDOM: 16 + 256) or the first chunk
    # (DETERMINISTIC: 64) did not already test are never evaluated
    earlier = 16 + 256 if mode == RANDOM else 64
    assert searched - skipped >= int(ruled_out.sum()) - earlier > 0


def grid_actor(grid):
    """The BCQ actor a latent grid was built on (its VAE and perturbation)."""
    class Actor(nn.Module):
        def __init__(self):
            super().__init__()
            self.vae, self.perturbation = grid.vae, grid.perturbation
    return Actor()


def test_latent_grid_law_with_sub_boxes_proven_unsafe_and_the_proof_before_the_later_rounds():
    """A feasible BCQ state with 7 safe candidates (4.2% of the mass) and 2 of 16 sub-boxes
    proven unsafe: half the rows reject their 16 first draws and try the proof (which fails)
    before the 16 later draws, a quarter reject those too and search without the unsafe
    boxes' candidates; the filter still samples eq. (3)'s law (chi-square against the full
    grid's renormalised masses) and DETERMINISTIC picks the full grid's candidate."""
    grid, est, td, d = small_bcq_problem()
    mass = grid.candidate_log_mass(td, grid.checked_axis_log_mass(td))[0].exp()
    est.set_calibration_bias(float(-d.sort().values[6]))
    safe = (d + est.calibration_bias) <= 0
    ruled_out, unsafe = unsafe_box_candidates(grid, est, td)
    assert int(safe.sum()) == 7 and 0.03 < float(mass[safe].sum()) < 0.06
    assert 0 < int(unsafe.sum()) < 16 and ruled_out.any() and not (safe & ruled_out).any()
    many = td.expand(6_000).clone()
    filt = CPFFilter(grid, est, draws_per_round=(16, 16))
    torch.manual_seed(3)
    with set_exploration_type(RANDOM):
        out = filt(many)
    chosen = out["cpf", "candidate_index"].reshape(-1)
    assert not out["cpf", "infeasible"].any() and safe[chosen].all()
    evaluated = out["cpf", "num_evaluated"].reshape(-1)
    proof_then_round = 16 + 1 + 16 + 16  # the first round, both box levels, the second round
    assert set(evaluated[evaluated <= proof_then_round].tolist()) == {16, proof_then_round}
    assert (evaluated > proof_then_round).sum() > 1_000  # the rows that searched
    counts = np.bincount(chosen.numpy(), minlength=grid.num_candidates)
    assert chi_square_pvalue(counts[safe.numpy()], mass[safe].double().numpy()) > 1e-3
    with set_exploration_type(DETERMINISTIC):
        fast = CPFFilter(grid, est)(td.clone())
        full = CPFFilter(grid, est, fast=False, interval_pruning=False)(td.clone())
    assert torch.equal(fast["cpf", "candidate_index"], full["cpf", "candidate_index"])


def test_latent_grid_law_and_accept_rate_with_the_pipelines_small_first_round():
    """The pipeline's BCQ filter (``filter.latent_draws_per_round = [4, 256]``, 4 uniform
    accept-rate draws): a feasible state with about a third of the mass safe. Rows that
    reject their 4 first draws try the proof (which fails) before the 256 later draws; the
    filter still samples eq. (3)'s law (chi-square against the full grid's renormalised
    masses), and the mean accept-rate estimate is the grid's uniform safe fraction (4
    standard errors of a binomial mean)."""
    grid, est, td, d = small_bcq_problem()
    mass = grid.candidate_log_mass(td, grid.checked_axis_log_mass(td))[0].exp()
    order = d.sort().values
    # the bias in the widest gap between two candidates' d in the grid's middle third, so
    # that no candidate's d + b is within the estimator's float32 rounding of 0
    third = order.numel() // 3
    k = third + int((order[third + 1 : 2 * third + 1] - order[third : 2 * third]).argmax())
    assert float(order[k + 1] - order[k]) > 1e-6
    est.set_calibration_bias(float(-(order[k] + order[k + 1]) / 2))
    safe = (d + est.calibration_bias) <= 0
    assert 0.15 < float(mass[safe].sum()) < 0.85
    rows = 6_000
    filt = CPFFilter(grid, est, draws_per_round=(4, 256), accept_rate_samples=4)
    torch.manual_seed(5)
    with set_exploration_type(RANDOM):
        out = filt(td.expand(rows).clone())
    chosen = out["cpf", "candidate_index"].reshape(-1)
    assert not out["cpf", "infeasible"].any() and safe[chosen].all()
    evaluated = out["cpf", "num_evaluated"].reshape(-1)
    assert (evaluated == 4 + 4).sum() > rows // 2  # most rows decided by the first round
    assert (evaluated > 4 + 4).sum() > 100  # and some went on past it
    counts = np.bincount(chosen.numpy(), minlength=grid.num_candidates)
    assert chi_square_pvalue(counts[safe.numpy()], mass[safe].double().numpy()) > 1e-3
    rate = out["cpf", "accept_rate"].reshape(-1).double()
    fraction = float(safe.double().mean())
    assert torch.isfinite(rate).all()
    assert abs(float(rate.mean()) - fraction) < 4 * math.sqrt(fraction * (1 - fraction) / (4 * rows))


@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC])
def test_latent_grid_proof_starts_from_the_whole_box_while_it_proves(mode):
    """The whole latent box's bound is tried first (RANDOM: right after the first round) while
    it proves states; on a state only the 16 sub-boxes prove, it is dropped once its counts
    reach 4 rows (5 failures), tried again every 16th proof, and the filter goes on as without it (RANDOM: the
    256 later draws, then the sub-boxes). The flags are the full grid's throughout."""
    grid, est, td, d = small_bcq_problem(row=0)
    first = 16 if mode == RANDOM else 64
    for margin, expected in ((0.05, [first + 1] * 5), (0.02, None)):
        est.set_calibration_bias(float(-d.min()) + margin)
        for s in (1, 2):  # the whole box proves the state at 0.05, only the sub-boxes at 0.02
            low, high = grid.grid_action_boxes(td, 2, s)
            proves = bool((est.unsafe_logit_bounds(td["observation"], low, high)[0]
                           + est.calibration_bias.double() > 0).all())
            assert proves == (s == 2 or margin == 0.05)
        if expected is None:
            later = first + 256 + 16 if mode == RANDOM else first + 16
            # judged from 4 rows on (decayed by 0.9 per try: the 5th try reaches 4.1)
            expected = [first + 1 + 16] * 5 + [later] * 15 + [first + 1 + 16]
        filt = CPFFilter(grid, est, concentrated_draws=0.0)
        torch.manual_seed(0)
        with set_exploration_type(mode):
            full = CPFFilter(grid, est, fast=False, interval_pruning=False)(td.clone())
            outs = [filt(td.clone()) for _ in range(len(expected))]
        assert full["cpf", "infeasible"].all()
        assert all(bool(out["cpf", "infeasible"].all()) for out in outs)
        assert [int(out["cpf", "num_evaluated"]) for out in outs] == expected


# ---------------------------------------------------------------------- bad input
def test_errors_constructor():
    estimator = quadrant_estimator()
    with pytest.raises(TypeError, match="candidates must be a ProductCandidateGrid.*got Linear"):
        CPFFilter(nn.Linear(2, 2), estimator)
    with pytest.raises(TypeError, match="predicted_unsafe_for_candidates.*got Linear"):
        CPFFilter(GaussianGridCandidates(2), nn.Linear(2, 2))
    with pytest.raises(ValueError, match=r"draws_per_round must be a sequence of positive ints, got \(32, 0\)"):
        CPFFilter(GaussianGridCandidates(2), estimator, draws_per_round=(32, 0))
    with pytest.raises(ValueError, match="deterministic_chunk must be"):
        CPFFilter(GaussianGridCandidates(2), estimator, deterministic_chunk=0)
    for bad in (0, -3, 1.5, True):
        with pytest.raises(ValueError, match="deterministic_first_chunk must be"):
            CPFFilter(GaussianGridCandidates(2), estimator, deterministic_first_chunk=bad)
    with pytest.raises(ValueError, match="evaluation_chunk must be a sequence of positive ints"):
        CPFFilter(GaussianGridCandidates(2), estimator, evaluation_chunk=0)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="accept_rate_samples must be a non-negative int"):
            CPFFilter(GaussianGridCandidates(2), estimator, accept_rate_samples=bad)
    with pytest.raises(ValueError, match=r"random_fallback must be one of \('search', 'full_grid'\), got 'grid'"):
        CPFFilter(GaussianGridCandidates(2), estimator, random_fallback="grid")
    for bad in (-0.1, 1.0, True, "0.5", float("nan")):
        with pytest.raises(ValueError, match=r"concentrated_draws must be a number in \[0, 1\)"):
            CPFFilter(GaussianGridCandidates(2), estimator, concentrated_draws=bad)


def test_errors_bad_observation():
    td = states(3, MU, SIGMA, (0.0, 0.0))
    td["observation"][1, 1] = float("nan")
    with pytest.raises(ValueError, match=r"observation contains non-finite values \(nan at index \(1, 1\)"):
        make_filter(quadrant_estimator())(td)
    wide = states(3, MU, SIGMA, (0.0, 0.0))
    wide["observation"] = torch.zeros(3, 5)
    with pytest.raises(ValueError, match=r"observation must have last dimension 3.*got shape \(3, 5\)"):
        make_filter(quadrant_estimator())(wide)


def test_errors_bad_grid_inputs_propagate():
    td = states(3, MU, SIGMA, (0.0, 0.0))
    td["scale"][0, 0] = 0.0
    with pytest.raises(ValueError, match="'scale' must be positive, got min 0.0"):
        make_filter(quadrant_estimator())(td)


# ---------------------------------------------------------------------- least-unsafe fallback
def brute_force_least_unsafe(estimator, td, grid):
    """argmin_i d(s, a_i) over every grid candidate, one state at a time (no batching)."""
    out = []
    for row in range(td.batch_size[0]):
        actions = grid.candidate_actions(td[row : row + 1])[0]
        logits = torch.stack(
            [estimator.predict_margins(td["observation"][row], a).max() for a in actions]
        )
        out.append(actions[int(logits.argmin())])
    return torch.stack(out)


@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC])
@pytest.mark.parametrize("fast", [False, True])
def test_least_unsafe_fallback_is_the_grid_argmin_in_infeasible_states(mode, fast):
    thresholds = (midpoint_threshold(MU[0], 6), midpoint_threshold(MU[1], 9))
    td = states(5, MU, SIGMA, thresholds)
    td["observation"][[0, 3], 0] = -1.5  # nothing is safe in rows 0 and 3
    td["observation"][3, 1] = -1.2
    estimator = quadrant_estimator()
    grid = GaussianGridCandidates(2, half_width=HALF_WIDTH, step=STEP)
    with set_exploration_type(mode):
        make_filter(estimator, fast=fast, grid=grid, least_unsafe_fallback=True)(td)
    infeasible = td["cpf", "infeasible"][:, 0]
    assert infeasible.tolist() == [True, False, False, True, False]
    least = td["cpf", "least_unsafe_action"]
    expected = brute_force_least_unsafe(estimator, td[infeasible], grid)
    torch.testing.assert_close(least[infeasible], expected)
    # d = max(a_x - s_0, a_y - s_1) is smallest at the grid's lowest corner in both rows
    torch.testing.assert_close(least[infeasible], torch.tanh(torch.tensor(MU) - HALF_WIDTH).expand(2, 2))
    assert torch.equal(least[~infeasible], td["action"][~infeasible])


def test_least_unsafe_fallback_off_writes_nothing_and_needs_logits():
    td = states(2, MU, SIGMA, (-2.0, -2.0))
    make_filter(quadrant_estimator())(td)
    assert ("cpf", "least_unsafe_action") not in td.keys(True)

    class BooleanOnly(nn.Module):
        def predicted_unsafe_for_candidates(self, observation, actions):
            return torch.zeros(actions.shape[:-1], dtype=torch.bool)

    make_filter(BooleanOnly())  # enough without the fallback
    with pytest.raises(TypeError, match="least_unsafe_fallback=True needs"):
        make_filter(BooleanOnly(), least_unsafe_fallback=True)


# ---------------------------------------------------------------------- inference mode
OUTPUT_KEYS = ["action", ("cpf", "infeasible"), ("cpf", "candidate_index"), ("cpf", "accept_rate"),
               ("cpf", "safe_mass"), ("cpf", "accepted_mass_fraction"),
               ("cpf", "grid_outside_mass"), ("cpf", "grid_evaluated"), ("cpf", "num_evaluated"),
               ("cpf", "least_unsafe_action")]


@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC])
@pytest.mark.parametrize("fast", [False, True])
def test_outputs_are_ordinary_tensors_that_allow_in_place_updates(mode, fast):
    """The decision runs under inference mode; what it writes must not be inference tensors
    (an in-place update or a saved-for-backward use outside inference mode would raise)."""
    estimator = quadrant_estimator()
    td = states(6, MU, SIGMA, (OFFSETS[2] + STEP / 2, 5.0))
    filt = make_filter(estimator, fast=fast, least_unsafe_fallback=True)
    torch.manual_seed(0)
    with set_exploration_type(mode):
        filt(td)
    for key in OUTPUT_KEYS:
        value = td[key]
        assert not value.is_inference(), key
        value.add_(0) if value.dtype != torch.bool else value.logical_or_(value)  # no raise
    weight = torch.ones(2, requires_grad=True)
    (td["action"] * weight).sum().backward()  # saved for backward outside inference mode
    assert torch.equal(weight.grad, td["action"].sum(0))


@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC])
def test_inference_mode_gives_the_decisions_of_grad_mode(mode, monkeypatch):
    """The same seed gives the same decisions and statistics with the decision under
    ``inference_mode`` (the default) and under plain ``no_grad``."""
    estimator = quadrant_estimator()
    td = states(40, MU, SIGMA, (OFFSETS[0] + STEP / 2, 5.0))
    filt = make_filter(estimator, accept_rate_samples=8)
    results = []
    def grad_mode_only(enabled: bool = True):  # noqa: ANN202
        return torch.no_grad() if enabled else contextlib.nullcontext()

    for context in (torch.inference_mode, grad_mode_only):
        monkeypatch.setattr(torch, "inference_mode", context)  # forward looks it up per call
        torch.manual_seed(3)
        with set_exploration_type(mode):
            results.append(filt(td.clone()))
    assert not results[1]["action"].is_inference()  # the second really ran without it
    for key in OUTPUT_KEYS[:-1]:
        assert torch.equal(results[0][key].nan_to_num(-7.0), results[1][key].nan_to_num(-7.0)), key


def test_outputs_inside_a_callers_inference_mode():
    """Called inside the caller's own ``inference_mode`` it works and writes inference tensors,
    as any module would there."""
    estimator = quadrant_estimator()
    td = states(4, MU, SIGMA, (OFFSETS[13] + STEP / 2, 5.0))
    with torch.inference_mode(), set_exploration_type(RANDOM):
        make_filter(estimator)(td)
        assert td["action"].is_inference()
    assert not bool(td["cpf", "infeasible"].any())


def _random_residual_setup(n):
    """A random residual estimator on 5-d states and ``n`` states whose bias leaves ~2% of the
    grid's candidates predicted safe overall, so that many rows take several whole calls."""
    torch.manual_seed(11)
    estimator = SafetyMarginEstimator(5, 2, safety_indices=[2, 3, 4], margins=0.2, residual=True,
                                      heads="max", max_change=0.3, hidden_sizes=[16, 16])
    grid = GaussianGridCandidates(2, half_width=HALF_WIDTH, step=STEP)
    td = TensorDict({"observation": torch.rand(n, 5), "loc": torch.randn(n, 2) * 0.3,
                     "scale": torch.rand(n, 2) * 0.5 + 0.2}, [n])
    with torch.no_grad():
        d = estimator.unsafe_logit_for_candidates(td["observation"], grid.candidate_actions(td))
    estimator.set_calibration_bias(-float(d.reshape(-1).quantile(0.02)))
    return estimator, grid, td


@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC])
@pytest.mark.parametrize("options", [
    dict(accept_rate_samples=4),
    dict(evaluation_chunk=100),  # calls split by rows and by candidates
    dict(fast=False, interval_pruning=False),  # whole-grid calls on several rows, split
])
def test_reused_state_parts_give_the_plain_kernels_numbers(mode, options, monkeypatch):
    """Evaluations on all of a decision's states reuse their per-state estimator parts; with
    the same seed every ``d`` the filter computes, and so every output, is bit-identical with
    the reuse off, for one state or a batch, also where calls are split into passes (the eager
    path: ``native=False``)."""
    options = dict(options, native=False)
    estimator, grid, td = _random_residual_setup(8)
    prepares, reused = [], []
    original = estimator.prepare_candidate_states
    monkeypatch.setattr(estimator, "prepare_candidate_states",
                        lambda obs: prepares.append(obs.shape[0]) or original(obs))
    original_prepared = estimator.unchecked_unsafe_logit_for_prepared
    monkeypatch.setattr(estimator, "unchecked_unsafe_logit_for_prepared",
                        lambda parts, a: reused.append(1) or original_prepared(parts, a))
    original_calls = CPFFilter._logit_calls
    with set_exploration_type(mode):  # the state that costs the most evaluations
        hardest = int(CPFFilter(grid, estimator, **options)(td.clone())[
            "cpf", "num_evaluated"].argmax())
    single_calls = []
    for batch in (td, td[hardest], td[5]):
        results, logits, reused_passes = [], [], 0
        for reuse in (True, False):
            filt = CPFFilter(grid, estimator, **options)
            if not reuse:
                monkeypatch.setattr(filt, "_prepares_states", lambda: False)
            seen = []
            monkeypatch.setattr(filt, "_logit_calls", lambda obs, a, filt=filt, seen=seen:
                                seen.append(original_calls(filt, obs, a)) or seen[-1])
            prepares.clear()
            reused.clear()
            torch.manual_seed(5)
            with set_exploration_type(mode):
                results.append(filt(batch.clone()))
            logits.append(seen)
            assert filt._prepared_states is None  # nothing kept past the call
            assert len(prepares) <= (1 if reuse else 0)  # at most once per decision
            reused_passes = len(reused) if reuse else reused_passes
            if not reuse:
                assert not reused
        assert len(logits[0]) == len(logits[1])
        for with_reuse, without in zip(*logits):
            assert torch.equal(with_reuse.nan_to_num(-7.0), without.nan_to_num(-7.0))
        for key in OUTPUT_KEYS[:-1]:
            assert torch.equal(results[0][key].nan_to_num(-7.0),
                               results[1][key].nan_to_num(-7.0)), key
        if batch.batch_dims == 0:  # one state: every call reuses the parts (each pass)
            assert reused_passes >= len(logits[0]) >= 1
            single_calls.append(len(logits[0]))
    if options.get("fast", True):
        assert max(single_calls) > 1  # a state decided in several calls


def test_reused_state_parts_are_dropped_when_a_decision_raises(monkeypatch):
    """The parts are cleared also when the decision fails after computing them."""
    estimator, grid, td = _random_residual_setup(3)
    filt = CPFFilter(grid, estimator, native=False)  # the eager kernel's parts

    def fail(parts, actions):  # noqa: ARG001
        assert filt._prepared_states[1] is not None  # the parts exist at this point
        raise RuntimeError("estimator failed")

    monkeypatch.setattr(estimator, "unchecked_unsafe_logit_for_prepared", fail)
    with pytest.raises(RuntimeError, match="estimator failed"), set_exploration_type(RANDOM):
        filt(td.clone())
    assert filt._prepared_states is None


def test_a_pickled_filter_keeps_no_decision_state():
    import pickle

    estimator, grid, td = _random_residual_setup(2)
    filt = CPFFilter(grid, estimator)
    filt.__dict__["_prepared_states"] = (td["observation"], None)  # as during a decision
    copy = pickle.loads(pickle.dumps(filt))
    assert copy._prepared_states is None
    torch.manual_seed(1)
    with set_exploration_type(RANDOM):
        out = copy(td.clone())
    assert out["cpf", "num_evaluated"].min() > 0


def test_a_filter_pickled_before_deterministic_first_chunk_decides_as_the_full_grid():
    """A filter pickled before ``deterministic_first_chunk`` existed (simulated: the attribute
    removed) evaluates its first chunk at once, as it was built to, with the same decisions."""
    import pickle

    grid = LatentGridCandidates(StandInBCQActor(), points_per_axis=3)
    old = pickle.loads(pickle.dumps(CPFFilter(grid, quadrant_estimator())))
    del old.__dict__["deterministic_first_chunk"]
    assert "deterministic_chunk=64, deterministic_first_chunk=None" in old.extra_repr()
    observation = torch.rand(50, 3, generator=torch.Generator().manual_seed(0)) * 2.4 - 1.2
    td = TensorDict({"observation": observation}, [50])
    with set_exploration_type(DETERMINISTIC):
        got, full = old(td.clone()), CPFFilter(grid, quadrant_estimator(), fast=False)(td.clone())
    assert torch.equal(got["cpf", "candidate_index"], full["cpf", "candidate_index"])
    assert (got["cpf", "num_evaluated"] >= 64).all()  # the whole first chunk


@pytest.mark.parametrize("native", [True, False])
def test_outputs_into_a_kept_sub_tensordict_are_those_of_a_fresh_step(native):
    """A step whose tensordict kept the last step's ``("cpf", ...)`` entries (TorchRL's
    rollout keeps the root's other entries) gets the outputs a fresh step gets, in the same
    sub-tensordict object, its other entries kept; a locked one, one with a longer batch size
    and a non-tensordict entry raise as ``set`` does."""
    filt = (make_filter if native else eager_filter)(quadrant_estimator(), accept_rate_samples=4)
    td = states(6, MU, SIGMA, (0.05, -0.1))
    with set_exploration_type(RANDOM):
        torch.manual_seed(3)
        fresh = filt(td.clone())
        kept = td.clone()
        kept["cpf"] = TensorDict({"note": torch.ones(6, 1)}, [6])
        sub = kept["cpf"]
        torch.manual_seed(3)
        filt(kept)
    assert kept["cpf"] is sub and torch.equal(sub["note"], torch.ones(6, 1))
    assert set(fresh["cpf"].keys()) <= set(sub.keys())
    for key in fresh["cpf"].keys():
        assert torch.equal(sub[key], fresh["cpf", key]), key
    assert torch.equal(kept["action"], fresh["action"])
    locked = td.clone()
    locked["cpf"] = TensorDict({}, [6]).lock_()
    wide = td.clone()
    wide["cpf"] = TensorDict({}, [6, 3])
    with set_exploration_type(RANDOM):
        with pytest.raises(RuntimeError, match="locked"):
            filt(locked)
        with pytest.raises(RuntimeError, match="batch dimension mismatch"):
            filt(wide)
