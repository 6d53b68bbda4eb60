from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cpf.modules.bcq_actor import BCQActor
from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
from torchrl_cpf.modules.conditional_vae import ConditionalVAE
from torchrl_cpf.modules.cpf_filter import CPFFilter
from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
from torchrl_cpf.modules.interval_safe_set import axis_block_bounds, grid_blocks, interval_safe_mask
from torchrl_cpf.modules.latent_grid_candidates import LatentGridCandidates
from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator



def EagerCPFFilter(*args, **kwargs):  # noqa: N802 (reads as the class it builds)
    """``CPFFilter(..., native=False)``: the tests of the PyTorch path's precheck and search,
    which the native kernel's sweep of the whole grid replaces."""
    return CPFFilter(*args, native=False, **kwargs)

def small_bcq_actor(seed: int) -> BCQActor:
    """A BCQ actor with small real networks (6-d observation, 2-d action), seeded."""
    torch.manual_seed(seed)
    return BCQActor(ConditionalVAE(6, 2, hidden_size=32), BCQPerturbation(6, 2, hidden_sizes=[32]),
                    num_samples=1)


def random_estimator(seed: int, **kwargs) -> SafetyMarginEstimator:
    torch.manual_seed(seed)
    est = SafetyMarginEstimator(6, 2, [3, 4, 5], margins=0.5, hidden_sizes=[32, 32], **kwargs)
    est.fit_input_normalization(torch.randn(100, 6) * 2 + 1)
    return est


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"residual": True}, {"output_mode": "logsumexp", "temperature": 0.1},
     {"activation_class": torch.nn.Tanh}],
)
def test_lower_bound_is_below_every_action_in_the_box(kwargs):
    est = random_estimator(0, **kwargs)
    obs = torch.randn(5, 6)
    low = torch.rand(5, 7, 2) * 1.5 - 1
    high = low + torch.rand(5, 7, 2) * 0.5
    bound = est.unsafe_logit_lower_bound(obs, low, high)  # [5, 7]
    u = torch.rand(5, 7, 400, 2)
    actions = low.unsqueeze(2) + u * (high - low).unsqueeze(2)
    d = est.unsafe_logit_for_candidates(obs, actions.reshape(5, 7 * 400, 2)).reshape(5, 7, 400)
    assert (d.double() >= bound.unsqueeze(-1)).all()  # the float32 d itself, no slack
    # tight for a point box: the bound is d less the float32 rounding allowance
    point = est.unsafe_logit_lower_bound(obs, low, low)
    d_point = est.unsafe_logit_for_candidates(obs, low).double()
    assert (point <= d_point).all()
    torch.testing.assert_close(point, d_point, rtol=0, atol=1e-4)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("leaf_size", [1, 16, 300])
@pytest.mark.parametrize("skip_whole_grid", [False, True])
@pytest.mark.parametrize("max_pairs_per_pass", [65_536, 64])  # 64: blocks > 16 go per row
def test_safe_mask_equals_the_full_grid(seed, leaf_size, skip_whole_grid, max_pairs_per_pass):
    est = random_estimator(seed, residual=True)
    obs = torch.randn(12, 6)
    d = est.unsafe_logit_for_candidates(obs, torch.rand(12, 50, 2) * 2 - 1).detach()
    est.set_calibration_bias(float(-d.quantile(0.3)))  # a mix of feasible and infeasible rows
    points = torch.linspace(-2, 2, 33)
    axis = torch.tanh(points + torch.randn(12, 2, 1) * 0.3)  # [R, D, P], increasing
    safe, evaluated = interval_safe_mask(est, obs, axis, leaf_size=leaf_size,
                                         skip_whole_grid=skip_whole_grid,
                                         max_pairs_per_pass=max_pairs_per_pass)
    # how the leaves are batched changes neither the mask nor the count of evaluations
    _, evaluated_one_pass = interval_safe_mask(est, obs, axis, leaf_size=leaf_size,
                                               skip_whole_grid=skip_whole_grid,
                                               max_pairs_per_pass=10**9)
    assert torch.equal(evaluated, evaluated_one_pass)
    grid = torch.stack(torch.meshgrid(torch.arange(33), torch.arange(33), indexing="ij"), -1)
    grid = grid.reshape(-1, 2)
    actions = torch.stack([axis[:, 0, grid[:, 0]], axis[:, 1, grid[:, 1]]], -1)  # [R, n, 2]
    full = ~est.predicted_unsafe_for_candidates(obs, actions)
    assert torch.equal(safe, full)
    assert (~full.any(-1)).any() and full.any(-1).any()  # both kinds of rows occur


def _level_blocks(est, obs, axis, depth):
    """Every block of one level at every state, with its bounds (what the precheck gives)."""
    block_bounds, _ = axis_block_bounds(axis)
    lo, hi = grid_blocks(2, axis.shape[-1], depth)
    rows = torch.arange(obs.shape[0]).repeat_interleave(lo.shape[0])
    lo, hi = lo.repeat(obs.shape[0], 1), hi.repeat(obs.shape[0], 1)
    low, high = block_bounds(rows, lo, hi)
    lower, upper = est.unsafe_logit_bounds(obs[rows], low.unsqueeze(1), high.unsqueeze(1))
    return rows, lo, hi, lower.squeeze(1), upper.squeeze(1)


@pytest.mark.parametrize("depth", [0, 1, 2, 3])
@pytest.mark.parametrize("leaf_size", [1, 16])
def test_safe_mask_from_bounded_blocks_equals_the_full_grid(depth, leaf_size):
    # Start from one level's blocks with their bounds (what the filter's precheck hands over):
    # the same mask as from the whole grid.
    est = random_estimator(5, residual=True)
    obs = torch.randn(12, 6)
    d = est.unsafe_logit_for_candidates(obs, torch.rand(12, 50, 2) * 2 - 1).detach()
    est.set_calibration_bias(float(-d.quantile(0.3)))
    axis = torch.tanh(torch.linspace(-2, 2, 33) + torch.randn(12, 2, 1) * 0.3)
    given = _level_blocks(est, obs, axis, depth)
    safe, _ = interval_safe_mask(est, obs, axis, leaf_size=leaf_size, bounded_blocks=given)
    reference, _ = interval_safe_mask(est, obs, axis, leaf_size=1)
    assert torch.equal(safe, reference)
    assert (~safe.any(-1)).any() and safe.any(-1).any()
    # a state's blocks left out count as proven unsafe
    some = given[0] != 0
    safe_wo_row0, _ = interval_safe_mask(est, obs, axis, leaf_size=leaf_size,
                                         bounded_blocks=tuple(t[some] for t in given))
    assert not safe_wo_row0[0].any() and torch.equal(safe_wo_row0[1:], reference[1:])


def test_bounded_blocks_are_not_counted_again():
    # With every given block a leaf, the count is exactly the candidates of the blocks that
    # the given bounds neither dropped nor accepted whole.
    est = random_estimator(6, residual=True)
    obs = torch.randn(8, 6)
    d = est.unsafe_logit_for_candidates(obs, torch.rand(8, 50, 2) * 2 - 1).detach()
    est.set_calibration_bias(float(-d.quantile(0.4)))
    axis = torch.tanh(torch.linspace(-2, 2, 33) + torch.randn(8, 2, 1) * 0.3)
    rows, lo, hi, lower, upper = _level_blocks(est, obs, axis, 2)
    bias = est.calibration_bias.double()
    undecided = ~(lower + bias > 0) & ~(upper + bias <= 0)
    size = (hi - lo).prod(-1)
    expected = torch.zeros(8, dtype=torch.long).index_add_(0, rows[undecided], size[undecided])
    _, evaluated = interval_safe_mask(est, obs, axis, leaf_size=33 * 33,
                                      bounded_blocks=(rows, lo, hi, lower, upper))
    assert torch.equal(evaluated, expected)
    assert undecided.any() and (~undecided).any()


def test_bounded_blocks_errors():
    est = random_estimator(7, residual=True)
    obs = torch.randn(3, 6)
    axis = torch.tanh(torch.linspace(-2, 2, 9) + torch.zeros(3, 2, 1))
    rows, lo, hi, lower, upper = _level_blocks(est, obs, axis, 1)
    cases = [
        ((rows, lo, hi, lower), "five tensors"),
        ((rows, lo, hi, lower, [0.0]), "five tensors"),
        ((rows, lo, hi[:, :1], lower, upper), "with D = 2"),
        ((rows, lo, hi, lower.unsqueeze(-1), upper), "with D = 2"),
        ((rows.float(), lo, hi, lower, upper), "int64"),
        ((rows + 3, lo, hi, lower, upper), r"row must lie in \[0, 3\)"),
        ((rows, lo, hi + 9, lower, upper), "0 <= lo < hi <= 9"),
        ((rows, hi, hi, lower, upper), "0 <= lo < hi <= 9"),
    ]
    for blocks, match in cases:
        with pytest.raises(ValueError, match=match):
            interval_safe_mask(est, obs, axis, bounded_blocks=blocks)


def test_grid_blocks_partition_the_grid():
    for points, depth in [(5, 1), (21, 3), (101, 3), (3, 4)]:
        lo, hi = grid_blocks(2, points, depth)
        cover = torch.zeros(points, points, dtype=torch.long)
        for (a, b), (c, e) in zip(lo.tolist(), hi.tolist()):
            cover[a:c, b:e] += 1
        assert (cover == 1).all() and (hi > lo).all()
    assert grid_blocks(2, 101, 3)[0].shape[0] == 64
    with pytest.raises(ValueError, match="depth must be >= 0"):
        grid_blocks(2, 5, -1)


def _median_bias_rows():
    """A strongly action-dependent estimator, 64 states on a 21 x 21 grid and a bias at the
    median of the rows' smallest d: half the rows infeasible, the others with few safe
    candidates. Returns ``(estimator, grid, td)``."""
    est = random_estimator(5)
    grid = GaussianGridCandidates(2, step=0.2)
    torch.manual_seed(1)
    obs = torch.randn(64, 6)
    td = TensorDict({"observation": obs, "loc": torch.randn(64, 2),
                     "scale": torch.rand(64, 2) * 0.3 + 0.05}, [64])
    d = est.unsafe_logit_for_candidates(obs, grid.candidate_actions(td)).detach()
    est.set_calibration_bias(float(-d.min(-1).values.median()))
    return est, grid, td


@pytest.mark.parametrize("mode", [ExplorationType.DETERMINISTIC, ExplorationType.RANDOM])
@pytest.mark.parametrize("depth", [0, 1, 2, 3])
def test_precheck_blocks_give_the_full_grid_decisions(mode, depth):
    # One draw per round, so that many rows reach the full grid: every row whose grid was
    # decided whole has the plain full grid's decision and exact statistics, at every depth.
    # RANDOM's rows are decided on the grid with random_fallback="full_grid" (the default
    # search decides them by mass order; its infeasible flags are checked below too).
    est, grid, td = _median_bias_rows()
    options = dict(draws_per_round=(1,), deterministic_chunk=1, random_fallback="full_grid")
    with set_exploration_type(mode):
        torch.manual_seed(0)
        blocks = CPFFilter(grid, est, precheck_depth=depth, **options)(td.clone())
        torch.manual_seed(0)
        whole = CPFFilter(grid, est, precheck_depth=0, **options)(td.clone())
        full = CPFFilter(grid, est, fast=False, interval_pruning=False)(td.clone())
        searched = CPFFilter(grid, est, precheck_depth=depth, draws_per_round=(1,),
                             deterministic_chunk=1)(td.clone())
    assert torch.equal(searched["cpf", "infeasible"], full["cpf", "infeasible"])
    decided = blocks["cpf", "grid_evaluated"].squeeze(-1)
    feasible = ~full["cpf", "infeasible"].squeeze(-1)
    assert (decided & ~feasible).any()
    if mode == ExplorationType.RANDOM:  # DETERMINISTIC searches feasible rows by mass instead
        assert (decided & feasible).sum() >= 10
    assert torch.equal(blocks["cpf", "infeasible"], full["cpf", "infeasible"])
    for key in ["accept_rate", "safe_mass", "accepted_mass_fraction"]:
        torch.testing.assert_close(blocks["cpf", key][decided], full["cpf", key][decided])
    if mode == ExplorationType.DETERMINISTIC:
        assert torch.equal(blocks["cpf", "candidate_index"], full["cpf", "candidate_index"])
    assert torch.equal(blocks["cpf", "infeasible"], whole["cpf", "infeasible"])
    # The draws come before the precheck, so the rows they decide are the same at every depth
    # (RANDOM's full-grid picks are one batched draw over the rows that reach it, which the
    # depth can change; their law is the chi-square tests' in test_cpf_filter.py).
    by_draws = ~decided & ~whole["cpf", "grid_evaluated"].squeeze(-1)
    if mode == ExplorationType.RANDOM:
        assert by_draws.any()
    compare = torch.ones_like(decided) if mode == ExplorationType.DETERMINISTIC else by_draws
    for key in [("cpf", "candidate_index"), "action"]:
        assert torch.equal(blocks[key][compare], whole[key][compare]), key


def test_precheck_depth_errors():
    est = SafetyMarginEstimator(6, 2, [3, 4, 5], hidden_sizes=[8])
    grid = GaussianGridCandidates(2, step=0.5)
    for bad in (-1, 9, 2.0, True):
        with pytest.raises(ValueError, match="precheck_depth must be"):
            CPFFilter(grid, est, precheck_depth=bad)


def test_latent_grid_precheck_keeps_its_boxes_where_blocks_would_be_too_many():
    # A 4-d latent grid with block bounds would have 256 blocks at depth 2: the precheck
    # keeps the latent grid's own 16 boxes, and the fast path still decides as the full grid.
    actor = small_bcq_actor(3)
    grid = LatentGridCandidates(actor, points_per_axis=5, interval_bounds=True)
    est = random_estimator(2, residual=True)
    obs = torch.randn(8, 6)
    td = TensorDict({"observation": obs}, [8])
    d = est.unsafe_logit_for_candidates(obs, grid.candidate_actions(td)).detach()
    est.set_calibration_bias(float(-d.min()) + 0.2)  # nothing safe
    filt = CPFFilter(grid, est)
    assert not filt._block_precheck_applies()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = filt(td.clone())
        full = CPFFilter(grid, est, fast=False, interval_pruning=False)(td.clone())
    assert torch.equal(out["cpf", "infeasible"], full["cpf", "infeasible"])
    boxes = grid.grid_action_boxes(td, 2)[0].shape[-2]
    assert boxes == 16
    # the two highest-mass chunks (64, then the 320 highest), then the precheck's boxes: the
    # whole latent box, then its 16 sub-boxes for the rows that one leaves
    evaluated = out["cpf", "num_evaluated"].squeeze(-1)
    proved = (evaluated == 64 + 320 + 1) | (evaluated == 64 + 320 + 1 + boxes)
    assert proved.any()


def test_far_infeasible_rows_take_few_evaluations_and_the_filter_is_unchanged():
    est = random_estimator(1, residual=True)
    grid = GaussianGridCandidates(2)  # the paper's 101 x 101 grid
    obs = torch.randn(6, 6)
    td = TensorDict({"observation": obs, "loc": torch.randn(6, 2) * 0.3,
                     "scale": torch.rand(6, 2) * 0.5 + 0.2}, [6])
    d = est.unsafe_logit_for_candidates(obs, torch.rand(6, 200, 2) * 2 - 1).detach()
    est.set_calibration_bias(float(-d.min()) + 0.5)  # nothing is safe, by a margin of 0.5
    pruned = CPFFilter(grid, est, fast=False)(td.clone())
    full = CPFFilter(grid, est, fast=False, interval_pruning=False)(td.clone())
    assert pruned["cpf", "infeasible"].all() and full["cpf", "infeasible"].all()
    assert (pruned["cpf", "num_evaluated"] < 2_000).all()
    assert (full["cpf", "num_evaluated"] == 10_201).all()
    # a feasible mix: same statistics, same deterministic choice
    est.set_calibration_bias(float(-d.quantile(0.5)))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        pruned = CPFFilter(grid, est, fast=False)(td.clone())
        full = CPFFilter(grid, est, fast=False, interval_pruning=False)(td.clone())
    for key in ["infeasible", "candidate_index", "accept_rate", "safe_mass"]:
        assert torch.equal(pruned["cpf", key], full["cpf", key]), key


def test_errors():
    est = random_estimator(0)
    with pytest.raises(ValueError, match="observation \\[R, obs_dim\\]"):
        interval_safe_mask(est, torch.zeros(6), torch.zeros(1, 2, 5))
    with pytest.raises(ValueError, match="leaf_size must be >= 1"):
        interval_safe_mask(est, torch.zeros(1, 6), torch.zeros(1, 2, 5), leaf_size=0)
    with pytest.raises(ValueError, match="same shape"):
        est.unsafe_logit_lower_bound(torch.zeros(1, 6), torch.zeros(1, 2, 2), torch.zeros(1, 3, 2))
    gelu = SafetyMarginEstimator(6, 2, [3], activation_class=torch.nn.GELU, hidden_sizes=[8])
    assert not gelu.supports_interval_bounds
    with pytest.raises(TypeError, match="monotone activations"):
        gelu.unsafe_logit_lower_bound(torch.zeros(1, 6), torch.zeros(1, 1, 2), torch.zeros(1, 1, 2))


def test_latent_grid_pruning_equals_the_full_grid_with_real_bcq_networks():
    actor = small_bcq_actor(3)
    assert not LatentGridCandidates(actor, points_per_axis=5).supports_action_bounds  # opt-in
    grid = LatentGridCandidates(actor, points_per_axis=5, interval_bounds=True)  # 625
    assert grid.supports_action_bounds
    est = random_estimator(2, residual=True)
    obs = torch.randn(8, 6)
    td = TensorDict({"observation": obs}, [8])
    d = est.unsafe_logit_for_candidates(obs, grid.candidate_actions(td)).detach()
    for bias in (float(-d.quantile(0.2)), float(-d.min()) + 0.2):  # a mix; then nothing safe
        est.set_calibration_bias(bias)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            pruned = CPFFilter(grid, est, fast=False)(td.clone())
            full = CPFFilter(grid, est, fast=False, interval_pruning=False)(td.clone())
        for key in ["infeasible", "candidate_index", "accept_rate", "safe_mass"]:
            assert torch.equal(pruned["cpf", key], full["cpf", key]), key
    assert pruned["cpf", "infeasible"].all()
    assert (pruned["cpf", "num_evaluated"] < full["cpf", "num_evaluated"]).all()


def test_block_bounds_contain_every_decoded_candidate():
    actor = small_bcq_actor(4)
    latent = LatentGridCandidates(actor, points_per_axis=5, interval_bounds=True)
    gauss = GaussianGridCandidates(2, step=0.5)
    td = TensorDict({"observation": torch.randn(3, 6), "loc": torch.randn(3, 2),
                     "scale": torch.rand(3, 2) + 0.1}, [3])
    for grid in (latent, gauss):
        lo = torch.randint(0, grid.points_per_axis - 1, (3, grid.num_axes))
        hi = torch.minimum(lo + torch.randint(1, 4, (3, grid.num_axes)),
                           torch.tensor(grid.points_per_axis))
        low, high = grid.block_action_bounds(td, lo, hi)
        actions = grid.candidate_actions(td).double()  # [3, n, A]
        axis = grid.flat_to_axis_index(torch.arange(grid.num_candidates)).unsqueeze(0)
        inside = ((axis >= lo.unsqueeze(1)) & (axis < hi.unsqueeze(1))).all(-1)  # [3, n]
        for r in range(3):
            a = actions[r][inside[r]]
            assert (a >= low[r] - 1e-6).all() and (a <= high[r] + 1e-6).all()


def test_shared_block_action_bounds_equal_the_per_state_bounds():
    # The same blocks at every state: the Gaussian grid's gather and the default (states
    # repeated) give block_action_bounds of each (state, block) pair.
    from torchrl_cpf.modules.product_candidate_grid import ProductCandidateGrid

    actor = small_bcq_actor(6)
    latent = LatentGridCandidates(actor, points_per_axis=5, interval_bounds=True)
    gauss = GaussianGridCandidates(2, step=0.2)
    td = TensorDict({"observation": torch.randn(3, 6), "loc": torch.randn(3, 2),
                     "scale": torch.rand(3, 2) + 0.1}, [3])
    for grid in (latent, gauss):
        lo, hi = grid_blocks(grid.num_axes, grid.points_per_axis, 2)
        low, high = grid.shared_block_action_bounds(td, lo, hi)
        default = ProductCandidateGrid.shared_block_action_bounds(grid, td, lo, hi)
        assert low.shape == (3, lo.shape[0], 2)
        for r in range(3):
            ref_low, ref_high = grid.block_action_bounds(td[[r] * lo.shape[0]], lo, hi)
            assert torch.equal(low[r], ref_low) and torch.equal(high[r], ref_high)
            assert torch.equal(default[0][r], ref_low) and torch.equal(default[1][r], ref_high)


@pytest.mark.parametrize("mode", [ExplorationType.DETERMINISTIC, ExplorationType.RANDOM])
def test_whole_grid_precheck_gives_the_full_grid_decisions(mode):
    # A state-dominated estimator (max head, bounded change): rows far inside the rejected
    # region are proved infeasible by one bound; the rest go through the usual fast path.
    torch.manual_seed(3)
    est = SafetyMarginEstimator(6, 2, [3, 4, 5], margins=0.5, hidden_sizes=[32, 32],
                                residual=True, heads="max", max_change=0.05)
    grid = GaussianGridCandidates(2, step=0.2)  # 21 x 21
    obs = torch.rand(64, 6)
    td = TensorDict({"observation": obs, "loc": torch.randn(64, 2) * 0.3,
                     "scale": torch.rand(64, 2) * 0.5 + 0.2}, [64])
    est.set_calibration_bias(float(0.5 - obs[:, 3:].max(-1).values.median()))
    with set_exploration_type(mode):
        torch.manual_seed(0)
        checked = EagerCPFFilter(grid, est)(td.clone())
        torch.manual_seed(0)
        plain = EagerCPFFilter(grid, est, infeasibility_precheck=False)(td.clone())
        full = EagerCPFFilter(grid, est, fast=False, interval_pruning=False)(td.clone())
    infeasible = full["cpf", "infeasible"].squeeze(-1)
    assert infeasible.any() and (~infeasible).any()
    assert torch.equal(checked["cpf", "infeasible"], full["cpf", "infeasible"])
    # Proved rows cost the rounds (16 draws, then 256 unless the first 16 hit at most 8
    # distinct candidates) or the two highest-mass chunks (64, then the 320 highest) and one
    # bound; their statistics are the full grid's (zero).
    firsts = (16, 16 + 256) if mode == ExplorationType.RANDOM else (64 + 320,)
    blocks = grid_blocks(2, grid.points_per_axis, 2)[0].shape[0]  # precheck_depth 2
    cost = checked["cpf", "num_evaluated"].squeeze(-1)
    proved = torch.isin(cost, torch.tensor([first + blocks for first in firsts]))
    assert proved.any() and bool(infeasible[proved].all())
    first = cost[proved].min() - blocks
    for key in ["accept_rate", "safe_mass", "accepted_mass_fraction"]:
        assert (checked["cpf", key][proved] == 0).all()
    assert (checked["cpf", "grid_evaluated"][proved]).all()
    assert (checked["cpf", "candidate_index"][infeasible] == -1).all()
    # The action of infeasible rows is the actor's (none here: the highest-mass candidate).
    torch.testing.assert_close(checked["action"][infeasible], full["action"][infeasible])
    if mode == ExplorationType.DETERMINISTIC:
        assert torch.equal(checked["cpf", "candidate_index"], full["cpf", "candidate_index"])
    # Feasible rows see the same random stream as without the check only when nothing was
    # proved before them; the distribution is tested by the chi-square tests of the fast path.
    # Without the check, RANDOM rows pay the second round and the full grid; DETERMINISTIC rows
    # go to the full grid's branch and bound, which proves them from its root box or blocks.
    plain_cost = plain["cpf", "num_evaluated"][proved.unsqueeze(-1)]
    if mode == ExplorationType.RANDOM:
        # both rounds, then the branch and bound's proof (here from its root box)
        assert (plain_cost >= 16 + 256).all()
    else:
        assert (plain_cost > first).all()
        assert (plain["cpf", "grid_evaluated"][proved]).all()
        assert torch.equal(plain["cpf", "candidate_index"], full["cpf", "candidate_index"])


def test_latent_grid_box_is_the_perturbation_action_range():
    from torchrl_cpf.modules.latent_grid_candidates import LatentGridCandidates

    class Decoder(torch.nn.Module):
        latent_dim = 2
        latent_clip = 0.5

        def decode(self, observation, z):  # noqa: ANN001, ANN201
            return torch.tanh(observation[..., :2] + z)

    class Perturbation(torch.nn.Module):
        max_action = 1.0

        def forward(self, observation, action):  # noqa: ANN001, ANN201
            return action.clamp(-1, 1)

    class Actor(torch.nn.Module):
        def __init__(self):  # noqa: ANN204
            super().__init__()
            self.vae, self.perturbation = Decoder(), Perturbation()

    grid = LatentGridCandidates(Actor(), points_per_axis=5)
    td = TensorDict({"observation": torch.randn(3, 6)}, [3])
    low, high = grid.grid_action_box(td, 2)
    assert torch.equal(low, -torch.ones(3, 2, dtype=torch.float64)) and torch.equal(high, -low)
    actions = grid.candidate_actions(td)
    assert bool(((actions >= low.unsqueeze(1)) & (actions <= high.unsqueeze(1))).all())


def test_block_mask_equals_brute_force():
    from torchrl_cpf.modules.interval_safe_set import block_mask

    lo = torch.tensor([[0, 1, 2], [3, 0, 0]])
    hi = torch.tensor([[2, 4, 3], [5, 5, 1]])
    mask = block_mask(lo, hi, 5)
    index = torch.stack(torch.meshgrid(*[torch.arange(5)] * 3, indexing="ij"), -1).reshape(-1, 3)
    for k in range(2):
        expected = ((index >= lo[k]) & (index < hi[k])).all(-1)
        assert torch.equal(mask[k], expected)


def test_provably_safe_blocks_are_accepted_without_evaluation():
    est = random_estimator(2, residual=True, heads="max", max_change=0.05)
    obs = torch.rand(8, 6)
    points = torch.linspace(-2, 2, 41)
    axis = torch.tanh(points + torch.randn(8, 2, 1) * 0.3)
    actions = torch.stack(torch.meshgrid(axis[0, 0], axis[0, 1], indexing="ij"), -1)
    grid = torch.stack(torch.meshgrid(torch.arange(41), torch.arange(41), indexing="ij"), -1)
    grid = grid.reshape(-1, 2)
    actions = torch.stack([axis[:, 0, grid[:, 0]], axis[:, 1, grid[:, 1]]], -1)
    d = est.unsafe_logit_for_candidates(obs, actions).detach()
    # Every row has both kinds of candidates: the boundary crosses the grid.
    est.set_calibration_bias(float(-d.median()))
    safe, evaluated = interval_safe_mask(est, obs, axis, leaf_size=16)
    full = ~est.predicted_unsafe_for_candidates(obs, actions)
    assert torch.equal(safe, full)
    # Far from its boundary the safe set is accepted in blocks: fewer than all evaluated.
    est.set_calibration_bias(float(-d.max()) - 0.2)  # all safe by a margin
    safe, evaluated = interval_safe_mask(est, obs, axis, leaf_size=16)
    assert bool(safe.all()) and bool((evaluated == 1).all())


@pytest.mark.parametrize("bound_method", ["linear", "interval"])
def test_bounds_hold_the_float32_network_where_its_rounding_exceeds_the_old_tolerance(bound_method):
    # W_s s cancels catastrophically at |s| = 1e5: the float32 d differs from the exact d by
    # ~4e-4, more than any fixed tolerance of 1e-4 would cover (a review's counterexample).
    est = SafetyMarginEstimator(2, 1, [0], margins=0.0, hidden_sizes=[1], validate_inputs=False,
                                bound_method=bound_method)
    with torch.no_grad():
        est.module.first_layer.weights[0].copy_(torch.tensor([[1 + 2.0**-22, -1.0]]))
        est.module.first_layer.weights[1].fill_(1e-3)
        est.module.first_layer.bias.zero_()
        est.module.trunk[-1].weight.fill_(1.0)
        est.module.trunk[-1].bias.zero_()
    obs = torch.tensor([[1e5, 1e5]])
    point = torch.zeros(1, 1, 1)
    d32 = float(est.unsafe_logit_for_candidates(obs, point).detach())
    lower, upper = est.unsafe_logit_bounds(obs, point.double(), point.double())
    exact = 1e5 * 2.0**-22  # the real-number d at a = 0
    assert abs(d32 - exact) > 1e-4  # the rounding really is that large here
    assert float(lower) <= d32 <= float(upper)
    # a bias between the float32 d and the exact d: the mask must still be the full grid's
    est.set_calibration_bias(-(d32 + exact) / 2)
    axis = torch.linspace(-1e-3, 1e-3, 3).reshape(1, 1, 3)
    safe, _ = interval_safe_mask(est, obs, axis, leaf_size=1)
    full = ~est.predicted_unsafe_for_candidates(obs, axis.reshape(1, 3, 1))
    assert torch.equal(safe, full)


def test_deterministic_search_skips_the_blocks_the_precheck_proved_unsafe():
    # Rows that the two highest-mass chunks and the precheck leave are searched in mass order
    # over the candidates of the blocks not proven unsafe: the full grid's decisions, with
    # fewer evaluations than the whole-grid search (no interval pruning, no precheck).
    est, grid, td = _median_bias_rows()  # 21 x 21, 16 precheck blocks
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        fast = EagerCPFFilter(grid, est, deterministic_chunk=1)(td.clone())
        whole = EagerCPFFilter(grid, est, deterministic_chunk=1, interval_pruning=False,
                          infeasibility_precheck=False)(td.clone())
        full = EagerCPFFilter(grid, est, fast=False, interval_pruning=False)(td.clone())
    for out in (fast, whole):
        assert torch.equal(out["cpf", "candidate_index"], full["cpf", "candidate_index"])
        assert torch.equal(out["cpf", "infeasible"], full["cpf", "infeasible"])
        torch.testing.assert_close(out["action"], full["action"])
    evaluated = fast["cpf", "num_evaluated"].squeeze(-1)
    searched = evaluated > 1 + 5 + 16  # past both chunks and the precheck
    feasible = ~full["cpf", "infeasible"].squeeze(-1)
    assert (searched & feasible).any() and (searched & ~feasible).any()
    # an infeasible row searched to the end skips the proven-unsafe blocks' candidates, where
    # the whole-grid search evaluates each of the 441 once (its first chunk's not again)
    assert (evaluated[searched & ~feasible] < 1 + 5 + 16 + 441 - 5).all()
    assert (whole["cpf", "num_evaluated"].squeeze(-1)[~feasible] == 441).all()


class ZeroMassCellsGrid(GaussianGridCandidates):
    """A Gaussian grid whose axis-0 cells ``holes`` (an index or a slice) have zero base mass
    (log-mass -inf)."""

    def __init__(self, *args, holes: int | slice, **kwargs):
        super().__init__(*args, **kwargs)
        self.holes = holes

    def axis_log_mass(self, tensordict):
        mass = super().axis_log_mass(tensordict).clone()
        mass[..., 0, self.holes] = float("-inf")
        return mass


def _rows_near_their_best(est, grid, td):
    """A bias halfway between two rows' smallest d: rows barely feasible and barely infeasible."""
    d = est.unsafe_logit_for_candidates(td["observation"], grid.candidate_actions(td)).detach()
    best = d.min(-1).values.sort().values
    middle = best.numel() // 2
    est.set_calibration_bias(float(-(best[middle - 1] + best[middle]) / 2))


@pytest.mark.parametrize("kwargs", [
    {}, {"infeasibility_precheck": False}, {"interval_pruning": False},
    {"interval_pruning": False, "infeasibility_precheck": False},
    {"max_pairs_per_pass": 441 * 5},  # several passes of rows, each with its own precheck
    {"least_unsafe_fallback": True},
])
@pytest.mark.parametrize("zero_mass", [False, True])
def test_deterministic_fast_path_equals_the_full_grid(kwargs, zero_mass):
    est = random_estimator(7, residual=True)
    grid = (ZeroMassCellsGrid(2, step=0.2, holes=slice(None, None, 3)) if zero_mass  # 21 x 21
            else GaussianGridCandidates(2, step=0.2))
    torch.manual_seed(2)
    td = TensorDict({"observation": torch.randn(48, 6), "loc": torch.randn(48, 2) * 0.5,
                     "scale": torch.rand(48, 2) * 0.4 + 0.05}, [48])
    _rows_near_their_best(est, grid, td)
    least = kwargs.get("least_unsafe_fallback", False)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        fast = CPFFilter(grid, est, deterministic_chunk=2, **kwargs)(td.clone())
        full = CPFFilter(grid, est, fast=False, interval_pruning=False,
                         least_unsafe_fallback=least)(td.clone())
    infeasible = full["cpf", "infeasible"].squeeze(-1)
    assert infeasible.any() and (~infeasible).any()
    for key in [("cpf", "candidate_index"), ("cpf", "infeasible")]:
        assert torch.equal(fast[key], full[key]), key
    torch.testing.assert_close(fast["action"], full["action"])
    if least:
        torch.testing.assert_close(fast["cpf", "least_unsafe_action"],
                                   full["cpf", "least_unsafe_action"])
    decided = fast["cpf", "grid_evaluated"].squeeze(-1)  # exact statistics where set
    for key in ["accept_rate", "safe_mass", "accepted_mass_fraction"]:
        torch.testing.assert_close(fast["cpf", key][decided], full["cpf", key][decided])
    # infeasible rows have zero safe mass exactly, whether or not every cell was evaluated
    assert (fast["cpf", "safe_mass"][infeasible] == 0).all()


@pytest.mark.parametrize("kwargs", [{}, {"interval_pruning": False}])
def test_a_safe_set_of_zero_mass_is_infeasible_with_its_accept_rate_unknown(kwargs):
    # Only one candidate is predicted safe and its cell has zero base mass: the full grid finds
    # the row infeasible with a positive accept rate; the fast path agrees on the decision and,
    # having never evaluated that cell, leaves the accept rate unknown instead of zero.
    est = random_estimator(0)
    td = TensorDict({"observation": torch.randn(1, 6), "loc": torch.zeros(1, 2),
                     "scale": torch.full((1, 2), 0.3)}, [1])
    probe = GaussianGridCandidates(2, step=0.5)  # 9 x 9
    d = est.unsafe_logit_for_candidates(td["observation"], probe.candidate_actions(td))[0]
    low = d.detach().sort().values
    est.set_calibration_bias(float(-(low[0] + low[1]) / 2))  # only the argmin is safe
    grid = ZeroMassCellsGrid(2, step=0.5, holes=int(d.argmin()) // 9)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        fast = CPFFilter(grid, est, deterministic_chunk=2, **kwargs)(td.clone())
        full = CPFFilter(grid, est, fast=False, interval_pruning=False)(td.clone())
    assert bool(full["cpf", "infeasible"]) and bool(fast["cpf", "infeasible"])
    assert full["cpf", "accept_rate"].item() == pytest.approx(1 / 81)
    assert fast["cpf", "candidate_index"].item() == -1
    assert not bool(fast["cpf", "grid_evaluated"])
    assert torch.isnan(fast["cpf", "accept_rate"]).all()
    assert fast["cpf", "safe_mass"].item() == 0 == fast["cpf", "accepted_mass_fraction"].item()
