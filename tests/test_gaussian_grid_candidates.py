from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
from torchrl_cpf.modules.product_candidate_grid import log_normal_cell_mass


def bear_td(loc, scale) -> TensorDict:
    loc = torch.as_tensor(loc, dtype=torch.float32)
    scale = torch.as_tensor(scale, dtype=torch.float32)
    return TensorDict({"loc": loc, "scale": scale}, loc.shape[:-1])


def reference_axis(loc: float, scale: float, half_width=2.0, step=0.04):
    """Independent numpy/scipy grid: points, cell masses and squashed actions of one axis."""
    points = loc + np.linspace(-half_width, half_width, int(round(2 * half_width / step)) + 1)
    mass = stats.norm.cdf(points + step / 2, loc, scale) - stats.norm.cdf(points - step / 2, loc, scale)
    return points, mass, np.tanh(points)


def chi_square_pvalue(counts: np.ndarray, probs: np.ndarray) -> float:
    """Chi-square goodness of fit; cells with expected count < 5 are pooled into one."""
    expected = probs / probs.sum() * counts.sum()
    keep = expected >= 5
    f_obs, f_exp = counts[keep], expected[keep]
    if (~keep).any():
        f_obs = np.append(f_obs, counts[~keep].sum())
        f_exp = np.append(f_exp, expected[~keep].sum())
    return float(stats.chisquare(f_obs, f_exp).pvalue)


def test_paper_grid_size_and_layout():
    grid = GaussianGridCandidates(2)
    assert grid.points_per_axis == 101 and grid.num_candidates == 10_201
    loc, scale = [0.3, -0.7], [0.4, 0.9]
    td = grid(bear_td(loc, scale))
    actions = td["cpf", "candidates"].numpy()
    px, _, ax = reference_axis(loc[0], scale[0])
    py, _, ay = reference_axis(loc[1], scale[1])
    expected = np.stack(np.meshgrid(ax, ay, indexing="ij"), -1).reshape(-1, 2)  # row-major
    np.testing.assert_allclose(actions, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("loc, scale", [([0.3, -0.7], [0.4, 0.9]), ([1.0, 2.0], [0.05, 1.7])])
def test_cell_masses_match_closed_form(loc, scale):
    td = GaussianGridCandidates(2)(bear_td(loc, scale))
    mass = td["cpf", "candidate_mass"].double().numpy()
    _, mx, _ = reference_axis(loc[0], scale[0])
    _, my, _ = reference_axis(loc[1], scale[1])
    expected = np.outer(mx, my).reshape(-1)
    big = expected > 1e-12
    np.testing.assert_allclose(mass[big], expected[big], rtol=1e-5)
    np.testing.assert_allclose(mass[~big], expected[~big], atol=1e-12)


@pytest.mark.parametrize("scale", [[0.3, 0.3], [1.5, 0.8], [2.5, 3.0]])
def test_masses_plus_alpha_sum_to_one_and_alpha_closed_form(scale):
    td = GaussianGridCandidates(2)(bear_td([0.2, -0.1], scale))
    alpha = td["cpf", "grid_outside_mass"].double().item()
    total = td["cpf", "candidate_mass"].double().sum().item()
    assert total + alpha == pytest.approx(1.0, abs=1e-5)
    reach = 2.0 + 0.02  # the cells cover loc +- (half_width + step / 2)
    inside = np.prod([stats.norm.cdf(reach / s) - stats.norm.cdf(-reach / s) for s in scale])
    assert alpha == pytest.approx(1.0 - inside, rel=1e-5, abs=1e-7)


def test_box_probability_of_a_block_of_cells():
    # Mass of a rectangular block of cells = the 2-D normal box probability (product of CDFs).
    loc, scale = np.array([0.1, 0.4]), np.array([0.6, 0.35])
    grid = GaussianGridCandidates(2)
    td = grid(bear_td(loc, scale))
    mass = td["cpf", "candidate_mass"].double().reshape(101, 101).numpy()
    i0, i1, j0, j1 = 30, 71, 45, 90  # cells [i0, i1) x [j0, j1)
    offsets = np.linspace(-2, 2, 101)
    lo_x, hi_x = loc[0] + offsets[i0] - 0.02, loc[0] + offsets[i1 - 1] + 0.02
    lo_y, hi_y = loc[1] + offsets[j0] - 0.02, loc[1] + offsets[j1 - 1] + 0.02
    box = (stats.norm.cdf(hi_x, loc[0], scale[0]) - stats.norm.cdf(lo_x, loc[0], scale[0])) * (
        stats.norm.cdf(hi_y, loc[1], scale[1]) - stats.norm.cdf(lo_y, loc[1], scale[1])
    )
    assert mass[i0:i1, j0:j1].sum() == pytest.approx(box, rel=1e-5)


def test_tiny_scale_keeps_finite_log_masses():
    grid = GaussianGridCandidates(2)
    td = bear_td([[0.0, 0.0]], [[1e-3, 0.02]])
    log_mass = grid.candidate_log_mass(td)
    assert bool(torch.isfinite(log_mass).all())  # deep-tail cells are tiny, never exactly zero
    assert log_mass.exp().sum().item() == pytest.approx(1.0, abs=1e-9)
    assert grid.grid_outside_mass(td).item() == pytest.approx(0.0, abs=1e-12)


def test_log_normal_cell_mass_tails_against_scipy():
    lower = np.array([-37.0, -3.0, 8.0, 30.0, -1.0, 0.5])
    upper = np.array([-36.0, -2.5, 8.5, 31.0, 2.0, 0.5 + 1e-9])
    ours = log_normal_cell_mass(torch.from_numpy(lower), torch.from_numpy(upper)).numpy()
    # Reference from survival functions (accurate relative values in the tails): for a cell left
    # of zero use the mirrored cell, P(l < X < u) = P(-u < X < -l) = sf(-u) - sf(-l).
    left = upper <= 0
    ref = np.where(
        left,
        stats.norm.sf(-upper) - stats.norm.sf(-lower),
        stats.norm.sf(lower) - stats.norm.sf(upper),
    )
    ref[4] = stats.norm.cdf(2.0) - stats.norm.cdf(-1.0)
    np.testing.assert_allclose(ours, np.log(ref), rtol=1e-7)


@pytest.mark.parametrize("action_dim", [1, 3])
def test_other_action_dims(action_dim):
    grid = GaussianGridCandidates(action_dim, half_width=1.0, step=0.25)
    assert grid.num_candidates == 9**action_dim
    loc = torch.linspace(-0.5, 0.5, action_dim)
    scale = torch.full((action_dim,), 0.7)
    td = grid(bear_td(loc, scale))
    assert td["cpf", "candidates"].shape == (9**action_dim, action_dim)
    reach = 1.0 + 0.125
    inside = (stats.norm.cdf(reach / 0.7) - stats.norm.cdf(-reach / 0.7)) ** action_dim
    assert td["cpf", "candidate_mass"].double().sum().item() == pytest.approx(inside, rel=1e-5)
    # flat index <-> per-axis index round trip
    index = torch.arange(grid.num_candidates)
    assert torch.equal(grid.axis_to_flat_index(grid.flat_to_axis_index(index)), index)


@pytest.mark.parametrize("action_dim, step", [(2, 0.04), (3, 0.04)])
def test_flat_to_axis_index_against_numpy(action_dim, step):
    """Row-major per-axis indices, from the cached table (101 x 101) and, for a grid too large
    for one (101^3 candidates x 3 axes > 2^20 entries), by division; batched index shapes."""
    grid = GaussianGridCandidates(action_dim, step=step)
    assert (grid._axis_index_table(torch.device("cpu")) is None) == (action_dim == 3)
    index = torch.randint(0, grid.num_candidates, (3, 5, 7))
    expected = np.stack(np.unravel_index(index.numpy(), (grid.points_per_axis,) * action_dim), -1)
    got = grid.flat_to_axis_index(index)
    assert got.shape == (3, 5, 7, action_dim) and got.dtype == torch.long
    np.testing.assert_array_equal(got.numpy(), expected)
    assert grid.flat_to_axis_index(index[:, :, :0]).shape == (3, 5, 0, action_dim)


def test_selected_candidates_equal_the_full_grid_rows():
    grid = GaussianGridCandidates(2)
    td = bear_td(torch.randn(4, 2), torch.rand(4, 2) + 0.1)
    full = grid.candidate_actions(td)
    index = torch.randint(0, grid.num_candidates, (4, 17))
    picked = grid.candidate_actions(td, index)
    assert torch.equal(picked, torch.gather(full, 1, index.unsqueeze(-1).expand(4, 17, 2)))


def test_sampling_follows_the_normalised_masses_chi_square():
    torch.manual_seed(0)
    grid = GaussianGridCandidates(2, half_width=1.0, step=0.25)  # 9 x 9
    td = bear_td([0.1, -0.2], [0.5, 0.8])
    draws = grid.sample_candidate_index(td, 40_000)
    counts = np.bincount(draws.numpy(), minlength=81)
    probs = grid.candidate_log_mass(td).exp().numpy()
    assert chi_square_pvalue(counts, probs) > 1e-3
    base = np.full(81, draws.numel() / 81)  # power check: a uniform law is rejected
    assert stats.chisquare(counts, base).pvalue < 1e-12


def test_batched_shapes_and_sequential_composition():
    class Head(torch.nn.Module):
        def forward(self, observation):
            return observation[..., :2], observation[..., 2:].abs() + 0.1

    actor = TensorDictModule(Head(), ["observation"], ["loc", "scale"])
    seq = TensorDictSequential(actor, GaussianGridCandidates(2, step=0.1))
    td = seq(TensorDict({"observation": torch.randn(2, 3, 4)}, [2, 3]))
    assert td["cpf", "candidates"].shape == (2, 3, 41 * 41, 2)
    assert td["cpf", "candidate_mass"].shape == (2, 3, 41 * 41)
    assert td["cpf", "grid_outside_mass"].shape == (2, 3, 1)
    assert td["cpf", "candidate_mass"].dtype == torch.float32


@pytest.mark.parametrize(
    "loc, scale, match",
    [
        ([float("nan"), 0.0], [0.5, 0.5], r"'loc' must be finite, got nan at index \(0,\)"),
        ([0.0, 0.0], [0.5, float("inf")], r"'scale' must be finite, got inf"),
        ([0.0, 0.0], [0.5, 0.0], r"'scale' must be positive, got min 0.0"),
        ([0.0, 0.0], [-0.1, 0.3], r"'scale' must be positive"),
        ([0.0, 0.0, 0.0], [0.5, 0.5, 0.5], r"'loc' must have last dimension action_dim=2"),
        # the first problem in reading order: loc's value before scale's width
        ([float("nan"), 0.0], [0.5, 0.5, 0.5], r"'loc' must be finite"),
        ([0.0, 0.0], [float("nan"), 0.5, 0.5], r"'scale' must have last dimension"),
    ],
)
def test_errors_bad_inputs(loc, scale, match):
    with pytest.raises(ValueError, match=match):
        GaussianGridCandidates(2)(bear_td(loc, scale))


def test_error_zero_mass_grid():
    # Far too wide a policy for the grid: the cells' mass underflows to zero.
    with pytest.raises(ValueError, match=r"zero base-policy mass \(total cell mass 0.0"):
        GaussianGridCandidates(2)(bear_td([0.0, 0.0], [1e30, 1e30]))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(action_dim=0), "action_dim must be a positive int, got 0"),
        (dict(action_dim=2, step=0.0), "step must be a positive finite number, got 0.0"),
        (dict(action_dim=2, half_width=-1.0), "half_width must be a positive finite number"),
        (dict(action_dim=2, step=0.03), r"must be an integer.*step=0.03"),
        (dict(action_dim=2, squash="sigmoid"), "squash must be 'tanh' or None"),
    ],
)
def test_constructor_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GaussianGridCandidates(**kwargs)


def test_grid_action_box_is_on_the_data_device_for_a_tensordict_without_device():
    # TensorDict(...) without device= has device None; the box's block indices must follow the
    # data (a CUDA state must not get CPU indices). The meta device stands in for an accelerator.
    seen = []

    class Recording(GaussianGridCandidates):
        def block_action_bounds(self, tensordict, lo, hi):
            seen.append((lo.device.type, hi.device.type))
            return super().block_action_bounds(tensordict, lo, hi)

    td = TensorDict(
        {"loc": torch.zeros(3, 2, device="meta"), "scale": torch.ones(3, 2, device="meta")}, [3]
    )
    assert td.device is None
    low, high = Recording(2).to("meta").grid_action_box(td, 2)
    assert seen == [("meta", "meta")]
    assert low.device.type == "meta" and high.device.type == "meta"
    assert low.shape == high.shape == (3, 2)


def test_inputs_fine_agrees_with_validate_inputs_and_one_pass_gives_the_outside_mass():
    """The one-sync test of the filter's hot path accepts exactly what validate_inputs
    accepts, and the fused call returns checked_axis_log_mass and grid_outside_mass."""
    grid = GaussianGridCandidates(2, half_width=1.0, step=0.1)
    bad_values = [float("nan"), float("inf"), -float("inf"), 0.0, -0.5, 1e-30, 3.0]
    for key in ("loc", "scale"):
        for value in bad_values:
            td = TensorDict({"loc": torch.zeros(4, 2), "scale": torch.full((4, 2), 0.4)}, [4])
            td[key][2, 1] = value
            try:
                grid.validate_inputs(td)
                valid = True
            except ValueError:
                valid = False
            assert bool(grid.inputs_fine(td)) == valid, (key, value)
    td = TensorDict({"loc": torch.zeros(4, 2), "scale": torch.full((4, 3), 0.4)}, [4])
    assert grid.inputs_fine(td) is False
    with pytest.raises(ValueError, match="'scale' must have last dimension action_dim=2"):
        grid.checked_axis_log_mass_and_outside(td)
    td = TensorDict({"loc": torch.randn(5, 2), "scale": torch.rand(5, 2) + 0.1}, [5])
    axis_log_mass, alpha = grid.checked_axis_log_mass_and_outside(td)
    torch.testing.assert_close(axis_log_mass, grid.checked_axis_log_mass(td))
    torch.testing.assert_close(alpha, grid.grid_outside_mass(td))


def test_pickled_and_copied_grids_rebuild_their_index_caches():
    import copy
    import pickle

    grid = GaussianGridCandidates(2)
    td = bear_td(torch.randn(3, 2), torch.rand(3, 2) + 0.1)
    index = torch.randint(0, grid.num_candidates, (3, 9))
    actions = grid.candidate_actions(td, index)  # fills the caches
    assert "_axis_index_cache" in grid.__dict__
    for other in (pickle.loads(pickle.dumps(grid)), copy.deepcopy(grid)):
        assert "_axis_index_cache" not in other.__dict__
        assert "_index_powers_cache" not in other.__dict__
        assert torch.equal(other.candidate_actions(td, index), actions)
