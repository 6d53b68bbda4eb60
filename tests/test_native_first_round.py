"""The filter's native first round (torchrl_cpf/modules/native_first_round.py, issue 6).

Checked against the full-grid filter (eq. 3 computed on every candidate): the RANDOM law by a
chi-square test on a fixed seed, DETERMINISTIC decisions exactly, the statistics against their
definitions, and every input the kernel declines against the eager path's error.
"""
from __future__ import annotations

import copy
import shutil
import pickle

import numpy as np
import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

import torchrl_cpf.modules.native_first_round as native_module
from torchrl_cpf.modules.cpf_filter import CPFFilter
from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
from torchrl_cpf.modules.native_first_round import GaussianFirstRound, native_library
from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator

from conftest import on_threads

pytestmark = pytest.mark.usefixtures("one_thread")

OBS_DIM = 6
RANDOM, DETERMINISTIC = ExplorationType.RANDOM, ExplorationType.DETERMINISTIC
needs_kernel = pytest.mark.skipif(native_library() is None, reason="no C compiler here")


def estimator(seed: int = 0, **kwargs) -> SafetyMarginEstimator:
    torch.manual_seed(seed)
    options = dict(margins=0.5, hidden_sizes=(32, 32), residual=True, heads="max",
                   max_change=0.3)
    options.update(kwargs)
    return SafetyMarginEstimator(OBS_DIM, 2, safety_indices=[2, 3, 4], **options)


def grid() -> GaussianGridCandidates:
    return GaussianGridCandidates(2, half_width=1.0, step=0.1)  # 21 x 21 = 441


def states(n: int, seed: int, scale: tuple[float, float] | None = None) -> TensorDict:
    generator = torch.Generator().manual_seed(seed)
    loc = torch.randn(n, 2, generator=generator) * 0.5
    scales = (torch.tensor(scale).expand(n, 2).clone() if scale is not None
              else 0.2 + torch.rand(n, 2, generator=generator) * 0.5)
    return TensorDict({"observation": torch.rand(n, OBS_DIM, generator=generator), "loc": loc,
                       "scale": scales, "action": torch.tanh(loc)}, [n])


def full_grid_law(est, g, td) -> tuple[np.ndarray, np.ndarray]:
    """(q, safe) of one state: eq. (3) on every candidate."""
    with torch.no_grad():
        d = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))
        safe = (d + est.calibration_bias <= 0)[0].numpy()
        mass = torch.softmax(g.candidate_log_mass(td), -1)[0].double().numpy()
    q = np.where(safe, mass, 0.0)
    return q / q.sum(), safe


def bias_for_safe_mass(est, g, td, fraction: float) -> float:
    """The bias whose predicted-safe set holds ``fraction`` of the state's grid mass."""
    with torch.no_grad():
        d = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))[0]
        mass = torch.softmax(g.candidate_log_mass(td), -1)[0]
    order = torch.argsort(d)
    m = int((mass[order].cumsum(0) < fraction).sum())
    return float(-(d[order[m]] + d[order[m + 1]]) / 2)


def count_native(filt: CPFFilter) -> list[bool]:
    """Record, per call, whether the native first round alone decided it (no row went on to
    the sweep of the whole grid or to the eager path)."""
    decided: list[bool] = []
    original = filt._native_decision

    def spy(tensordict, random):  # noqa: ANN001, ANN202
        result = original(tensordict, random)
        swept = result is True and bool(tensordict.get(("cpf", "grid_evaluated")).any())
        decided.append(result is True and not swept)
        return result

    filt._native_decision = spy
    return decided


@pytest.fixture(params=["sweep", "eager"])
def after_round(request, monkeypatch):
    """Where the rows that the first round leaves go: the kernel's sweep of the whole grid in
    the same call (the default), or, where there is no sweep, the eager path continuing from
    the round."""
    if request.param == "eager":
        monkeypatch.setattr(native_module, "SWEEP_MAX_CANDIDATES", 0)
    return request.param


def deterministic_as_full_grid(est, g, td):  # noqa: ANN001, ANN201
    """A check, to call after each change of ``est``: a native filter's DETERMINISTIC decisions
    of ``td`` are the full grid's (the filter is ``check.native``)."""
    native, full = CPFFilter(g, est), CPFFilter(g, est, fast=False)

    def check() -> None:
        with set_exploration_type(DETERMINISTIC):
            a, b = native(td.clone()), full(td.clone())
        assert torch.equal(a["cpf", "candidate_index"], b["cpf", "candidate_index"])

    check.native = native
    return check


def assert_decides_as_full_grid(est, g, td, native=None, label=None) -> None:  # noqa: ANN001
    """In both modes the native filter (``native``, else a new one) flags the full grid's
    infeasible rows, and under DETERMINISTIC picks its candidates."""
    native = CPFFilter(g, est) if native is None else native
    for mode in (RANDOM, DETERMINISTIC):
        with set_exploration_type(mode):
            a = native(td.clone())
            b = CPFFilter(g, est, fast=False)(td.clone())
        assert torch.equal(a["cpf", "infeasible"], b["cpf", "infeasible"]), (mode, label)
        if mode == DETERMINISTIC:
            assert torch.equal(a["cpf", "candidate_index"], b["cpf", "candidate_index"])


def chi_square_pvalue(counts: np.ndarray, probs: np.ndarray) -> float:
    expected = probs * counts.sum()
    keep = expected >= 5
    f_obs = np.append(counts[keep], counts[~keep].sum()).astype(float)
    f_exp = np.append(expected[keep], expected[~keep].sum())
    if f_exp[-1] < 5:  # pool too small: fold it into the smallest kept cell
        f_obs[np.argmin(f_exp[:-1])] += f_obs[-1]
        f_exp[np.argmin(f_exp[:-1])] += f_exp[-1]
        f_obs, f_exp = f_obs[:-1], f_exp[:-1]
    return float(stats.chisquare(f_obs, f_exp).pvalue)


@needs_kernel
@pytest.mark.parametrize("safe_fraction", [0.9, 0.3])
def test_random_decisions_follow_the_full_grid_law(safe_fraction, after_round):
    """One state decided 3000 times: the candidate counts fit eq. (3)'s renormalised law, in a
    state the native round decides almost always (0.9 of the mass safe) and in one where the
    eager path often takes over (0.3)."""
    est, g = estimator(), grid()
    td = states(1, seed=1)
    est.set_calibration_bias(bias_for_safe_mass(est, g, td, safe_fraction))
    q, _ = full_grid_law(est, g, td)
    filt = CPFFilter(g, est)
    decided = count_native(filt)
    torch.manual_seed(0)
    picks = []
    with set_exploration_type(RANDOM):
        for _ in range(3000):
            out = filt(td.clone())
            picks.append(int(out["cpf", "candidate_index"]))
    counts = np.bincount(picks, minlength=q.size)
    assert counts[q == 0].sum() == 0  # never an unsafe candidate
    assert chi_square_pvalue(counts, q) > 1e-3
    share = np.mean(decided)
    assert share > (0.95 if safe_fraction == 0.9 else 0.3), share  # the kernel did decide
    assert share < 1.0 or safe_fraction == 0.9


@needs_kernel
def test_a_mixed_batch_continues_from_the_native_round(after_round):
    """Row 0 almost always decided by the native round, row 1 rarely (0.01 of its mass safe),
    row 2 infeasible: the eager path continues from the native draws for the batch, and each
    row's counts fit its own eq. (3) law; the infeasible row is flagged as the full grid does."""
    est, g = estimator(), grid()
    td = states(3, seed=23)[torch.tensor([0, 2, 1])]
    est.set_calibration_bias(bias_for_safe_mass(est, g, td[:1], 0.9))
    laws = [full_grid_law(est, g, td[i : i + 1]) for i in range(2)]
    mass = torch.softmax(g.candidate_log_mass(td), -1).double().numpy()
    with torch.no_grad():
        d = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))
    safe_mass = (mass * (d + est.calibration_bias <= 0).numpy()).sum(-1)
    assert safe_mass[0] > 0.89 and 0 < safe_mass[1] < 0.02 and safe_mass[2] == 0
    filt = CPFFilter(g, est)
    torch.manual_seed(0)
    picks = [[], [], []]
    with set_exploration_type(RANDOM):
        for _ in range(1200):
            out = filt(td.clone())
            for i in range(3):
                picks[i].append(int(out["cpf", "candidate_index"][i]))
            assert bool(out["cpf", "infeasible"][2]) and not out["cpf", "infeasible"][:2].any()
    for i in range(2):
        counts = np.bincount(picks[i], minlength=laws[i][0].size)
        assert chi_square_pvalue(counts, laws[i][0]) > 1e-3, i


@needs_kernel
@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC])
def test_accept_rate_samples_in_the_native_round(mode):
    """With ``accept_rate_samples`` the kernel also evaluates the uniform grid draws: the mean
    estimate is the exact accept rate of the full grid, and each row is charged them once."""
    est, g = estimator(), grid()
    td = states(1, seed=1)
    est.set_calibration_bias(bias_for_safe_mass(est, g, td, 0.9))
    with set_exploration_type(mode):
        exact = float(CPFFilter(g, est, fast=False)(td.clone())["cpf", "accept_rate"])
        filt = CPFFilter(g, est, accept_rate_samples=16)
        decided = count_native(filt)
        torch.manual_seed(0)
        outs = [filt(td.clone()) for _ in range(1500)]
    native = torch.tensor(decided)
    rates = torch.cat([o["cpf", "accept_rate"] for o in outs]).flatten().double()
    evaluated = torch.cat([o["cpf", "num_evaluated"] for o in outs]).flatten()
    assert native.float().mean() > 0.9
    assert abs(rates.mean().item() - exact) < 4 * (exact * (1 - exact) / (16 * 1500)) ** 0.5
    round_sizes = set((evaluated[native] - 16).tolist())  # without the 16 uniform draws
    # RANDOM: its 16 draws; DETERMINISTIC: the centre, else the highest masses 16 at a time
    assert round_sizes == {16} if mode == RANDOM else round_sizes <= {1, 16, 32, 48, 64}


@needs_kernel
def test_random_statistics_are_the_first_rounds():
    """The outputs of a natively decided batch: the chosen candidate's action, the safe share
    of the 16 draws, that times 1 - alpha, alpha of the grid, 16 evaluations, no grid."""
    est, g = estimator(), grid()
    td = states(32, seed=2)
    est.set_calibration_bias(-10.0)  # every candidate safe: the kernel decides every row
    filt = CPFFilter(g, est)
    decided = count_native(filt)
    with set_exploration_type(RANDOM):
        out = filt(td.clone())
    assert decided == [True]
    index = out["cpf", "candidate_index"]
    torch.testing.assert_close(out["action"], g.candidate_actions(td, index)[:, 0])
    torch.testing.assert_close(out["cpf", "accepted_mass_fraction"], torch.ones(32, 1))
    alpha = g.grid_outside_mass(td).float()
    torch.testing.assert_close(out["cpf", "grid_outside_mass"], alpha, rtol=1e-5, atol=1e-9)
    torch.testing.assert_close(out["cpf", "safe_mass"], 1 - alpha)
    assert (out["cpf", "num_evaluated"] == 16).all()
    assert not out["cpf", "grid_evaluated"].any() and not out["cpf", "infeasible"].any()
    assert torch.isnan(out["cpf", "accept_rate"]).all()
    # a fraction strictly between 0 and 1: the share of the draws
    est.set_calibration_bias(bias_for_safe_mass(est, g, td[:1], 0.6))
    with set_exploration_type(RANDOM):
        torch.manual_seed(1)
        shares = torch.cat([filt(td[:1].clone())["cpf", "accepted_mass_fraction"]
                            for _ in range(200)])
    assert set((shares * 16).round().flatten().tolist()) <= set(range(1, 17))
    assert 0.3 < float(shares.mean()) < 0.95


@needs_kernel
@pytest.mark.parametrize("options", [
    {},  # residual, bounded change
    {"max_change": None},  # unbounded change
    {"residual": False, "heads": "bins", "max_change": None},
])
def test_deterministic_decisions_are_the_full_grids(options, after_round):
    """Every state and bias: the native decision (or the eager one it hands over to) is the
    full grid's highest-mass safe candidate, ties to the lowest index; the equal-scale states
    have exactly tied mirror masses."""
    est, g = estimator(**options), grid()
    native, full = CPFFilter(g, est), CPFFilter(g, est, fast=False)
    decided = count_native(native)
    for seed, scale in ((3, None), (4, (0.3, 0.3))):
        td = states(40, seed=seed, scale=scale)
        with torch.no_grad():
            d = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))
        for quantile in (0.05, 0.5, 0.95):
            est.set_calibration_bias(-float(d.quantile(quantile)))
            for rows in (slice(0, 1), slice(1, 2), slice(2, 40)):
                with set_exploration_type(DETERMINISTIC):
                    a, b = native(td[rows].clone()), full(td[rows].clone())
                assert torch.equal(a["cpf", "candidate_index"], b["cpf", "candidate_index"])
                assert torch.equal(a["action"], b["action"])
                assert torch.equal(a["cpf", "infeasible"], b["cpf", "infeasible"])
    assert any(decided) and not all(decided)


@needs_kernel
def test_deterministic_ties_go_to_the_lowest_index(after_round):
    """Equal scales on both axes: candidates (i, j) and (j, i), and mirror images, have exactly
    equal masses. Rows whose best safe mass is tied, decided alone by the kernel, take the
    lowest index as the full grid does (a row whose best safe candidate lies beyond the
    first 64 masses goes to the eager path)."""
    est, g = estimator(), grid()
    native, full = CPFFilter(g, est), CPFFilter(g, est, fast=False)
    decided = count_native(native)
    td = states(200, seed=12, scale=(0.15, 0.15))
    lm = g.candidate_log_mass(td)
    with torch.no_grad():
        d = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))
    for quantile in (0.5, 0.7, 0.8, 0.9):
        est.set_calibration_bias(-float(d.quantile(quantile)))
        safe_lm = lm.masked_fill(~(d + est.calibration_bias <= 0), float("-inf"))
        tied = ((safe_lm == safe_lm.max(-1, keepdim=True).values).sum(-1) > 1).nonzero()[:, 0]
        for row in tied.tolist():
            with set_exploration_type(DETERMINISTIC):
                a, b = native(td[row : row + 1].clone()), full(td[row : row + 1].clone())
            assert torch.equal(a["cpf", "candidate_index"], b["cpf", "candidate_index"]), row
    assert sum(decided) >= 6, (len(decided), sum(decided))  # tied rows the kernel decided


@needs_kernel
def test_deterministic_counts_the_candidates_it_evaluated():
    est, g = estimator(), grid()
    td = states(8, seed=5)
    est.set_calibration_bias(-10.0)  # the centre cell, the heaviest, is safe: one evaluation
    with set_exploration_type(DETERMINISTIC):
        out = CPFFilter(g, est)(td.clone())
        assert (out["cpf", "num_evaluated"] == 1).all()
        assert (out["cpf", "candidate_index"] == 220).all()  # the centre of the 21 x 21 grid
        even = GaussianGridCandidates(2, half_width=1.0, step=2.0 / 19)  # 20 x 20: no centre
        out = CPFFilter(even, est)(td.clone())
    assert (out["cpf", "num_evaluated"] == 16).all()  # the 16 heaviest, one block
    wide = states(4, seed=5, scale=(200.0, 200.0))  # 2,000 grid steps: masses, not the centre
    with set_exploration_type(DETERMINISTIC):
        a, b = CPFFilter(g, est)(wide.clone()), CPFFilter(g, est, fast=False)(wide.clone())
    assert (a["cpf", "num_evaluated"] == 16).all()
    assert torch.equal(a["cpf", "candidate_index"], b["cpf", "candidate_index"])
    assert torch.isnan(out["cpf", "accepted_mass_fraction"]).all()
    assert torch.isnan(out["cpf", "safe_mass"]).all()


@needs_kernel
@pytest.mark.parametrize("batch", [(), (2, 3)])
def test_batch_shapes_match_the_eager_path(batch):
    est, g = estimator(), grid()
    est.set_calibration_bias(-10.0)
    td = states(6, seed=6).reshape(batch) if batch else states(1, seed=6)[0]
    with set_exploration_type(DETERMINISTIC):
        a = CPFFilter(g, est)(td.clone())
        b = CPFFilter(g, est, native=False)(td.clone())
    for key in b.keys(True, True):
        assert a[key].shape == b[key].shape and a[key].dtype == b[key].dtype, key
    assert torch.equal(a["cpf", "candidate_index"], b["cpf", "candidate_index"])


@needs_kernel
def test_the_kernel_follows_every_change_of_the_estimator():
    """In-place changes are read through the same pointers, replaced tensors rebuild the
    kernel's view: after each change the decisions are the full grid's."""
    est, g = estimator(), grid()
    same = deterministic_as_full_grid(est, g, states(30, seed=7))

    est.set_calibration_bias(0.05)
    same()
    est.load_state_dict(estimator(seed=1).state_dict())  # copied in place
    same()
    est.set_calibration_bias(-0.02)  # the buffer, in place
    same()
    trunk_linear = est.module.trunk[1]
    trunk_linear.weight = nn.Parameter(torch.randn_like(trunk_linear.weight))  # replaced
    same()
    est.set_max_change(0.05)
    same()
    with torch.no_grad():
        est.module.observation_scale.mul_(2.0)
    same()


@needs_kernel
@pytest.mark.parametrize("bad", ["nan_observation", "zero_scale", "inf_loc", "obs_width",
                                 "action_width", "loc_width"])
def test_inputs_the_kernel_declines_raise_the_eager_error(bad):
    est, g = estimator(validate_inputs=True), grid()
    est.set_calibration_bias(-10.0)
    td = states(4, seed=8)
    if bad == "nan_observation":
        td["observation"][1, 0] = float("nan")
    elif bad == "zero_scale":
        td["scale"][2, 1] = 0.0
    elif bad == "inf_loc":
        td["loc"][0, 0] = float("inf")
    elif bad == "obs_width":
        td["observation"] = torch.rand(4, OBS_DIM + 1)
    elif bad == "action_width":
        td["action"] = torch.rand(4, 3)
    else:
        td["loc"] = torch.rand(4, 3)
    errors = []
    for native in (True, False):
        with set_exploration_type(RANDOM), pytest.raises((ValueError, KeyError)) as info:
            CPFFilter(g, est, native=native)(td.clone())
        errors.append((info.type, str(info.value)))
    assert errors[0] == errors[1]


@needs_kernel
@pytest.mark.parametrize("options", [
    {"activation_class": nn.Tanh}, {"output_mode": "logsumexp"},
])
def test_other_estimators_take_the_eager_path(options):
    """The kernel computes a ReLU trunk with a max over the heads only: anything else is the
    eager filter, random stream included."""
    est, g = estimator(**options), grid()
    est.set_calibration_bias(-10.0)
    assert not GaussianFirstRound(g, est).supported
    td = states(5, seed=9)
    with set_exploration_type(RANDOM):
        torch.manual_seed(2)
        a = CPFFilter(g, est)(td.clone())
        torch.manual_seed(2)
        b = CPFFilter(g, est, native=False)(td.clone())
    assert torch.equal(a["cpf", "candidate_index"], b["cpf", "candidate_index"])
    double = estimator().double()
    assert GaussianFirstRound(g, double)._estimator_struct() is None  # float64: declined


@needs_kernel
def test_a_filter_copies_and_pickles_after_a_native_decision():
    est, g = estimator(), grid()
    est.set_calibration_bias(-10.0)
    filt = CPFFilter(g, est)
    td = states(3, seed=10)
    with set_exploration_type(DETERMINISTIC):
        expected = filt(td.clone())["cpf", "candidate_index"]
        for other in (copy.deepcopy(filt), pickle.loads(pickle.dumps(filt))):
            assert torch.equal(other(td.clone())["cpf", "candidate_index"], expected)


def test_native_must_be_a_bool():
    with pytest.raises(TypeError, match="native must be a bool"):
        CPFFilter(grid(), estimator(), native="yes")


def test_without_a_compiler_the_filter_warns_once_and_stays_eager(monkeypatch, tmp_path):
    monkeypatch.setattr(native_module, "_LIBRARY", False)
    monkeypatch.setenv("TORCHRL_CPF_NATIVE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    with pytest.warns(UserWarning, match="native filter kernel is unavailable"):
        assert native_library() is None
    assert native_library() is None  # decided once
    est, g = estimator(), grid()
    assert not GaussianFirstRound(g, est).supported
    monkeypatch.setattr(native_module, "_LIBRARY", False)
    monkeypatch.setenv("TORCHRL_CPF_NATIVE", "0")
    assert native_library() is None  # switched off


@needs_kernel
def test_structural_changes_of_the_estimator_are_seen():
    """A layer replaced, another activation or reduction set after the first decision: the
    kernel checks the estimator's layout at every call (declining what it cannot compute), so
    the decisions stay the full grid's (found by the session-25 review)."""
    est, g = estimator(), grid()
    same = deterministic_as_full_grid(est, g, states(30, seed=13))
    native = same.native

    est.set_calibration_bias(0.0)
    same()
    est.module.trunk[-1] = nn.Linear(32, est.num_heads)  # a new output layer
    same()
    est.output_mode = "logsumexp"
    same()
    assert not native._native_kernel().estimator_supported
    est.output_mode = "max"
    est.module.trunk[0] = nn.Tanh()
    same()
    assert not native._native_kernel().estimator_supported


@needs_kernel
def test_a_non_residual_estimator_ignores_a_loaded_change_bound():
    """A bound on the change loaded from a residual checkpoint does not apply without the
    residual, in the kernel as in the eager estimator."""
    plain = estimator(residual=False, heads="bins", max_change=None)
    bounded = estimator(residual=True, heads="bins", max_change=0.01)
    plain.load_state_dict(bounded.state_dict())
    assert plain._max_change_value == pytest.approx(0.01)
    plain.set_calibration_bias(0.0)
    kernel = GaussianFirstRound(grid(), plain)
    s, a = torch.rand(20, OBS_DIM), torch.rand(20, 50, 2) * 2 - 1
    with torch.no_grad():
        d = plain.unsafe_logit_for_candidates(s, a).flatten().sort().values
    plain.set_calibration_bias(-float(d[499] + d[500]) / 2)  # between two margins
    assert torch.equal(kernel.predicted_safe(s, a), ~plain.predicted_unsafe_for_candidates(s, a))


@needs_kernel
def test_float32_grid_offsets_and_default_dtype():
    """A grid cast to float32 is declined (its offsets are read as float64); under a float64
    default dtype the native outputs keep the eager dtypes."""
    est = estimator()
    assert not GaussianFirstRound(grid().float(), est).supported
    est.set_calibration_bias(-10.0)
    td = states(4, seed=14)
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        with set_exploration_type(RANDOM):
            a = CPFFilter(grid(), est)(td.clone())
            b = CPFFilter(grid(), est, native=False)(td.clone())
    finally:
        torch.set_default_dtype(default)
    for key in b.keys(True, True):
        assert a[key].dtype == b[key].dtype, key


def test_no_home_directory_warns_instead_of_failing(monkeypatch, tmp_path):
    def no_home():
        raise RuntimeError("Could not determine home directory.")

    monkeypatch.setattr(native_module, "_LIBRARY", False)
    monkeypatch.delenv("TORCHRL_CPF_NATIVE_DIR", raising=False)
    monkeypatch.setattr(native_module.Path, "home", staticmethod(no_home))
    with pytest.warns(UserWarning, match="home directory"):
        assert native_library() is None
    monkeypatch.setattr(native_module, "_LIBRARY", False)
    monkeypatch.setenv("TORCHRL_CPF_NATIVE_DIR", str(tmp_path))  # no home needed then
    if shutil.which("cc") or shutil.which("gcc"):
        assert native_library() is not None


@needs_kernel
def test_replaced_weight_lists_and_reused_slots_are_seen():
    """The first layer's weight list replaced, and a trunk slot replaced twice (whose new
    module could take the old one's id): the kernel's view follows (found by a review)."""
    est = estimator()
    kernel = GaussianFirstRound(grid(), est)
    s, a = torch.rand(10, OBS_DIM), torch.rand(10, 30, 2) * 2 - 1

    def same() -> None:
        with torch.no_grad():
            d = est.unsafe_logit_for_candidates(s, a).flatten().sort().values
        est.set_calibration_bias(-float(d[149] + d[150]) / 2)  # between two margins
        assert torch.equal(kernel.predicted_safe(s, a),
                           ~est.predicted_unsafe_for_candidates(s, a))

    same()
    first = est.module.first_layer
    first.weights = nn.ParameterList([nn.Parameter(torch.randn_like(w)) for w in first.weights])
    same()
    for _ in range(5):
        est.module.trunk[1] = nn.Identity()
        est.module.trunk[1] = nn.Linear(32, 32)
        same()


def margin_gap_bias(d: torch.Tensor, quantile: float) -> float:
    """A bias between two of the margins ``d`` near ``quantile`` that lie at least 1e-4 apart,
    so that no candidate's ``d + b`` is within float32 rounding of 0 (the kernel's sums run in
    another order than PyTorch's)."""
    values = d.flatten().double().sort().values
    start = int(quantile * (values.numel() - 1))
    for at in list(range(start, values.numel() - 1)) + list(range(start - 1, -1, -1)):
        if values[at + 1] - values[at] > 1e-4:
            return -float(values[at] + values[at + 1]) / 2
    raise AssertionError("no gap between the margins")


def estimator_for(action_dim: int, **kwargs) -> SafetyMarginEstimator:
    torch.manual_seed(action_dim)
    options = dict(margins=0.5, hidden_sizes=(32, 32), residual=True, heads="max",
                   max_change=0.3)
    options.update(kwargs)
    return SafetyMarginEstimator(OBS_DIM, action_dim, safety_indices=[2, 3, 4], **options)


def states_for(n: int, action_dim: int, seed: int) -> TensorDict:
    generator = torch.Generator().manual_seed(seed)
    loc = torch.randn(n, action_dim, generator=generator) * 0.5
    scale = 0.2 + torch.rand(n, action_dim, generator=generator) * 0.5
    return TensorDict({"observation": torch.rand(n, OBS_DIM, generator=generator), "loc": loc,
                       "scale": scale, "action": torch.tanh(loc)}, [n])


@needs_kernel
@pytest.mark.parametrize("action_dim, options", [
    (2, {}),  # residual, bounded change, two trunk layers: the heads in float64
    (2, {"max_change": None}),
    (2, {"residual": False, "heads": "bins", "max_change": None}),  # three heads
    (2, {"hidden_sizes": (32,)}),  # one trunk layer: the sweep's layer is the heads
    (2, {"hidden_sizes": (16, 24, 8)}),  # three: float32 layers after the sweep's
    (1, {}),  # a single line
    (3, {}),  # lines over two fixed axes
])
def test_the_sweep_computes_the_estimator_on_every_candidate(action_dim, options):
    """The sweep along the grid's last axis (units switching between points, the second layer
    affine in between) gives every candidate's ``d`` to float32 accuracy and the eager safe
    set, for every trunk depth, head reduction and number of axes."""
    est = estimator_for(action_dim, **options)
    g = GaussianGridCandidates(action_dim, half_width=1.0, step=0.25 if action_dim == 3 else 0.1)
    td = states_for(5, action_dim, seed=15)
    kernel = GaussianFirstRound(g, est)
    with torch.no_grad():
        eager = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))
    for quantile in (0.1, 0.5, 0.9):
        est.set_calibration_bias(margin_gap_bias(eager, quantile))
        safe, d = kernel.grid_predicted_safe(td["observation"], td["loc"], logit=True)
        torch.testing.assert_close(d, eager, atol=2e-6, rtol=2e-6)
        assert torch.equal(safe, eager + est.calibration_bias <= 0)
        # without d: each head's threshold instead of every candidate's tanh
        assert torch.equal(kernel.grid_predicted_safe(td["observation"], td["loc"]), safe)
        assert 0 < int(safe.sum()) < safe.numel()


@needs_kernel
@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC])
def test_swept_rows_report_the_full_grids_statistics(mode):
    """Rows the first round leaves are decided over the whole grid: their accept rate, safe
    mass, accepted fraction, infeasibility and grid flag are the full grid's, and infeasible
    rows keep the actor's action as there."""
    est, g = estimator(), grid()
    td = states(40, seed=16)
    with torch.no_grad():
        d = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))
    est.set_calibration_bias(margin_gap_bias(d, 0.1))  # 10% of the candidates safe
    with set_exploration_type(mode):
        a = CPFFilter(g, est, accept_rate_samples=8)(td.clone())
        b = CPFFilter(g, est, fast=False)(td.clone())
    swept = a["cpf", "grid_evaluated"].squeeze(-1)
    infeasible = b["cpf", "infeasible"].squeeze(-1)
    assert 5 <= int(swept.sum()) < 40 and 0 < int(infeasible.sum()) < int(swept.sum())
    assert torch.equal(a["cpf", "infeasible"], b["cpf", "infeasible"])
    for key in ("accept_rate", "safe_mass", "accepted_mass_fraction"):
        torch.testing.assert_close(a["cpf", key][swept], b["cpf", key][swept], rtol=1e-5,
                                   atol=1e-30)
    torch.testing.assert_close(a["action"][infeasible], td["action"][infeasible])
    assert (a["cpf", "candidate_index"][infeasible] == -1).all()
    assert (a["cpf", "num_evaluated"][swept] >= g.num_candidates).all()
    if mode == DETERMINISTIC:
        assert torch.equal(a["cpf", "candidate_index"], b["cpf", "candidate_index"])


@needs_kernel
@pytest.mark.parametrize("where", ["action_weight", "second_weight", "second_bias", "head_weight",
                                   "head_bias"])
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_the_sweep_declines_non_finite_weights(where, value):
    """A non-finite weight or bias anywhere in the trunk: PyTorch's products spread it through
    inactive units and zero weights too (NaN * 0, ReLU(NaN)), which the sweep skips, so it
    declines and the eager path decides, as the full grid (found by the session-26 review:
    the heads' weights and the second layer's bias were not checked)."""
    est, g = estimator(), grid()
    td = states(3, seed=17)
    with torch.no_grad():
        d = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))
    est.set_calibration_bias(margin_gap_bias(d, 0.5))
    parameter = {"action_weight": est.module.first_layer.weights[1],
                 "second_weight": est.module.trunk[1].weight,
                 "second_bias": est.module.trunk[1].bias,
                 "head_weight": est.module.trunk[3].weight,
                 "head_bias": est.module.trunk[3].bias}[where]
    with torch.no_grad():
        parameter.view(-1)[0] = value
    lm = g.axis_log_mass_of_scale(td["scale"])
    assert GaussianFirstRound(g, est).grid_decide(td["observation"], td["loc"], lm, True) is None
    assert_decides_as_full_grid(est, g, td)


@needs_kernel
def test_the_sweep_declines_values_beyond_float32_range():
    """Weights so large that PyTorch's float32 sums could overflow (to inf, or NaN from
    inf - inf) where the sweep's float64 stays finite: the sweep declines (found by the
    session-26 review)."""
    est, g = estimator(), grid()
    td = states(3, seed=18)
    first = est.module.first_layer
    with torch.no_grad():  # each layer x 3e13: the heads near 1e40, beyond float32
        for weight in (*first.weights, first.bias, est.module.trunk[1].weight,
                       est.module.trunk[3].weight):
            weight.mul_(3e13)
    lm = g.axis_log_mass_of_scale(td["scale"])
    assert GaussianFirstRound(g, est).grid_decide(td["observation"], td["loc"], lm, True) is None


@needs_kernel
def test_grids_above_the_sweep_limit_go_to_the_eager_path():
    """A grid of more than ``SWEEP_MAX_CANDIDATES`` candidates is not swept (memory and time
    per row grow with it; found by the session-26 review on a 101^4 grid): the rows the first
    round leaves are continued by the eager path, with the full grid's decisions."""
    est = estimator_for(3)
    g = GaussianGridCandidates(3, half_width=1.0, step=0.05)  # 41^3 = 68,921
    assert g.num_candidates > native_module.SWEEP_MAX_CANDIDATES
    td = states_for(2, 3, seed=19)
    est.set_calibration_bias(10.0)  # nothing safe: the first round decides no row
    with set_exploration_type(DETERMINISTIC):
        a = CPFFilter(g, est)(td.clone())
        b = CPFFilter(g, est, fast=False)(td.clone())
    assert a["cpf", "infeasible"].all() and b["cpf", "infeasible"].all()
    small = GaussianGridCandidates(3, half_width=1.0, step=0.25)  # 9^3: swept
    with set_exploration_type(DETERMINISTIC):
        assert CPFFilter(small, est)(td.clone())["cpf", "grid_evaluated"].all()


@needs_kernel
@pytest.mark.parametrize("scale", [0.004, 0.05, 0.4, 30.0])
def test_the_kernels_log_masses_draw_as_the_grids(scale):
    """RANDOM's sweep reads the cells' log masses from the kernel (log Phi from erfc, its
    asymptotic series beyond 37 standard deviations) instead of the grid's
    ``log_normal_cell_mass``: with the same uniforms it picks the same candidates and reports
    the same statistics, from scales that put nearly every cell hundreds of standard
    deviations out (where the safe cell nearest the centre takes nearly all the mass, so the
    series' last digits cannot show) to one that flattens the grid (a 0.1% error in log Phi
    there fails this test)."""
    est, g = estimator(), grid()
    td = states(30, seed=21, scale=(scale, scale * 0.7))
    with torch.no_grad():
        d = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))
    kernel = GaussianFirstRound(g, est)
    for quantile in (0.05, 0.5):
        est.set_calibration_bias(margin_gap_bias(d, quantile))
        inputs = kernel._grid_inputs(td["observation"], td["loc"], td["scale"])
        struct, keep, observation, current, table = inputs
        lm = g.axis_log_mass_of_scale(td["scale"])
        torch.manual_seed(3)
        grids = kernel._decide_rows(struct, observation, current, table, None, lm, None, True)
        torch.manual_seed(3)
        own = kernel._decide_rows(struct, observation, current, table, None, None,
                                  td["scale"].contiguous(), True)
        assert torch.equal(own[0], grids[0]) and torch.equal(own[1], grids[1])
        for mine, theirs in zip(own[2:], grids[2:]):
            torch.testing.assert_close(mine, theirs, rtol=1e-6, atol=0)
        assert bool((own[0] >= 0).any())  # some row feasible: the draws were compared


@needs_kernel
def test_the_kept_sweep_state_follows_every_in_place_write():
    """The kernel keeps its float64 copy of the weights across calls and compares the weights
    with it at every call: in-place writes of every kind (an optimiser step's, ``.data`` as
    TorchRL's target updates make, a numpy view's) are seen, and a NaN written in place makes
    it decline as a fresh kernel does (found by a review: a version counter missed ``.data``)."""
    est, g = estimator(), grid()
    td = states(6, seed=22)
    kernel = GaussianFirstRound(g, est)

    def check() -> None:
        with torch.no_grad():
            d = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))
        est.set_calibration_bias(margin_gap_bias(d, 0.5))
        safe = kernel.grid_predicted_safe(td["observation"], td["loc"])
        assert torch.equal(safe, d + est.calibration_bias <= 0)
        with set_exploration_type(DETERMINISTIC):  # the first round's root box and state part
            a = CPFFilter(g, est)(td.clone())
            b = CPFFilter(g, est, fast=False)(td.clone())
        assert torch.equal(a["cpf", "candidate_index"], b["cpf", "candidate_index"])

    check()
    linears = [layer for layer in est.module.trunk if isinstance(layer, torch.nn.Linear)]
    with torch.no_grad():
        linears[0].weight.mul_(-0.5)
    check()
    linears[0].weight.data.mul_(-1.5)  # no version counter moves
    est.module.first_layer.weights[1].data.add_(0.3)
    check()
    est.module.first_layer.weights[0].detach().numpy()[:, :3] *= 2.0
    linears[1].bias.data.sub_(0.05)
    check()
    linears[1].weight.data[0, 0] = float("nan")
    assert kernel.grid_predicted_safe(td["observation"], td["loc"]) is None


@needs_kernel
def test_a_nan_state_part_keeps_every_candidate_unsafe():
    """A NaN in the state's weights makes PyTorch's margins NaN for every candidate (all
    unsafe): the first round's root box must not drop the unit (found by a review)."""
    est, g = quiet_action_estimator(), grid()
    td = states(8, seed=27)
    est.set_calibration_bias(-10.0)  # every finite candidate safe
    with torch.no_grad():
        est.module.first_layer.weights[0][3, 1] = float("nan")
    for mode in (RANDOM, DETERMINISTIC):
        with set_exploration_type(mode):
            a = CPFFilter(g, est)(td.clone())
            b = CPFFilter(g, est, fast=False)(td.clone())
        assert bool(b["cpf", "infeasible"].all())
        assert torch.equal(a["cpf", "infeasible"], b["cpf", "infeasible"])


@needs_kernel
def test_concurrent_calls_share_no_scratch():
    """One thread at a time uses the cached state; the others set up their own for the call
    (the kernel runs without the GIL), so concurrent calls give the same safe sets. Each round
    starts four threads at once on a fresh kernel, so they race through its first call (where
    the cache is built and reset): a struct now holds the arrays it points into (a reset cache
    freed them under a running call, and the kernel then declined or read freed memory)."""
    import threading

    est, g = estimator(), grid()
    td = states(8, seed=23)
    with torch.no_grad():
        d = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))
    est.set_calibration_bias(margin_gap_bias(d, 0.5))
    expected = d + est.calibration_bias <= 0
    failures = []
    for _ in range(40):
        kernel = GaussianFirstRound(g, est)
        start = threading.Barrier(4)

        def work() -> None:
            start.wait()
            for _ in range(10):
                safe = kernel.grid_predicted_safe(td["observation"], td["loc"])
                if safe is None or not torch.equal(safe, expected):
                    failures.append(safe)

        threads = [threading.Thread(target=work) for _ in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    assert not failures


@needs_kernel
@pytest.mark.parametrize("scale", [0.004, 0.3])
def test_swept_statistics_with_far_tail_safe_sets(scale):
    """The sweep's safe weights come per line and per point, or, where the safe set lies more
    than 600 log units below a line's mode (tiny scales), per candidate: either way the
    statistics are the full grid's and DETERMINISTIC picks its candidate."""
    est, g = estimator(), grid()
    td = states(30, seed=24, scale=(scale, scale * 0.7))
    with torch.no_grad():
        d = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))
    est.set_calibration_bias(margin_gap_bias(d, 0.5))
    kernel = GaussianFirstRound(g, est)
    lm = g.axis_log_mass_of_scale(td["scale"])
    for mode in (RANDOM, DETERMINISTIC):
        with set_exploration_type(mode):
            full = CPFFilter(g, est, fast=False)(td.clone())
        decided = kernel.grid_decide(td["observation"], td["loc"], lm, mode == RANDOM)
        index, action, accept_rate, safe_mass, fraction = decided
        assert torch.equal(index < 0, full["cpf", "infeasible"].squeeze(-1))
        torch.testing.assert_close(accept_rate, full["cpf", "accept_rate"].squeeze(-1))
        torch.testing.assert_close(safe_mass, full["cpf", "safe_mass"].squeeze(-1),
                                   rtol=1e-5, atol=1e-30)
        torch.testing.assert_close(fraction, full["cpf", "accepted_mass_fraction"].squeeze(-1),
                                   rtol=1e-5, atol=1e-30)
        if mode == DETERMINISTIC:
            feasible = index >= 0
            assert torch.equal(index[feasible],
                               full["cpf", "candidate_index"].squeeze(-1)[feasible])


def quiet_action_estimator() -> SafetyMarginEstimator:
    """An estimator whose action weights are small, as a trained one's are beside its state
    weights: few first-layer units cross the grid, so the first round evaluates its candidates
    through the grid's root box (its reduced network) rather than the trunk."""
    est = estimator()
    with torch.no_grad():
        est.module.first_layer.weights[1].mul_(0.05)
    return est


def crossing_units(est, td) -> torch.Tensor:  # noqa: ANN001
    """Per state, the first-layer units whose pre-activation changes sign over the grid's
    action box (tanh(loc +- 1) on each axis)."""
    net = est.module
    with torch.no_grad():
        normalized = (td["observation"] - net.observation_loc) / net.observation_scale
        sp = normalized @ net.first_layer.weights[0].T + net.first_layer.bias
        lo, hi = torch.tanh(td["loc"] - 1.0), torch.tanh(td["loc"] + 1.0)
        w = net.first_layer.weights[1]
        centre = sp + ((lo + hi) / 2) @ w.T
        radius = ((hi - lo) / 2) @ w.abs().T
    return ((centre - radius < 0) & (centre + radius > 0)).sum(-1)


@needs_kernel
def test_the_root_boxs_first_round_decides_as_the_full_grid():
    """With a trained-like estimator the first round's candidates go through the root box:
    DETERMINISTIC picks the full grid's candidate and RANDOM's draws fit eq. (3)'s law."""
    est, g = quiet_action_estimator(), grid()
    td = states(40, seed=25)
    assert int(crossing_units(est, td).max()) <= 3  # the reduced network is small
    check = deterministic_as_full_grid(est, g, td)
    with torch.no_grad():
        d = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))
    for quantile in (0.1, 0.5, 0.9):
        est.set_calibration_bias(margin_gap_bias(d, quantile))
        check()
    one = states(1, seed=26)
    est.set_calibration_bias(bias_for_safe_mass(est, g, one, 0.8))
    q, _ = full_grid_law(est, g, one)
    filt = CPFFilter(g, est)
    decided = count_native(filt)
    torch.manual_seed(1)
    with set_exploration_type(RANDOM):
        picks = [int(filt(one.clone())["cpf", "candidate_index"]) for _ in range(2000)]
    counts = np.bincount(picks, minlength=q.size)
    assert counts[q == 0].sum() == 0
    assert chi_square_pvalue(counts, q) > 1e-3
    assert np.mean(decided) > 0.9  # the first round decided


@needs_kernel
def test_random_never_picks_a_candidate_of_zero_weight(monkeypatch):
    """The sweep's RANDOM pick where ``u`` times the total lands within rounding of the total
    (torch.rand's largest value) and the last lines' weights underflow: the fallback is the
    last safe candidate of positive weight, never one of zero probability (found by a review:
    it took a point's weight without its line's)."""
    est = estimator()
    est.set_calibration_bias(-1e6)  # every candidate predicted safe
    g = grid()
    points = g.points_per_axis
    kernel = GaussianFirstRound(g, est)
    rng = np.random.default_rng(0)
    observation = torch.rand(1, OBS_DIM)
    largest = torch.full((1,), 1.0 - 2.0 ** -53, dtype=torch.float64)
    monkeypatch.setattr(torch, "rand", lambda *args, **kwargs: largest.clone())
    for _ in range(300):
        alm = np.full((1, 2, points), -np.inf)
        alm[0, 0, 0], alm[0, 0, 1], alm[0, 0, 2] = 0.0, -rng.uniform(0.01, 3.0), -720.0
        alm[0, 1, :] = -rng.uniform(0, 3.0, points)
        alm[0, 1, 0], alm[0, 1, points - 1] = 0.0, -60.0  # line 2's last point: e^-780 = 0
        decided = kernel.grid_decide(observation, torch.zeros(1, 2), torch.from_numpy(alm),
                                     True)
        index = int(decided[0][0])
        log_mass = (alm[0, 0][:, None] + alm[0, 1][None, :]).reshape(-1)
        assert np.exp(log_mass[index] - log_mass.max()) > 0.0


@needs_kernel
def test_a_declined_sweep_leaves_every_row_to_the_eager_path():
    """The sweep runs in the round's call, row by row, and its decisions are merged only once
    every left row is swept: where it declines one row (a state part beyond the sweep's range,
    from a huge observation), the rows swept before it are dropped too and the whole batch
    goes to the eager path, with the full grid's decisions."""
    est, g = estimator(), grid()
    est.set_calibration_bias(10.0)  # nothing safe: the round leaves every row
    kernel = GaussianFirstRound(g, est)
    td = states(4, seed=5)
    inputs = td["observation"], td["loc"], td["scale"]
    swept = kernel(*inputs, random=True, k=16, sweep=True)
    assert swept.complete and swept.swept.all() and swept.infeasible.all()
    td["observation"][2, 0] = 1e33
    declined = kernel(*inputs, random=True, k=16, sweep=True)
    assert not declined.complete and declined.swept is None
    assert not declined.decided.any()  # rows 0 and 1 were swept, then dropped
    for mode in (RANDOM, DETERMINISTIC):
        with set_exploration_type(mode):
            a = CPFFilter(g, est)(td.clone())
            b = CPFFilter(g, est, fast=False)(td.clone())
        assert torch.equal(a["cpf", "infeasible"], b["cpf", "infeasible"])
        assert torch.equal(a["action"], b["action"])


@needs_kernel
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_swept_infeasible_rows_keep_the_actors_action(dtype):
    """An infeasible row decided by the sweep keeps the tensordict's action (the kernel copies
    a float32 one, the filter converts another dtype), as the full grid does."""
    est, g = estimator(), grid()
    est.set_calibration_bias(10.0)
    td = states(3, seed=6)
    td["action"] = (torch.rand(3, 2, generator=torch.Generator().manual_seed(1)) - 0.5).to(dtype)
    for mode in (RANDOM, DETERMINISTIC):
        with set_exploration_type(mode):
            a = CPFFilter(g, est)(td.clone())
            b = CPFFilter(g, est, fast=False)(td.clone())
        assert a["cpf", "grid_evaluated"].all() and a["cpf", "infeasible"].all()
        assert a["action"].dtype == b["action"].dtype
        assert torch.equal(a["action"], b["action"])
        assert torch.equal(a["action"], td["action"].to(a["action"].dtype))


@needs_kernel
@pytest.mark.parametrize("heads, sizes", [("max", [3]), ("max", [2, 1]), ("bins", [3]),
                                          ("bins_and_max", [1, 2])])
def test_the_kernels_current_margins_decide_as_pytorchs(heads, sizes):
    """The first round computes a residual estimator's current margins itself (each head the
    largest ``o_i - m_i`` over its components; ``bins``: one head per component): the native
    filter decides as the full grid, whose margins come from PyTorch, with the current
    margins deciding most of each candidate's ``d`` (a bounded change of 0.3)."""
    est = estimator(heads=heads, component_sizes=sizes)
    g = grid()
    td = states(24, seed=29)
    generator = torch.Generator().manual_seed(2)
    td["observation"][:, 2:5] = 0.2 + 0.6 * torch.rand(24, 3, generator=generator)
    kernel = GaussianFirstRound(g, est)
    index, threshold, segments = kernel._current_layout()
    assert index is est.safety_indices and threshold is est.margin_thresholds
    components = [[sum(sizes[:j]), size] for j, size in enumerate(sizes)]
    bins = [[i, 1] for i in range(3)]
    expected = {"max": components, "bins": bins, "bins_and_max": bins + components}[heads]
    assert segments.tolist() == expected  # (start, size) over the components, per head
    with torch.no_grad():
        d = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))
    for quantile in (0.2, 0.6):
        est.set_calibration_bias(margin_gap_bias(d, quantile))
        assert_decides_as_full_grid(est, g, td, label=quantile)


@needs_kernel
def test_the_sweeps_uniforms_go_to_the_left_rows_in_order():
    """RANDOM's sweep reads one uniform per left row: the u-th left row (in row order) the
    u-th of ``torch.rand(rows)``, drawn after the round's. With the same seed, each left row's
    pick is what deciding the left rows alone (``_decide_rows``, which draws ``torch.rand`` of
    their count, the same first values) gives; reading them by batch row instead does not
    (found by the session-28 review: that mutant passed every other test)."""
    est, g = estimator(), grid()
    td = states(1, seed=31).expand(40).clone()  # one state: each row's round may miss
    with torch.no_grad():
        d = est.unsafe_logit_for_candidates(td["observation"][:1], g.candidate_actions(td[:1]))
    est.set_calibration_bias(margin_gap_bias(d, 0.2))  # a small safe set
    kernel = GaussianFirstRound(g, est)
    inputs = td["observation"], td["loc"], td["scale"]
    torch.manual_seed(5)
    round_only = kernel(*inputs, random=True, k=16)
    left = (~round_only.decided).nonzero().squeeze(-1)
    assert 5 <= left.numel() <= 35  # some rows left, and not the batch's first ones only
    assert not torch.equal(left, torch.arange(left.numel()))
    torch.manual_seed(5)
    swept = kernel(*inputs, random=True, k=16, sweep=True)
    assert swept.complete and torch.equal(swept.swept.nonzero().squeeze(-1), left)
    struct, keep, observation, current, table = kernel._grid_inputs(*inputs)
    torch.manual_seed(5)
    torch.rand(40, 2, 16, dtype=torch.float64)  # the round's draws
    reference = kernel._decide_rows(struct, observation, current, table, left, None,
                                    td["scale"].contiguous(), True)
    assert torch.equal(swept.index[left], reference[0])
    assert not torch.equal(swept.index[left], swept.index[left].roll(1))  # picks that differ


def _changed_after_construction(change: str) -> tuple:  # noqa: ANN001
    """An estimator changed after construction as the session-28 review did, a batch, and its
    grid: the kernel must decide as the full grid or decline to the eager path."""
    est, g = estimator(), grid()
    if change == "shorter":
        est.safety_indices = torch.tensor([2, 3])
        est.margin_thresholds = torch.full((2,), 0.5)
    elif change == "longer":
        est.safety_indices = torch.tensor([2, 3, 4, 5])
        est.margin_thresholds = torch.full((4,), 0.5)
    elif change == "strided":
        base = torch.tensor([0.5, 9.0, 0.4, 9.0, 0.6, 9.0])
        est.margin_thresholds.data = base[:3]
    elif change == "sizes":
        est.component_sizes = [1, 2]  # two heads' margins for a one-head network
    return est, g, states(40, seed=33)


@needs_kernel
@pytest.mark.parametrize("change", ["shorter", "longer", "strided", "sizes"])
def test_estimators_changed_after_construction_decide_as_the_full_grid(change):
    """Safety components reassigned to another length, thresholds replaced by a view of
    another stride after a first call, or the heads' layout changed to more margins than the
    network has heads: the kernel's current margins follow (or it declines) and the native
    filter decides as the full grid (found by the session-28 review: the kernel read past the
    components, kept a stale layout, or compared one head with two margins)."""
    est, g, td = _changed_after_construction(change)
    with torch.no_grad():
        d = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))
    est.set_calibration_bias(margin_gap_bias(d, 0.4))
    native = CPFFilter(g, est)
    if change == "strided":
        with set_exploration_type(DETERMINISTIC):
            native(td.clone())  # the layout cached for the constructor's thresholds
        base = torch.tensor([0.45, 9.0, 0.55, 9.0, 0.35, 9.0])
        est.margin_thresholds.data = base[::2]  # the same pointer, another stride
        with torch.no_grad():
            d = est.unsafe_logit_for_candidates(td["observation"], g.candidate_actions(td))
        est.set_calibration_bias(margin_gap_bias(d, 0.4))
    assert_decides_as_full_grid(est, g, td, native)


@needs_kernel
def test_an_out_of_range_safety_index_raises_as_the_eager_path():
    """A safety index moved outside the observation in place: the kernel declines (it checks
    the indices at every call) and the filter raises PyTorch's index error, as the full grid
    does (found by the session-28 review: the kernel read outside the observation)."""
    est, g = estimator(), grid()
    td = states(4, seed=34)
    CPFFilter(g, est)(td.clone())
    with torch.no_grad():
        est.safety_indices[0] = OBS_DIM
    for filt in (CPFFilter(g, est), CPFFilter(g, est, fast=False)):
        with pytest.raises((IndexError, RuntimeError)):
            filt(td.clone())


def test_the_kernel_follows_an_in_place_change_of_the_grid_offsets():
    """The squashed points' table is built from the grid's offsets at every call: after an
    in-place write to ``offsets`` (``.data`` too, which moves no version counter) the native
    decisions are the full grid's at the new points."""
    est = estimator()
    g = grid()
    td = states(6, seed=21)
    est.set_calibration_bias(bias_for_safe_mass(est, g, td, 0.4))
    filt = CPFFilter(g, est)
    with set_exploration_type(DETERMINISTIC):
        before = filt(td.clone())["action"]
    g.offsets.data.mul_(0.5)  # the same number of points, half as far apart
    assert_decides_as_full_grid(est, g, td, native=filt)
    with set_exploration_type(DETERMINISTIC):
        after = filt(td.clone())
        full = CPFFilter(g, est, fast=False)(td.clone())
    feasible = ~full["cpf", "infeasible"].squeeze(-1)
    assert feasible.any()
    assert torch.equal(after["action"][feasible], full["action"][feasible])
    assert not torch.equal(after["action"], before)


@needs_kernel
@pytest.mark.parametrize("rows,m", [(2, 300), (6, 50), (30, 64), (40, 7)])
def test_predicted_safe_is_the_same_on_any_number_of_threads(rows, m):
    """The kernel's estimator evaluations split their rows into parts on up to torch's thread
    count: the decisions are those of one thread, and the estimator's own."""
    est = estimator()
    kernel = GaussianFirstRound(grid(), est)
    g = torch.Generator().manual_seed(rows)
    s = torch.rand(rows, OBS_DIM, generator=g) * 4 - 2
    a = torch.rand(rows, m, 2, generator=g) * 2 - 1
    one = on_threads(1, kernel.predicted_safe, s, a)
    assert one is not None
    with torch.no_grad():
        assert torch.equal(one, ~est.predicted_unsafe_for_candidates(s, a))
    for threads in (2, 3, 8):
        assert torch.equal(on_threads(threads, kernel.predicted_safe, s, a), one)


@needs_kernel
def test_a_compiler_without_openmp_builds_the_posix_thread_kernels(monkeypatch, tmp_path):
    """Where the compiler rejects the OpenMP flag the library is built without it (its parts
    on POSIX threads of their own), and its split calls decide as one thread does."""
    monkeypatch.setattr(native_module, "_LIBRARY", False)
    monkeypatch.setenv("TORCHRL_CPF_NATIVE_DIR", str(tmp_path))
    monkeypatch.setattr(native_module, "_OPENMP_FLAGS", ["-fno-such-option-for-cpf"])
    with pytest.warns(UserWarning, match="without OpenMP"):
        library = native_library()
    assert library is not None and library.cpf_parallel_parts_backend() == 0
    (built,) = tmp_path.glob("*.so")
    assert b"libgomp" not in built.read_bytes()  # no OpenMP runtime linked
    kernel = GaussianFirstRound(grid(), estimator())
    g = torch.Generator().manual_seed(0)
    s, a = torch.rand(12, OBS_DIM, generator=g) * 4 - 2, torch.rand(12, 40, 2, generator=g) * 2 - 1
    one = on_threads(1, kernel.predicted_safe, s, a)
    assert one is not None and torch.equal(on_threads(3, kernel.predicted_safe, s, a), one)
