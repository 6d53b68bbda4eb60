"""Property-based tests (hypothesis) of calibrate_bias, the candidate grids and the filter.

Over arbitrary shapes, NaN/inf, empty batches and extreme values every call either returns a
result that is checked against an independent reference (a brute force over every bias between
the breakpoints with exact rational arithmetic, scipy's normal CDF, a full-grid evaluation of
every candidate), or raises a ValueError / TypeError / KeyError whose message names the
offending value -- never another exception from deep inside torch, never a silently wrong bias.
``docs/reliability.md`` tabulates the inputs tried and what the user gets.
"""
from __future__ import annotations

import math
import re
import warnings
from fractions import Fraction

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy import stats
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cpf.calibration.calibrate_bias import calibrate_bias
from torchrl_cpf.calibration.reject_all_warning import RejectAllWarning
from torchrl_cpf.modules.cpf_filter import CPFFilter
from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
from torchrl_cpf.modules.latent_grid_candidates import LatentGridCandidates
from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator

SETTINGS = settings(max_examples=200, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


@pytest.fixture(autouse=True, scope="module")
def single_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


# ============================================================================ calibrate_bias
# Margins on a 1/16 grid (every interval between breakpoints then holds float32 values, so the
# float32 bias of calibrate_bias can realise every interval) plus extremes of +-1e30.
MARGIN = st.one_of(st.integers(-96, 96).map(lambda k: k / 16),
                   st.sampled_from([-1e30, 1e30, 0.0]))
XI = st.sampled_from([0.0, 0.05, 0.1, 0.25])


@st.composite
def datasets(draw) -> tuple[list[float], list[int]]:
    n = draw(st.integers(2, 9))
    if draw(st.integers(0, 4)) == 0:  # all-equal margins
        margins = [draw(MARGIN)] * n
    else:
        margins = draw(st.lists(MARGIN, min_size=n, max_size=n))
    costs = draw(st.lists(st.integers(0, 1), min_size=n, max_size=n))
    assume(0 < sum(costs) < n)
    return margins, costs


def exact_feasibility(margins, costs, bias, delta, epsilon, w_bar, radius, prior):
    """``(n_accept, feasible, tie)`` at ``bias`` from the definitions, in exact arithmetic.

    The counts use the breakpoint form of the implementation (``b <= -d``, ``b <= -d - r``,
    ``b <= -d + r`` in float64); ``tie`` flags a posterior within 1e-9 of delta' (where the
    float64 checks may legitimately go either way)."""
    n, n1 = len(costs), sum(costs)
    n0 = n - n1
    accept = sum(bias <= -d for d in margins)
    plus1 = sum(c == 1 and bias <= -d + radius for d, c in zip(margins, costs))
    minus0 = sum(c == 0 and bias <= -d - radius for d, c in zip(margins, costs))
    minus1 = sum(c == 1 and bias <= -d - radius for d, c in zip(margins, costs))
    if accept == 0:
        return 0, True, False
    p0, p1 = (Fraction(n0, n), Fraction(n1, n)) if prior is None else (
        Fraction(1) - Fraction(prior), Fraction(prior))
    numerator = Fraction(plus1, n1) * p1
    denominator = Fraction(minus0, n0) * p0 + Fraction(minus1, n1) * p1
    if denominator == 0:
        return accept, False, False
    posterior = numerator / denominator
    delta_prime = (Fraction(delta) - Fraction(epsilon)) / (Fraction(w_bar) * Fraction(accept, n))
    tie = abs(posterior - delta_prime) <= Fraction(1, 10**9) * delta_prime
    return accept, posterior <= delta_prime, tie


def brute_force_best_accept(margins, costs, delta, epsilon, w_bar, xi, prior):
    """Largest acceptance over a bias inside every interval between breakpoints (and +inf)."""
    radius = math.sqrt(2.0) * xi
    points = sorted({-d for d in margins} | {-d - radius for d in margins}
                    | {-d + radius for d in margins})
    biases = [points[0] - max(1.0, abs(points[0]))]
    biases += [0.5 * (a + b) for a, b in zip(points[:-1], points[1:])]
    biases.append(math.inf)
    best, any_tie = 0, False
    for bias in biases:
        accept, feasible, tie = exact_feasibility(
            margins, costs, bias, delta, epsilon, w_bar, radius, prior)
        any_tie |= tie
        if feasible:
            best = max(best, accept)
    return best, any_tie


@SETTINGS
@given(data=datasets(), xi=XI, delta=st.floats(0.01, 0.9), epsilon_fraction=st.sampled_from(
    [0.0, 0.0, 0.3]), w_bar=st.floats(0.05, 20.0), dtype=st.sampled_from(
    [torch.float32, torch.float64]), prior=st.sampled_from([None, None, 0.2]))
def test_calibrate_bias_equals_a_brute_force_and_its_bias_certifies(
    data, xi, delta, epsilon_fraction, w_bar, dtype, prior
):
    margins, costs = data
    margins_t = torch.tensor(margins, dtype=dtype)
    margins = margins_t.double().tolist()  # what the function sees (float32 rounds 1e30)
    epsilon = epsilon_fraction * delta
    best, tie = brute_force_best_accept(margins, costs, delta, epsilon, w_bar, xi, prior)
    assume(not tie)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cert = calibrate_bias(margins_t, torch.tensor(costs), delta=delta, epsilon=epsilon,
                              w_bar=w_bar, xi=xi, prior=prior)
    assert cert.feasible
    if best == 0:
        assert cert.reject_all and cert.bias == math.inf
        assert any(issubclass(w.category, RejectAllWarning) for w in caught)
        return
    assert not cert.reject_all and cert.n_accept == best
    # the returned bias itself, recounted from scratch: same acceptance, feasible, float32
    assert float(np.float32(cert.bias)) == cert.bias
    accept, feasible, _ = exact_feasibility(margins, costs, cert.bias, delta, epsilon, w_bar,
                                            math.sqrt(2.0) * xi, prior)
    assert (accept, feasible) == (cert.n_accept, True)
    assert cert.bound <= delta
    # and it is strictly inside its interval: no margin sits on the decision boundary
    assert all(d + cert.bias != 0 for d in margins)


@SETTINGS
@given(data=datasets(), index=st.integers(0, 8),
       bad=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_calibrate_bias_names_a_non_finite_margin(data, index, bad):
    margins, costs = data
    index = index % len(margins)
    margins[index] = bad
    with pytest.raises(ValueError, match=re.escape(f"margins[{index}] = {bad}")):
        calibrate_bias(torch.tensor(margins), torch.tensor(costs), delta=0.1)


@SETTINGS
@given(data=datasets(), index=st.integers(0, 8), bad=st.one_of(
    st.floats(allow_nan=True).filter(lambda v: v not in (0.0, 1.0)), st.sampled_from([2, -1])))
def test_calibrate_bias_names_a_non_binary_cost(data, index, bad):
    margins, costs = data
    index = index % len(margins)
    costs = [float(c) for c in costs]
    costs[index] = bad
    with pytest.raises(ValueError, match=re.escape(f"costs[{index}] = ")):
        calibrate_bias(torch.tensor(margins), torch.tensor(costs, dtype=torch.float64),
                       delta=0.1)


@SETTINGS
@given(shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=3).filter(
    lambda s: len(s) != 1))
def test_calibrate_bias_rejects_arrays_that_are_not_1d(shape):
    with pytest.raises(ValueError, match=r"must be 1-D, got shape"):
        calibrate_bias(torch.zeros(shape), torch.zeros(shape), delta=0.1)


@SETTINGS
@given(n=st.integers(0, 6), m=st.integers(0, 6), single_class=st.integers(0, 1))
def test_calibrate_bias_rejects_empty_mismatched_and_single_class_data(n, m, single_class):
    margins = torch.linspace(-1, 1, n)
    if n != m:
        with pytest.raises(ValueError, match=f"same length, got {n} and {m}"):
            calibrate_bias(margins, torch.zeros(m), delta=0.1)
    elif n == 0:
        with pytest.raises(ValueError, match="empty"):
            calibrate_bias(margins, torch.zeros(0), delta=0.1)
    else:  # one sample, or every sample of one class
        name = "c=1 \\(unsafe\\)" if single_class == 0 else "c=0 \\(safe\\)"
        with pytest.raises(ValueError, match=f"no {name} sample"):
            calibrate_bias(margins, torch.full((n,), float(single_class)), delta=0.1)


BAD_SCALARS = [
    (dict(delta=1.0), ValueError, "delta must satisfy epsilon < delta < 1, got delta=1.0"),
    (dict(delta=0.01, epsilon=0.02), ValueError, "delta=0.01 <= epsilon=0.02"),
    (dict(delta=math.nan), ValueError, "delta must not be NaN"),
    (dict(delta=-0.5), ValueError, "delta=-0.5 <= epsilon=0.0"),
    (dict(delta="0.1"), TypeError, "delta must be a real number, got '0.1'"),
    (dict(delta=None), TypeError, "delta must be a real number, got None"),
    (dict(delta=torch.tensor([0.1, 0.2])), TypeError, "delta must be a real scalar"),
    (dict(epsilon=-0.01), ValueError, "epsilon must be >= 0.0, got -0.01"),
    (dict(w_bar=0.0), ValueError, "w_bar must be > 0.0, got 0.0"),
    (dict(w_bar=math.inf), ValueError, "w_bar must be finite, got inf"),
    (dict(w_bar=True), TypeError, "w_bar must be a real number, got True"),
    (dict(xi=-1.0), ValueError, "xi must be >= 0.0, got -1.0"),
    (dict(xi=math.nan), ValueError, "xi must not be NaN"),
    (dict(prior=0.0), ValueError, "prior must be > 0.0, got 0.0"),
    (dict(prior=(0.5, 0.6)), ValueError, r"\(0.5, 0.6\) must sum to 1"),
    (dict(prior="a"), TypeError, "prior must be None"),
]


@pytest.mark.parametrize("kwargs, error, match", BAD_SCALARS)
def test_calibrate_bias_names_a_bad_scalar(kwargs, error, match):
    margins, costs = torch.tensor([-1.0, 0.5, 1.0]), torch.tensor([0, 1, 0])
    with pytest.raises(error, match=match):
        calibrate_bias(margins, costs, **{"delta": 0.1, **kwargs})


@pytest.mark.parametrize("margins, costs, error, match", [
    ([-1.0, 1.0], torch.tensor([0, 1]), TypeError, "margins must be a torch.Tensor, got list"),
    (np.array([-1.0, 1.0]), torch.tensor([0, 1]), TypeError, "got ndarray"),
    (torch.tensor([-1.0, 1.0]), [0, 1], TypeError, "costs must be a torch.Tensor, got list"),
    (torch.tensor([True, False]), torch.tensor([0, 1]), TypeError, "got dtype torch.bool"),
    (torch.tensor([1 + 1j, 2j]), torch.tensor([0, 1]), TypeError, "must be real"),
])
def test_calibrate_bias_names_a_bad_type(margins, costs, error, match):
    with pytest.raises(error, match=match):
        calibrate_bias(margins, costs, delta=0.1)


# ============================================================================ candidate grids
GRIDS = st.sampled_from([(0.5, 0.25), (1.0, 0.5), (1.0, 1.0)])  # (half_width, step)
BATCH = st.lists(st.integers(0, 3), min_size=0, max_size=3).map(tuple)
F32_1E30 = float(np.float32(1e30))
F32_1EM30 = float(np.float32(1e-30))
LOC = st.floats(-F32_1E30, F32_1E30, allow_nan=False, width=32)
SCALE = st.one_of(st.floats(F32_1EM30, F32_1E30, width=32),
                  st.sampled_from([F32_1EM30, 1.0, F32_1E30]))


def normal_cell_mass(offsets, step, sigma):
    upper, lower = (offsets + step / 2) / sigma, (offsets - step / 2) / sigma
    return stats.norm.cdf(upper) - stats.norm.cdf(lower)


@SETTINGS
@given(action_dim=st.integers(1, 3), grid_spec=GRIDS, batch=BATCH, data=st.data())
def test_gaussian_grid_over_arbitrary_batches_and_extremes(action_dim, grid_spec, batch, data):
    half_width, step = grid_spec
    grid = GaussianGridCandidates(action_dim, half_width=half_width, step=step)
    shape = (*batch, action_dim)
    loc = data.draw(hnp.arrays(np.float32, shape, elements=LOC))
    scale = data.draw(hnp.arrays(np.float32, shape, elements=SCALE))
    td = TensorDict({"loc": torch.from_numpy(loc), "scale": torch.from_numpy(scale)}, batch)
    try:
        out = grid(td)
    except ValueError as error:  # only a policy far wider than the grid (mass underflows)
        assert "zero base-policy mass" in str(error) and scale.max() > 1e14
        return
    n = grid.points_per_axis ** action_dim
    candidates = out["cpf", "candidates"]
    mass = out["cpf", "candidate_mass"].double()
    alpha = out["cpf", "grid_outside_mass"].double()
    assert candidates.shape == (*batch, n, action_dim) and mass.shape == (*batch, n)
    assert alpha.shape == (*batch, 1)
    assert bool(torch.isfinite(candidates).all()) and bool((candidates.abs() <= 1).all())
    assert bool((mass >= 0).all()) and bool((mass.sum(-1) <= 1 + 1e-5).all())
    assert bool(((alpha >= 0) & (alpha <= 1)).all())
    assert torch.allclose(mass.sum(-1) + alpha.squeeze(-1), torch.ones(batch, dtype=torch.float64),
                          atol=1e-4)
    # independent reference: scipy's normal CDF per axis, outer product, tanh of the points
    offsets = np.linspace(-half_width, half_width, grid.points_per_axis)
    flat_loc, flat_scale = loc.reshape(-1, action_dim), scale.reshape(-1, action_dim)
    for row, (mu, sigma) in enumerate(zip(flat_loc, flat_scale)):
        per_axis = [normal_cell_mass(offsets, step, float(s)) for s in sigma]
        reference = per_axis[0]
        for axis_mass in per_axis[1:]:
            reference = np.multiply.outer(reference, axis_mass).reshape(-1)
        np.testing.assert_allclose(mass.reshape(-1, n)[row].numpy(), reference, atol=2e-6)
        points = np.stack(np.meshgrid(*[m + offsets.astype(np.float32) for m in mu],
                                      indexing="ij"), -1).reshape(n, action_dim)
        np.testing.assert_allclose(candidates.reshape(-1, n, action_dim)[row].numpy(),
                                   np.tanh(points.astype(np.float32)), atol=1e-6)


@SETTINGS
@given(batch=BATCH.filter(lambda b: math.prod(b) > 0), which=st.sampled_from(["loc", "scale"]),
       bad=st.sampled_from([math.nan, math.inf, -math.inf]), data=st.data())
def test_gaussian_grid_names_non_finite_inputs(batch, which, bad, data):
    loc, scale = torch.zeros(*batch, 2), torch.ones(*batch, 2)
    target = loc if which == "loc" else scale
    index = tuple(data.draw(st.integers(0, s - 1)) for s in (*batch, 2))
    target[index] = bad
    with pytest.raises(ValueError, match=f"'{which}' must be finite, got {bad}"):
        GaussianGridCandidates(2)(TensorDict({"loc": loc, "scale": scale}, batch))


@SETTINGS
@given(batch=BATCH.filter(lambda b: math.prod(b) > 0),
       bad=st.floats(-F32_1E30, 0.0, width=32), width=st.sampled_from([1, 3]))
def test_gaussian_grid_names_non_positive_scales_and_wrong_widths(batch, bad, width):
    loc, scale = torch.zeros(*batch, 2), torch.ones(*batch, 2)
    scale.view(-1, 2)[0, 1] = bad
    with pytest.raises(ValueError, match="'scale' must be positive, got min"):
        GaussianGridCandidates(2)(TensorDict({"loc": loc, "scale": scale}, batch))
    td = TensorDict({"loc": torch.zeros(*batch, width), "scale": torch.ones(*batch, width)}, batch)
    with pytest.raises(ValueError, match=f"'loc' must have last dimension action_dim=2, got shape"):
        GaussianGridCandidates(2)(td)
    with pytest.raises(KeyError, match="reads 'scale'"):
        GaussianGridCandidates(2)(TensorDict({"loc": torch.zeros(*batch, 2)}, batch))


class LatentVAE(nn.Module):
    latent_clip = 0.5

    def __init__(self, latent_dim: int):
        super().__init__()
        self.latent_dim = latent_dim

    def decode(self, observation: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return torch.tanh(observation[..., :2] + z[..., :1] - z[..., -1:])


class LatentActor(nn.Module):
    def __init__(self, latent_dim: int):
        super().__init__()
        self.vae = LatentVAE(latent_dim)

    def perturbation(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return (action + 0.1 * torch.tanh(observation[..., 2:4])).clamp(-1, 1)


@SETTINGS
@given(latent_dim=st.integers(1, 3), points=st.integers(1, 4), fold_tails=st.booleans(),
       batch=BATCH, data=st.data())
def test_latent_grid_over_arbitrary_batches_and_extremes(latent_dim, points, fold_tails, batch,
                                                         data):
    grid = LatentGridCandidates(LatentActor(latent_dim), points_per_axis=points,
                                fold_tails=fold_tails)
    observation = data.draw(hnp.arrays(np.float32, (*batch, 4), elements=LOC))
    out = grid(TensorDict({"observation": torch.from_numpy(observation)}, batch))
    n = points ** latent_dim
    mass = out["cpf", "candidate_mass"].double()
    candidates = out["cpf", "candidates"]
    assert mass.shape == (*batch, n) and candidates.shape == (*batch, n, 2)
    assert bool(torch.isfinite(candidates).all()) and bool((candidates.abs() <= 1).all())
    # reference: the latent prior's mass of each cell (clipped prior folds the tails in)
    clip = 0.5
    centres = np.linspace(-clip, clip, points) if points > 1 else np.zeros(1)
    edges = np.concatenate([[-np.inf if fold_tails else -clip],
                            0.5 * (centres[1:] + centres[:-1]),
                            [np.inf if fold_tails else clip]])
    axis = np.diff(stats.norm.cdf(edges))
    reference = axis
    for _ in range(latent_dim - 1):
        reference = np.multiply.outer(reference, axis).reshape(-1)
    for row in mass.reshape(-1, n):
        np.testing.assert_allclose(row.numpy(), reference, atol=1e-6)
    assert bool((mass.sum(-1) <= 1 + 1e-5).all()) and bool((mass >= 0).all())


@SETTINGS
@given(batch=BATCH.filter(lambda b: math.prod(b) > 0),
       bad=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_latent_grid_names_non_finite_observations(batch, bad):
    observation = torch.zeros(*batch, 4)
    observation.view(-1, 4)[-1, 3] = bad
    grid = LatentGridCandidates(LatentActor(2), points_per_axis=3)
    with pytest.raises(ValueError, match=f"'observation' must be finite, got {bad}"):
        grid(TensorDict({"observation": observation}, batch))
    with pytest.raises(KeyError, match="reads 'observation'"):
        grid(TensorDict({}, batch))


# ============================================================================ the filter
OBS_DIM = 3


def constant_margin_estimator(value: float) -> SafetyMarginEstimator:
    """d = value for every (s, a): all-equal margins."""
    estimator = SafetyMarginEstimator(OBS_DIM, 2, [0, 1], margins=0.0, hidden_sizes=[4])
    with torch.no_grad():
        for parameter in estimator.parameters():
            parameter.zero_()
        estimator.module.trunk[-1].bias.fill_(value)
    return estimator


def random_estimator(seed: int) -> SafetyMarginEstimator:
    torch.manual_seed(seed)
    return SafetyMarginEstimator(OBS_DIM, 2, [0, 1], margins=0.0, hidden_sizes=[8, 8])


class GaussianHead(nn.Module):
    """loc = loc + 0.1 * s[:2] (``follow``) or the constant ``loc``; a constant scale."""

    def __init__(self, loc: float, scale: float, follow: bool = True):
        super().__init__()
        self.loc, self.scale, self.follow = loc, scale, follow

    def forward(self, observation: torch.Tensor):
        loc = torch.full((*observation.shape[:-1], 2), self.loc)
        if self.follow:
            loc = loc + observation[..., :2].float() * 0.1
        return loc, torch.full_like(loc, self.scale), torch.tanh(loc)


@st.composite
def filter_cases(draw):
    kind = draw(st.sampled_from(["random", "constant"]))
    if kind == "constant":
        value = draw(st.sampled_from([-1e30, -1.0, 0.0, 0.3, 1e30]))
        estimator = constant_margin_estimator(value)
        bias = draw(st.sampled_from([-math.inf, -1e30, -value, 0.0, 1e30, math.inf]))
    else:
        estimator = random_estimator(draw(st.integers(0, 5)))
        bias = draw(st.sampled_from([-math.inf, -1e30, 1e30, math.inf, "partial", "partial"]))
    return estimator, bias


def all_candidate_decisions(grid, estimator, td):
    """Brute force: every candidate of every row, predicted safe or not, its log mass, and
    whether ``d + b`` is within float32 rounding of 0 (where another summation order, e.g. the
    filter's native kernel, may decide the other way)."""
    flat = td.reshape(td.batch_size.numel())  # not reshape(-1): tensordict maps it to 1 if empty
    observation = flat["observation"]
    actions = grid.candidate_actions(flat)
    safe = ~estimator.predicted_unsafe_for_candidates(observation, actions)
    d = estimator.unsafe_logit_for_candidates(observation, actions).double()
    total = d + estimator.calibration_bias.double()
    tie = total.abs() <= 1e-5 * d.abs().clamp_min(1.0)
    return actions, safe, grid.candidate_log_mass(flat), tie


@SETTINGS
@given(case=filter_cases(), batch=BATCH, fast=st.booleans(),
       mode=st.sampled_from([ExplorationType.RANDOM, ExplorationType.DETERMINISTIC]),
       loc=st.sampled_from([0.0, 3.0, -1e30, 1e30]), scale=st.sampled_from([1e-30, 0.3, 2.0]),
       data=st.data())
def test_filter_action_is_a_predicted_safe_candidate_unless_infeasible(
    case, batch, fast, mode, loc, scale, data
):
    estimator, bias = case
    grid = GaussianGridCandidates(2, half_width=1.0, step=0.5)
    actor = TensorDictModule(GaussianHead(loc, scale), ["observation"], ["loc", "scale", "action"])
    observation = data.draw(hnp.arrays(np.float32, (*batch, OBS_DIM),
                                       elements=st.floats(-10, 10, width=32)))
    td = actor(TensorDict({"observation": torch.from_numpy(observation)}, batch))
    if bias == "partial":  # between two candidate margins: some candidates safe, some not
        flat = td.reshape(td.batch_size.numel())
        if flat.batch_size[0] == 0:
            bias = 0.0
        else:
            margins = estimator.unsafe_logit_for_candidates(
                flat["observation"], grid.candidate_actions(flat)).detach().flatten().unique()
            k = data.draw(st.integers(0, max(0, margins.numel() - 2)))
            bias = -float(margins[k:k + 2].mean())
    estimator.set_calibration_bias(bias)
    policy = TensorDictSequential(actor, CPFFilter(grid, estimator, fast=fast,
                                                   draws_per_round=(4, 8)))
    with torch.no_grad(), set_exploration_type(mode):
        out = policy(td.clone())
        actions, safe, log_mass, tie = all_candidate_decisions(grid, estimator, td)
    rows = math.prod(batch)
    infeasible = out["cpf", "infeasible"].reshape(rows)
    index = out["cpf", "candidate_index"].reshape(rows)
    action = out["action"].reshape(rows, 2)
    assert out["action"].shape == (*batch, 2) and out["cpf", "infeasible"].shape == (*batch, 1)
    exact = ~tie.any(-1)  # rows with a candidate at d + b = 0 up to rounding: checked below
    assert torch.equal(infeasible[exact], ~safe.any(-1)[exact])
    for row in range(rows):
        if not exact[row]:  # decided within rounding: a safe or tied candidate, or none
            assert infeasible[row] or bool(safe[row, index[row]] | tie[row, index[row]])
            continue
        if infeasible[row]:
            assert index[row] == -1
            assert torch.equal(action[row], td["action"].reshape(rows, 2)[row])
            continue
        assert bool(safe[row, index[row]]), "the filter picked a predicted-unsafe candidate"
        assert torch.equal(action[row], actions[row, index[row]])
        if mode == ExplorationType.DETERMINISTIC:  # highest mass among safe, lowest index
            best = log_mass[row].masked_fill(~safe[row], -math.inf).argmax()
            assert index[row] == best


def test_filter_never_accepts_a_nan_margin():
    """A network that overflows to NaN on some input (inf - inf) must not call it safe."""
    estimator = SafetyMarginEstimator(OBS_DIM, 2, [2], hidden_sizes=[2, 2], margins=0.0)
    net = estimator.module
    with torch.no_grad():
        for parameter in estimator.parameters():
            parameter.zero_()
        net.first_layer.weights[0][:, 0] = 1e30  # both hidden units = 1e30 * s_0
        net.trunk[1].weight.copy_(torch.eye(2))
        net.trunk[3].weight.copy_(torch.tensor([[1.0, -1.0]]))  # head = unit 0 - unit 1
    observation = torch.tensor([[1e10, 0.0, 0.0], [1.0, 0.0, 0.0]])  # row 0: inf - inf = NaN
    with torch.no_grad():
        logit = estimator.unsafe_logit_for_candidates(observation, torch.zeros(2, 1, 2))
    assert math.isnan(logit[0, 0]) and logit[1, 0] == 0.0
    td = TensorDict({"observation": observation, "action": torch.zeros(2, 2)}, [2])
    assert estimator(td)["predicted_unsafe"].flatten().tolist() == [True, False]
    actor = TensorDictModule(GaussianHead(0.0, 0.5), ["observation"], ["loc", "scale", "action"])
    policy = TensorDictSequential(actor, CPFFilter(GaussianGridCandidates(2, step=0.5), estimator))
    out = policy(TensorDict({"observation": observation}, [2]))
    assert out["cpf", "infeasible"].flatten().tolist() == [True, False]


@pytest.mark.parametrize("inputs, error, match", [
    ({"observation": torch.tensor([[0.0, math.nan, 0.0]])}, ValueError,
     "observation contains non-finite values \\(nan"),
    ({"observation": torch.tensor([[0.0, math.inf, 0.0]])}, ValueError,
     "observation contains non-finite values \\(inf"),
    ({"observation": torch.zeros(1, OBS_DIM + 1)}, ValueError, "must have last dimension 3"),
    ({"observation": torch.zeros(1, OBS_DIM, dtype=torch.float64)}, TypeError,
     "observation has dtype torch.float64, the estimator's parameters are torch.float32"),
    ({"observation": torch.zeros(1, OBS_DIM, dtype=torch.long)}, TypeError,
     "observation has dtype torch.int64"),
])
def test_filter_names_bad_observations(inputs, error, match):
    actor = TensorDictModule(GaussianHead(0.0, 0.5, follow=False), ["observation"],
                             ["loc", "scale", "action"])
    policy = TensorDictSequential(
        actor, CPFFilter(GaussianGridCandidates(2, step=0.5), random_estimator(0)))
    with pytest.raises(error, match=match):
        policy(TensorDict(inputs, [1]))


def test_filter_names_missing_entries_and_a_wrong_action_width():
    grid, estimator = GaussianGridCandidates(2, step=0.5), random_estimator(0)
    loc, scale = torch.zeros(2, 2), torch.ones(2, 2)
    with pytest.raises(KeyError, match="CPFFilter reads 'observation'"):
        CPFFilter(grid, estimator)(TensorDict({"loc": loc, "scale": scale}, [2]))
    with pytest.raises(KeyError, match="reads 'loc'"):
        CPFFilter(grid, estimator)(TensorDict({"observation": torch.zeros(2, 3)}, [2]))
    td = TensorDict({"observation": torch.zeros(2, 3), "loc": loc, "scale": scale,
                     "action": torch.zeros(2, 3)}, [2])
    with pytest.raises(ValueError, match=r"'action' has shape \(2, 3\).*action width 2"):
        CPFFilter(grid, estimator)(td)
    with pytest.raises(TypeError, match="ProductCandidateGrid"):
        CPFFilter(object(), estimator)
    with pytest.raises(TypeError, match="predicted_unsafe_for_candidates"):
        CPFFilter(grid, nn.Linear(2, 2))
    with pytest.raises(ValueError, match=r"draws_per_round must be .* got \(0,\)"):
        CPFFilter(grid, estimator, draws_per_round=(0,))
    with pytest.raises(ValueError, match="calibration bias must be a single non-NaN number"):
        estimator.set_calibration_bias(math.nan)
