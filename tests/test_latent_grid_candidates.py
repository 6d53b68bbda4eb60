from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from torch import nn

from torchrl_cpf.modules.latent_grid_candidates import LatentGridCandidates

OBS = 5


class StandInVAE(nn.Module):
    """Tiny stand-in with the BCQ actor interface: decode(observation, z) -> action in [-1, 1].

    It concatenates its inputs, so it needs equal batch shapes (broadcast_observation=False);
    `broadcasting=True` makes it accept a [*B, 1, D] observation against [*B, k, L] latents.
    """

    latent_dim = 4
    latent_clip = 0.5

    def __init__(self, broadcasting: bool = False):
        super().__init__()
        self.broadcasting = broadcasting
        self.mix = nn.Linear(OBS + 4, 2)
        with torch.no_grad():
            self.mix.weight.copy_(torch.linspace(-1, 1, 2 * (OBS + 4)).reshape(2, OBS + 4))
            self.mix.bias.fill_(0.1)

    def decode(self, observation, z):
        if self.broadcasting:
            observation = observation.expand(*z.shape[:-1], observation.shape[-1])
        return torch.tanh(self.mix(torch.cat([observation, z], -1)))


class StandInBCQActor(nn.Module):
    def __init__(self, broadcasting: bool = False):
        super().__init__()
        self.vae = StandInVAE(broadcasting)

    def perturbation(self, observation, action):
        return (action + 0.1 * torch.tanh(observation[..., :2])).clamp(-1, 1)


def reference_actions(actor, observation, latents):
    out = []
    for z in latents:
        zt = torch.tensor(z, dtype=torch.float32)
        out.append(actor.perturbation(observation, actor.vae.decode(observation, zt)))
    return torch.stack(out)


def test_grid_points_actions_and_row_major_order():
    actor = StandInBCQActor()
    grid = LatentGridCandidates(actor, points_per_axis=3, broadcast_observation=False)
    observation = torch.randn(OBS)
    td = grid(TensorDict({"observation": observation}, []))
    latents = list(itertools.product([-0.5, 0.0, 0.5], repeat=4))  # row-major, last axis fastest
    with torch.no_grad():
        expected = reference_actions(actor, observation, latents)
    torch.testing.assert_close(td["cpf", "candidates"], expected)
    assert grid.num_candidates == 81 and grid.action_dim == 2


@pytest.mark.parametrize("points", [1, 4, 9])
def test_clipped_prior_cell_masses(points):
    grid = LatentGridCandidates(StandInBCQActor(), broadcast_observation=False, points_per_axis=points)
    td = grid(TensorDict({"observation": torch.zeros(2, OBS)}, [2]))
    mass = td["cpf", "candidate_mass"][0].double().numpy()
    z = np.linspace(-0.5, 0.5, points) if points > 1 else np.zeros(1)
    edges = np.concatenate([[-np.inf], (z[1:] + z[:-1]) / 2, [np.inf]])
    axis = np.diff(stats.norm.cdf(edges))  # clipping folds the tails onto the outer cells
    expected = np.array([np.prod(c) for c in itertools.product(axis, repeat=4)])
    np.testing.assert_allclose(mass, expected, rtol=1e-5)
    assert mass.sum() == pytest.approx(1.0, abs=1e-5)
    assert td["cpf", "grid_outside_mass"][0].item() == pytest.approx(0.0, abs=1e-6)


def test_truncated_prior_alpha():
    grid = LatentGridCandidates(StandInBCQActor(), broadcast_observation=False, points_per_axis=5, fold_tails=False)
    td = grid(TensorDict({"observation": torch.zeros(OBS)}, []))
    inside = (stats.norm.cdf(0.5) - stats.norm.cdf(-0.5)) ** 4
    assert td["cpf", "candidate_mass"].double().sum().item() == pytest.approx(inside, rel=1e-5)
    assert td["cpf", "grid_outside_mass"].item() == pytest.approx(1 - inside, rel=1e-5)
    # outer cells are clipped at the box: half as wide as the inner ones
    z = np.linspace(-0.5, 0.5, 5)
    edges = np.concatenate([[-0.5], (z[1:] + z[:-1]) / 2, [0.5]])
    axis = np.diff(stats.norm.cdf(edges))
    np.testing.assert_allclose(grid.cell_log_mass.exp().numpy(), axis, rtol=1e-9)


def test_broadcast_observation_equals_expanded_observation():
    torch.manual_seed(0)
    expanded = LatentGridCandidates(StandInBCQActor(), broadcast_observation=False, points_per_axis=3)
    broadcast = LatentGridCandidates(StandInBCQActor(broadcasting=True), points_per_axis=3)
    broadcast.vae.load_state_dict(expanded.vae.state_dict())
    td = TensorDict({"observation": torch.randn(4, OBS)}, [4])
    with torch.no_grad():
        torch.testing.assert_close(broadcast.candidate_actions(td), expanded.candidate_actions(td))
    with pytest.raises(ValueError, match="pass broadcast_observation=False"):
        LatentGridCandidates(StandInBCQActor(), points_per_axis=3).candidate_actions(td)


def test_default_resolution():
    grid = LatentGridCandidates(StandInBCQActor(), broadcast_observation=False)
    assert grid.points_per_axis == 9 and grid.num_candidates == 9**4


def test_selected_candidates_equal_full_grid_and_batch():
    grid = LatentGridCandidates(StandInBCQActor(), broadcast_observation=False, points_per_axis=5)
    td = TensorDict({"observation": torch.randn(3, OBS)}, [3])
    with torch.no_grad():
        full = grid.candidate_actions(td)
        index = torch.randint(0, grid.num_candidates, (3, 11))
        picked = grid.candidate_actions(td, index)
    torch.testing.assert_close(picked, torch.gather(full, 1, index.unsqueeze(-1).expand(3, 11, 2)))
    assert full.shape == (3, 625, 2)


def test_sampling_follows_the_prior_cells_chi_square():
    torch.manual_seed(0)
    grid = LatentGridCandidates(StandInBCQActor(), broadcast_observation=False, points_per_axis=3)
    td = TensorDict({"observation": torch.zeros(OBS)}, [])
    draws = grid.sample_candidate_index(td, 40_000)
    counts = np.bincount(draws.numpy(), minlength=81)
    probs = grid.candidate_log_mass(td).exp().numpy()
    assert stats.chisquare(counts, probs / probs.sum() * counts.sum()).pvalue > 1e-3


def test_error_actor_without_interface():
    class NoVAE(nn.Module):
        def perturbation(self, o, a):
            return a

    with pytest.raises(TypeError, match=r"needs a BCQ actor with a `vae`.*NoVAE"):
        LatentGridCandidates(NoVAE())

    class NoPerturbation(nn.Module):
        def __init__(self):
            super().__init__()
            self.vae = StandInVAE()

    with pytest.raises(TypeError, match="callable `perturbation`"):
        LatentGridCandidates(NoPerturbation())


@pytest.mark.parametrize(
    "attr, value, match",
    [
        ("latent_dim", 0, "vae.latent_dim must be a positive int, got 0"),
        ("latent_clip", -0.5, "vae.latent_clip must be a positive finite number, got -0.5"),
        ("latent_clip", float("nan"), "vae.latent_clip must be a positive finite number"),
    ],
)
def test_error_bad_vae_attributes(attr, value, match):
    actor = StandInBCQActor()
    setattr(actor.vae, attr, value)
    with pytest.raises(ValueError, match=match):
        LatentGridCandidates(actor)


def test_error_bad_points_and_observation():
    with pytest.raises(ValueError, match="points_per_axis must be a positive int, got 0"):
        LatentGridCandidates(StandInBCQActor(), broadcast_observation=False, points_per_axis=0)
    grid = LatentGridCandidates(StandInBCQActor(), broadcast_observation=False, points_per_axis=3)
    observation = torch.zeros(2, OBS)
    observation[1, 0] = float("nan")
    with pytest.raises(ValueError, match=r"'observation' must be finite, got nan at index \(1, 0\)"):
        grid(TensorDict({"observation": observation}, [2]))


# ------------------------------------------------------------------ action boxes of the grid
def trained_like_bcq(seed: int):
    from torchrl_cpf.modules.bcq_actor import BCQActor
    from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
    from torchrl_cpf.modules.conditional_vae import ConditionalVAE

    torch.manual_seed(seed)
    return BCQActor(ConditionalVAE(6, 2, hidden_size=32), BCQPerturbation(6, 2, hidden_sizes=[32]),
                    num_samples=1)


@pytest.mark.parametrize("method", ["linear", "interval"])
def test_decode_bounds_hold_sampled_decodes_and_linear_is_tighter(method):
    vae = trained_like_bcq(0).vae
    obs = torch.randn(20, 1, 6)
    lo = torch.rand(20, 8, 4) - 0.5
    hi = lo + 0.3 * torch.rand(20, 8, 4)
    low, high = vae.decode_bounds(obs, lo, hi, method=method)
    t = torch.rand(20, 8, 200, 4)
    z = (lo.unsqueeze(-2) + t * (hi - lo).unsqueeze(-2)).reshape(20, 1600, 4)
    z = torch.cat([z, lo, hi], 1)  # corners of the boxes too
    a = vae.decode(obs, z).double()
    inside_low = torch.cat([low.repeat_interleave(200, 1), low, low], 1)
    inside_high = torch.cat([high.repeat_interleave(200, 1), high, high], 1)
    assert ((a >= inside_low) & (a <= inside_high)).all()
    if method == "linear":
        ilow, ihigh = vae.decode_bounds(obs, lo, hi, method="interval")
        width, iwidth = high - low, ihigh - ilow
        assert (width <= iwidth + 1e-12).all()
        assert width.mean() < 0.2 * iwidth.mean()  # measured 0.06x on this network
    with pytest.raises(ValueError, match="method must be 'linear' or 'interval', got 'crown'"):
        vae.decode_bounds(obs, lo, hi, method="crown")


@pytest.mark.parametrize("splits", [1, 2, 3])
def test_grid_action_boxes_hold_every_candidate(splits):
    grid = LatentGridCandidates(trained_like_bcq(1), points_per_axis=5, box_splits=splits)
    td = TensorDict({"observation": torch.randn(7, 6)}, [7])
    low, high = grid.grid_action_boxes(td, 2)
    assert low.shape == high.shape == (7, splits ** 4, 2)
    actions = grid.candidate_actions(td).double().unsqueeze(-2)  # [7, n, 1, 2]
    inside = ((actions >= low.unsqueeze(1)) & (actions <= high.unsqueeze(1))).all(-1)  # [7, n, m]
    assert inside.any(-1).all()  # brute force: every candidate lies in one of the boxes
    # each candidate lies in the box of its latent sub-box (the cell that holds its point)
    points = grid.candidate_points(td)[0].double()  # [n, 4]
    cell = ((points + 0.5) / (1.0 / splits)).floor().clamp(0, splits - 1).long()
    flat_cell = (cell * splits ** torch.arange(3, -1, -1)).sum(-1)
    assert inside[:, torch.arange(grid.num_candidates), flat_cell].all()


@pytest.mark.parametrize("splits", [1, 2, 3])
def test_box_membership_is_the_closed_sub_boxes_and_their_bounds_hold_their_candidates(splits):
    grid = LatentGridCandidates(trained_like_bcq(1), points_per_axis=5, box_splits=splits)
    td = TensorDict({"observation": torch.randn(4, 6)}, [4])
    member = grid.box_membership(splits, torch.float32, torch.device("cpu"))
    assert member.shape == (splits ** 4, grid.num_candidates)
    # independent: box (c_1..c_4) holds z iff edges[c_a] <= z_a <= edges[c_a + 1] on every axis
    points = grid.candidate_points(td)[0].double()  # [n, 4], the float32 points
    edges = [-0.5 + j / splits for j in range(splits + 1)]
    for box, cell in enumerate(itertools.product(range(splits), repeat=4)):
        expected = torch.ones(grid.num_candidates, dtype=torch.bool)
        for axis, c in enumerate(cell):
            lo = edges[c] - (1e-6 if c == 0 else 0.0)
            hi = edges[c + 1] + (1e-6 if c == splits - 1 else 0.0)
            expected &= (points[:, axis] >= lo) & (points[:, axis] <= hi)
        assert torch.equal(member[box], expected)
    assert member.any(0).all()  # every candidate lies in some box
    if splits == 2:  # the centre point lies on the inner edge of every axis: in all 16 boxes
        centre = int((points.abs().sum(-1) == 0).nonzero())
        assert int(member[:, centre].sum()) == 16
    # brute force: each box's action bounds hold the decoded actions of the candidates it holds
    low, high = grid.grid_action_boxes(td, 2, splits)  # [4, m, 2]
    actions = grid.candidate_actions(td).double()  # [4, n, 2]
    inside = ((actions.unsqueeze(1) >= low.unsqueeze(2))
              & (actions.unsqueeze(1) <= high.unsqueeze(2))).all(-1)  # [4, m, n]
    assert inside[:, member].all()


def test_precheck_box_levels_go_from_the_whole_latent_box_to_the_sub_boxes():
    actor = trained_like_bcq(2)
    assert LatentGridCandidates(actor, points_per_axis=3).precheck_box_levels() == (1, 2)
    assert LatentGridCandidates(actor, points_per_axis=3, box_splits=3).precheck_box_levels() == (1, 3)
    assert LatentGridCandidates(actor, points_per_axis=3, box_splits=1).precheck_box_levels() == (1,)
    assert LatentGridCandidates(actor, points_per_axis=3, box_splits=0).precheck_box_levels() == (0,)
    # the stand-ins give no decoder bounds: the perturbation's action range, nothing to split
    stand_in = LatentGridCandidates(StandInBCQActor(), points_per_axis=3)
    assert stand_in.precheck_box_levels() == (2,)
    assert stand_in.box_membership(2, torch.float32, torch.device("cpu")) is None
    assert LatentGridCandidates.precheck_before_rounds


def test_grid_action_boxes_fall_back_to_the_action_range():
    actor = trained_like_bcq(2)
    td = TensorDict({"observation": torch.randn(3, 6)}, [3])
    low, high = LatentGridCandidates(actor, points_per_axis=3, box_splits=0).grid_action_boxes(td, 2)
    assert torch.equal(low, -torch.ones(3, 1, 2, dtype=torch.float64)) and torch.equal(high, -low)
    tight_low, tight_high = LatentGridCandidates(actor, points_per_axis=3).grid_action_boxes(td, 2)
    assert ((tight_high - tight_low) < 2.0).all()
    # networks without bounds (the stand-ins): the perturbation's range, or None without one
    assert LatentGridCandidates(StandInBCQActor(), points_per_axis=3).grid_action_boxes(td, 2) is None


@pytest.mark.parametrize("bad", [-1, 1.5, True, "2"])
def test_error_bad_box_splits(bad):
    with pytest.raises(ValueError, match="box_splits must be a non-negative int"):
        LatentGridCandidates(StandInBCQActor(), box_splits=bad)


def test_subclasses_with_their_own_decoding_need_their_own_bounds():
    """The inherited bounds bound the stock decoding: a subclass that decodes otherwise gets
    no bounds (the filter then evaluates the candidates) unless it brings its own; the
    perturbation likewise. The latent grid's proofs follow."""
    from torchrl_cpf.modules.bcq_actor import BCQActor
    from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
    from torchrl_cpf.modules.conditional_vae import ConditionalVAE

    class Halved(ConditionalVAE):
        def decode(self, observation, z):  # noqa: ANN001, ANN201
            return super().decode(observation, z) * 0.5

    class HalvedWithBounds(Halved):
        def decode_bounds(self, *args, **kwargs):  # noqa: ANN002, ANN003, ANN201
            low, high = super().decode_bounds(*args, **kwargs)
            return low * 0.5, high * 0.5

    class OwnBoundsOnly(ConditionalVAE):
        def decode_bounds(self, *args, **kwargs):  # noqa: ANN002, ANN003, ANN201
            return super().decode_bounds(*args, **kwargs)

    class Doubled(BCQPerturbation):
        def forward(self, observation, action):  # noqa: ANN001, ANN201
            return super().forward(observation, action) * 2

    assert ConditionalVAE(6, 2).supports_interval_bounds
    assert not Halved(6, 2).supports_interval_bounds
    assert HalvedWithBounds(6, 2).supports_interval_bounds
    assert OwnBoundsOnly(6, 2).supports_interval_bounds
    assert BCQPerturbation(6, 2).supports_interval_bounds
    assert not Doubled(6, 2).supports_interval_bounds
    assert not ConditionalVAE(6, 2, matmul_dtype=torch.bfloat16).supports_interval_bounds
    perturbation = BCQPerturbation(6, 2, hidden_sizes=[16])
    stock = LatentGridCandidates(BCQActor(ConditionalVAE(6, 2), perturbation, num_samples=1))
    halved = LatentGridCandidates(BCQActor(Halved(6, 2), perturbation, num_samples=1))
    assert stock._decoder_bounds_apply() and not halved._decoder_bounds_apply()
