"""calibrate_bias / ConservativeCounts against a brute-force enumeration of every interval."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from torchrl_cpf.calibration.calibrate_bias import calibrate_bias
from torchrl_cpf.calibration.conservative_counts import ConservativeCounts
from torchrl_cpf.calibration.reject_all_warning import RejectAllWarning


# --------------------------------------------------------------------------- brute force
def direct_counts(d: np.ndarray, unsafe: np.ndarray, b: float, r: float) -> dict[str, int]:
    """Counts of DESIGN.md evaluated literally at bias b (float64)."""
    if math.isinf(b) and b > 0:
        zero = 0
        return {"acc": zero, "p0": zero, "p1": zero, "m0": zero, "m1": zero}
    safe = ~unsafe
    return {
        "acc": int(np.sum(d + b <= 0)),
        "p0": int(np.sum(safe & (d + b - r <= 0))),
        "p1": int(np.sum(unsafe & (d + b - r <= 0))),
        "m0": int(np.sum(safe & (d + b + r <= 0))),
        "m1": int(np.sum(unsafe & (d + b + r <= 0))),
    }


def direct_feasible(counts, n0, n1, delta, eps, w_bar, prior):
    """DESIGN.md's feasibility rule, including the zero-denominator rules."""
    n = n0 + n1
    p0, p1 = prior
    if counts["acc"] == 0:
        return True
    num = counts["p1"] / n1 * p1
    den = counts["m0"] / n0 * p0 + counts["m1"] / n1 * p1
    if den == 0:
        return False
    posterior = num / den
    delta_prime = (delta - eps) / (w_bar * counts["acc"] / n)
    return posterior <= delta_prime


def brute_force_intervals(d, unsafe, delta, eps, w_bar, xi, prior):
    """Every interval between consecutive distinct breakpoints, decided at its midpoint."""
    r = math.sqrt(2.0) * xi
    n1 = int(unsafe.sum())
    n0 = len(d) - n1
    breaks = np.unique(np.concatenate([-d - r, -d, -d + r]))
    out = []
    lows = [-math.inf] + list(breaks)
    highs = list(breaks) + [math.inf]
    for lo, hi in zip(lows, highs):
        if math.isinf(lo):
            point = hi - max(1.0, abs(hi))
        elif math.isinf(hi):
            point = math.inf
        else:
            point = 0.5 * (lo + hi)
        if math.isinf(hi) or math.isinf(lo):
            float32_inside = True
        else:  # the smallest float32 above lo, is it below hi?
            above = np.float32(lo)
            if float(above) <= lo:
                above = np.nextafter(above, np.float32(np.inf))
            float32_inside = float(above) < hi
        counts = direct_counts(d, unsafe, point, r)
        out.append({
            "low": lo, "high": hi, "point": point, "counts": counts,
            "feasible": direct_feasible(counts, n0, n1, delta, eps, w_bar, prior),
            "float32_inside": float32_inside,
        })
    return out


def empirical_prior(unsafe):
    n1 = int(unsafe.sum())
    return ((len(unsafe) - n1) / len(unsafe), n1 / len(unsafe))


def random_case(rng):
    n = int(rng.integers(2, 30))
    unsafe = rng.random(n) < rng.uniform(0.1, 0.6)
    unsafe[0], unsafe[1] = True, False  # both classes present
    kind = rng.integers(3)
    if kind == 0:  # continuous margins
        d = rng.normal(size=n) + 1.5 * unsafe - 0.7
    elif kind == 1:  # quantised margins: many ties
        d = np.round((rng.normal(size=n) + unsafe) * 4) / 4
    else:  # tiny integer grid, ties with the +-r shifts as well
        d = rng.integers(-3, 3, size=n).astype(np.float64) * 0.5
    xi = float(rng.choice([0.0, 0.05, 0.1, 0.25 / math.sqrt(2.0), 0.3, 0.5 / math.sqrt(2.0)]))
    eps = float(rng.choice([0.0, 0.0, 0.018, 0.05]))
    delta = float(rng.uniform(eps + 1e-3, 0.99))
    w_bar = float(rng.choice([0.5, 1.0, 2.0, 5.0]))
    prior = None if rng.random() < 0.7 else float(rng.uniform(0.05, 0.95))
    return d.astype(np.float32).astype(np.float64), unsafe, delta, eps, w_bar, xi, prior


# --------------------------------------------------------------------------- exactness
def test_matches_brute_force_on_random_cases():
    rng = np.random.default_rng(1234)
    n_reject_all = n_checked = 0
    for _ in range(400):
        d, unsafe, delta, eps, w_bar, xi, prior = random_case(rng)
        resolved = empirical_prior(unsafe) if prior is None else (1 - prior, prior)
        intervals = brute_force_intervals(d, unsafe, delta, eps, w_bar, xi, resolved)
        reachable = [iv for iv in intervals if iv["float32_inside"]]
        first = next(iv for iv in reachable if iv["feasible"])
        best_acc = max(iv["counts"]["acc"] for iv in reachable if iv["feasible"])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            cert = calibrate_bias(torch.tensor(d), torch.tensor(unsafe.astype(np.float32)),
                                  delta=delta, epsilon=eps, w_bar=w_bar, xi=xi, prior=prior)
        assert cert.feasible
        assert cert.bound <= delta
        if first["counts"]["acc"] == 0:
            n_reject_all += 1
            assert cert.bias == math.inf and cert.reject_all and cert.n_accept == 0
            assert any(issubclass(w.category, RejectAllWarning) for w in caught)
            continue
        n_checked += 1
        assert not any(issubclass(w.category, RejectAllWarning) for w in caught)
        # the smallest feasible bias: strictly inside the first feasible interval
        assert first["low"] < cert.bias < first["high"]
        assert cert.n_accept == best_acc == first["counts"]["acc"]
        # every count of the certificate equals the literal definition at the returned bias
        r = math.sqrt(2.0) * xi
        direct = direct_counts(d, unsafe, cert.bias, r)
        assert direct == {"acc": cert.n_accept, "p0": cert.n_plus_safe,
                          "p1": cert.n_plus_unsafe, "m0": cert.n_minus_safe,
                          "m1": cert.n_minus_unsafe}
        assert direct_feasible(direct, cert.n_safe, cert.n_unsafe, delta, eps, w_bar, resolved)
        # no feasible interval to the left of the returned bias
        assert not any(iv["feasible"] and iv["high"] < cert.bias for iv in reachable)
    assert n_checked > 250 and n_reject_all > 5  # both branches were exercised


def test_certificate_terms_are_eqs_6_to_8():
    rng = np.random.default_rng(7)
    unsafe = rng.random(500) < 0.2
    d = rng.normal(size=500) + 2.0 * unsafe - 1.0
    cert = calibrate_bias(torch.tensor(d), torch.tensor(unsafe), delta=0.05, epsilon=0.01,
                          w_bar=1.5, xi=0.1, prior=0.3)
    assert cert.n_total == 500 and cert.n_unsafe == int(unsafe.sum())
    assert cert.n_safe == 500 - cert.n_unsafe
    assert (cert.prior_safe, cert.prior_unsafe) == pytest.approx((0.7, 0.3))
    assert cert.radius == pytest.approx(math.sqrt(2) * 0.1)
    assert cert.p_accept == cert.n_accept / 500
    assert cert.p_plus_unsafe == cert.n_plus_unsafe / cert.n_unsafe
    assert cert.p_minus_safe == cert.n_minus_safe / cert.n_safe
    assert cert.p_plus_safe == cert.n_plus_safe / cert.n_safe
    assert cert.p_minus_unsafe == cert.n_minus_unsafe / cert.n_unsafe
    num = cert.p_plus_unsafe * 0.3
    den = cert.p_minus_safe * 0.7 + cert.p_minus_unsafe * 0.3
    assert cert.posterior_xi == pytest.approx(num / den, rel=1e-12)
    assert cert.delta_prime == pytest.approx((0.05 - 0.01) / (1.5 * cert.p_accept), rel=1e-12)
    assert cert.bound == pytest.approx(1.5 * cert.p_accept * cert.posterior_xi + 0.01, rel=1e-12)
    assert cert.posterior_xi <= cert.delta_prime and cert.bound <= 0.05
    # N- <= N(acc) <= N+ per class: the ball only widens the counts
    assert cert.n_minus_unsafe <= cert.n_plus_unsafe and cert.n_minus_safe <= cert.n_plus_safe
    # the dict for logging has every scalar
    flat = cert.as_dict()
    assert flat["bias"] == cert.bias and flat["interval_low"] < cert.bias < flat["interval_high"]
    assert "delta=0.05" in str(cert)


def test_table_equals_one_shot_and_acceptance_is_monotone_in_delta():
    rng = np.random.default_rng(3)
    unsafe = rng.random(3000) < 0.08
    d = torch.tensor(rng.normal(size=3000) + 2.5 * unsafe - 1.0, dtype=torch.float32)
    costs = torch.tensor(unsafe, dtype=torch.float32)
    table = ConservativeCounts(d, costs, xi=0.1)
    deltas = [0.021, 0.025, 0.03, 0.04, 0.06, 0.08, 0.12, 0.2, 0.4, 0.8]
    certs = [table.calibrate(delta, epsilon=0.018, w_bar=2.0) for delta in deltas]
    accepts = [c.n_accept for c in certs]
    assert accepts == sorted(accepts) and accepts[0] < accepts[-1]
    biases = [c.bias for c in certs]
    assert biases == sorted(biases, reverse=True)
    for delta, cert in zip(deltas, certs):
        one_shot = calibrate_bias(d, costs, delta=delta, epsilon=0.018, w_bar=2.0, xi=0.1)
        assert one_shot == cert
        assert cert.feasible and cert.bound <= delta
    # a new prior rebuilds the search table and still matches the one-shot function
    assert table.calibrate(0.05, w_bar=2.0, prior=0.2) == calibrate_bias(
        d, costs, delta=0.05, w_bar=2.0, xi=0.1, prior=(0.8, 0.2))


def test_deltas_just_below_a_bound_are_not_rounded_into_feasibility():
    rng = np.random.default_rng(21)
    unsafe = rng.random(2000) < 0.1
    d = torch.tensor(rng.normal(size=2000) + 2 * unsafe - 1, dtype=torch.float32)
    table = ConservativeCounts(d, torch.tensor(unsafe), xi=0.1)
    tight = 0
    for delta in np.linspace(0.03, 0.3, 15):
        cert = table.calibrate(float(delta), epsilon=0.018, w_bar=1.0)
        left = table.certify(cert.interval[0], delta=float(delta), epsilon=0.018, w_bar=1.0)
        if not math.isfinite(left.bound) or left.bound >= 1.0:
            continue
        # a delta a hair below the left neighbour's bound: that interval stays infeasible
        just_below = float(np.nextafter(left.bound, 0.0))
        again = table.calibrate(just_below, epsilon=0.018, w_bar=1.0)
        assert again.bound <= just_below and again.posterior_xi <= again.delta_prime
        assert not left.interval[0] < again.bias <= left.interval[1]
        at_bound = table.calibrate(left.bound, epsilon=0.018, w_bar=1.0)
        assert at_bound.bound <= left.bound and at_bound.bias <= cert.bias
        tight += 1
    assert tight >= 10


def test_inputs_are_not_modified():
    for dtype in (torch.float64, torch.float32):
        margins = torch.tensor([-1.0, 0.5, -0.3, 2.0], dtype=dtype)
        costs = torch.tensor([0.0, 1.0, 0.0, 1.0])
        before_m, before_c = margins.clone(), costs.clone()
        calibrate_bias(margins, costs, delta=0.3, w_bar=1.0)
        ConservativeCounts(margins, costs.bool()).calibrate(0.3, w_bar=1.0)
        assert torch.equal(margins, before_m) and torch.equal(costs, before_c)


def test_certify_matches_literal_counts_and_calibrated_bias():
    rng = np.random.default_rng(11)
    unsafe = rng.random(200) < 0.3
    d = np.round(rng.normal(size=200) * 8) / 8 + unsafe
    table = ConservativeCounts(torch.tensor(d), torch.tensor(unsafe), xi=0.2)
    r = math.sqrt(2) * 0.2
    for b in [-math.inf, -3.0, -0.5, 0.0, 0.125, 0.7, 5.0, math.inf, float(-d[3])]:
        cert = table.certify(b, delta=0.1, w_bar=1.0)
        got = {"acc": cert.n_accept, "p0": cert.n_plus_safe, "p1": cert.n_plus_unsafe,
               "m0": cert.n_minus_safe, "m1": cert.n_minus_unsafe}
        assert got == direct_counts(d, unsafe, b, r), b
    # exactly on a ball breakpoint the counts follow the threshold form b <= fl(-d_i +- r)
    b = float(-d[5] + r)
    cert = table.certify(b, delta=0.1, w_bar=1.0)
    assert cert.n_plus_unsafe == int(np.sum(unsafe & (-d + r >= b)))
    assert cert.n_plus_safe == int(np.sum(~unsafe & (-d + r >= b)))
    assert cert.n_minus_safe == int(np.sum(~unsafe & (-d - r >= b)))
    calibrated = table.calibrate(0.1, w_bar=1.0)
    assert table.certify(calibrated.bias, delta=0.1, w_bar=1.0) == calibrated


# --------------------------------------------------------------------------- float32
def test_bias_is_float32_exact_and_float32_decisions_reproduce_the_counts():
    rng = np.random.default_rng(5)
    for trial in range(5):
        unsafe = rng.random(20_000) < 0.1
        margins = torch.tensor(rng.normal(size=20_000) + 2 * unsafe - 1, dtype=torch.float32)
        for delta in (0.02, 0.04, 0.08):
            cert = calibrate_bias(margins, torch.tensor(unsafe), delta=delta, epsilon=0.018,
                                  w_bar=1.0, xi=0.1)
            bias32 = torch.tensor(cert.bias, dtype=torch.float32)
            assert float(bias32) == cert.bias  # exactly representable: the buffer holds it
            predicted_unsafe = margins + bias32 > 0  # the estimator's float32 decision
            assert int((~predicted_unsafe).sum()) == cert.n_accept
            low, high = cert.interval
            assert low < cert.bias < high


def test_interval_narrower_than_float32_is_never_returned():
    xi = 0.1
    r = math.sqrt(2.0) * xi
    d_a = -1.0
    d_b = d_a + r + 1e-12  # -d_b + r sits 1e-12 below -d_a: a float64-only interval
    margins = torch.tensor([d_a, d_b, -5.0], dtype=torch.float64)
    costs = torch.tensor([0.0, 1.0, 0.0])
    unsafe = costs.numpy() == 1
    prior = empirical_prior(unsafe)
    intervals = brute_force_intervals(margins.numpy(), unsafe, 0.05, 0.0, 1.0, xi, prior)
    narrow = [iv for iv in intervals if iv["high"] == 1.0]  # (1 - 1e-12, -d_a]
    assert narrow[0]["high"] - narrow[0]["low"] < 1e-9
    assert narrow[0]["feasible"] and not narrow[0]["float32_inside"]
    assert narrow[0]["counts"]["acc"] == 2  # in float64 it would accept two samples
    cert = calibrate_bias(margins, costs, delta=0.05, epsilon=0.0, w_bar=1.0, xi=xi)
    assert cert.feasible and cert.n_accept == 1
    assert cert.bias > narrow[0]["high"]
    assert float(torch.tensor(cert.bias, dtype=torch.float32)) == cert.bias


# --------------------------------------------------------------------------- special cases
def test_reject_all_is_returned_with_a_loud_warning():
    margins = torch.tensor([1.0, 1.2, 0.8, -1.0, -1.1, -0.9])  # inverted estimator
    costs = torch.tensor([0, 0, 0, 1, 1, 1])
    with pytest.warns(RejectAllWarning, match="EVERY action is predicted unsafe"):
        cert = calibrate_bias(margins, costs, delta=0.02, epsilon=0.0, w_bar=5.0, xi=0.1)
    assert cert.bias == math.inf and cert.feasible and cert.reject_all
    assert cert.n_accept == 0 and cert.p_accept == 0.0
    assert cert.bound == 0.0 and cert.delta_prime == math.inf
    assert cert.n_plus_unsafe == cert.n_plus_safe == 0
    assert cert.interval[1] == math.inf


def test_zero_denominator_rules():
    # one safe sample right at the boundary, one unsafe far away: at b = 0 the safe sample is
    # accepted (P[c_hat=0] > 0) but no sample is safe in the whole ball: denominator 0.
    table = ConservativeCounts(torch.tensor([-0.05, 1.0]), torch.tensor([0, 1]), xi=0.1)
    cert = table.certify(0.0, delta=0.5, w_bar=1.0)
    assert cert.n_accept == 1 and cert.posterior_denominator == 0.0
    assert cert.posterior_xi == math.inf and not cert.feasible
    assert math.isfinite(cert.delta_prime)
    # nothing accepted: feasible, bound = epsilon, delta' = inf
    cert = table.certify(0.5, delta=0.5, epsilon=0.1, w_bar=1.0)
    assert cert.n_accept == 0 and cert.feasible and cert.bound == 0.1
    assert cert.delta_prime == math.inf and cert.reject_all
    # calibration must go further left, where the safe sample is safe in its whole ball (and
    # not as far as accepting the unsafe one: bound 0.5 > delta there)
    cert = table.calibrate(0.4, w_bar=1.0)
    assert cert.feasible and cert.n_accept == 1 and cert.n_minus_safe == 1
    assert cert.bias <= 0.05 - math.sqrt(2) * 0.1


def test_xi_zero_and_tiny_datasets():
    cert = calibrate_bias(torch.tensor([-1.0, 1.0]), torch.tensor([0, 1]), delta=0.3,
                          w_bar=1.0, xi=0.0)
    assert cert.n_accept == 1 and -1.0 < cert.bias < 1.0 and cert.posterior_xi == 0.0
    # all samples share one margin: only accept-all or reject-all exist
    cert = calibrate_bias(torch.zeros(4), torch.tensor([0, 0, 0, 1]), delta=0.9, w_bar=1.0,
                          xi=0.0)
    assert cert.n_accept == 4 and cert.bias < 0.0
    with pytest.warns(RejectAllWarning):
        cert = calibrate_bias(torch.zeros(4), torch.tensor([0, 0, 0, 1]), delta=0.2,
                              w_bar=1.0, xi=0.0)
    assert cert.bias == math.inf


# --------------------------------------------------------------------------- bad input
GOOD_D = torch.tensor([-1.0, 0.5, -0.3])
GOOD_C = torch.tensor([0.0, 1.0, 0.0])


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"delta": 0.01, "epsilon": 0.018}, ValueError, r"delta=0.01 <= epsilon=0.018"),
        ({"delta": 0.018, "epsilon": 0.018}, ValueError, r"delta=0.018 <= epsilon=0.018"),
        ({"delta": 1.0}, ValueError, r"delta=1.0 >= 1"),
        ({"delta": 1.5}, ValueError, r"delta=1.5 >= 1"),
        ({"delta": float("nan")}, ValueError, r"delta must not be NaN"),
        ({"delta": True}, TypeError, r"delta must be a real number, got True"),
        ({"delta": "0.02"}, TypeError, r"delta must be a real number, got '0.02'"),
        ({"epsilon": -0.1}, ValueError, r"epsilon must be >= 0.0, got -0.1"),
        ({"w_bar": -1.0}, ValueError, r"w_bar must be > 0.0, got -1.0"),
        ({"w_bar": 0.0}, ValueError, r"w_bar must be > 0.0, got 0.0"),
        ({"w_bar": math.inf}, ValueError, r"w_bar must be finite, got inf"),
        ({"xi": -0.1}, ValueError, r"xi must be >= 0.0, got -0.1"),
        ({"prior": 0.0}, ValueError, r"prior must be > 0.0, got 0.0"),
        ({"prior": 1.0}, ValueError, r"prior must be < 1.0, got 1.0"),
        ({"prior": (0.5, 0.6)}, ValueError, r"\(0.5, 0.6\) must sum to 1"),
        ({"prior": (0.3,)}, ValueError, r"got 1 values"),
        ({"prior": (0.0, 1.0)}, ValueError, r"prior\(c=0\) must be > 0.0, got 0.0"),
        ({"prior": "high"}, TypeError, r"prior must be None.*'high'"),
    ],
)
def test_bad_scalars_raise_naming_the_value(kwargs, error, match):
    with pytest.raises(error, match=match):
        calibrate_bias(GOOD_D, GOOD_C, **kwargs)


@pytest.mark.parametrize(
    "margins, costs, error, match",
    [
        (torch.tensor([-1.0, float("nan"), 0.2]), GOOD_C, ValueError, r"margins\[1\] = nan"),
        (torch.tensor([-1.0, 0.1, float("inf")]), GOOD_C, ValueError, r"margins\[2\] = inf"),
        (GOOD_D, torch.tensor([0.0, 0.5, 1.0]), ValueError, r"costs\[1\] = 0.5"),
        (GOOD_D, torch.tensor([0, 2, 1]), ValueError, r"costs\[1\] = 2"),
        (GOOD_D, torch.tensor([0.0, 0.0, 0.0]), ValueError, r"no c=1 \(unsafe\) sample"),
        (GOOD_D, torch.tensor([1.0, 1.0, 1.0]), ValueError, r"no c=0 \(safe\) sample"),
        (GOOD_D, torch.tensor([0.0, 1.0]), ValueError, r"same length, got 3 and 2"),
        (GOOD_D.reshape(3, 1), GOOD_C, ValueError, r"margins must be 1-D, got shape \(3, 1\)"),
        (GOOD_D, GOOD_C.reshape(1, 3), ValueError, r"costs must be 1-D, got shape \(1, 3\)"),
        (torch.tensor([]), torch.tensor([]), ValueError, r"empty"),
        ([-1.0, 0.5], GOOD_C, TypeError, r"margins must be a torch.Tensor, got list"),
        (torch.tensor([True, False, True]), GOOD_C, TypeError, r"dtype torch.bool"),
    ],
)
def test_bad_arrays_raise_naming_the_value(margins, costs, error, match):
    with pytest.raises(error, match=match):
        calibrate_bias(margins, costs)
    if isinstance(margins, torch.Tensor) and margins.ndim == 1 and margins.numel():
        with pytest.raises(error, match=match):
            ConservativeCounts(margins, costs)


def test_bad_bias_for_certify():
    table = ConservativeCounts(GOOD_D, GOOD_C)
    with pytest.raises(ValueError, match="bias must not be NaN"):
        table.certify(float("nan"))


def test_min_bias_gives_the_best_feasible_bias_above_it():
    rng = np.random.default_rng(77)
    n_bound = n_inside = 0
    for _ in range(200):
        d, unsafe, delta, eps, w_bar, xi, prior = random_case(rng)
        resolved = empirical_prior(unsafe) if prior is None else (1 - prior, prior)
        free = calibrate_bias(torch.tensor(d), torch.tensor(unsafe.astype(np.float32)),
                              delta=delta, epsilon=eps, w_bar=w_bar, xi=xi, prior=prior)
        if free.reject_all:
            continue
        min_bias = float(free.bias + rng.uniform(-0.5, 1.5))
        table = ConservativeCounts(torch.tensor(d), torch.tensor(unsafe.astype(np.float32)), xi=xi)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RejectAllWarning)
            cert = table.calibrate(delta=delta, epsilon=eps, w_bar=w_bar, prior=prior,
                                   min_bias=min_bias)
        assert cert.feasible and cert.bound <= delta and cert.bias >= min_bias
        assert np.float32(cert.bias) == cert.bias  # deployable exactly
        if free.bias >= min_bias:  # the floor does not bind: the same answer
            assert cert.bias == free.bias and cert.n_accept == free.n_accept
        n_bound += free.bias < min_bias
        n_inside += free.interval[0] < min_bias <= free.interval[1]
        # Brute force: the most accepting feasible interval with a float32 value v strictly
        # inside and v >= min_bias (its part at or above the floor), or reject-all.
        intervals = brute_force_intervals(d, unsafe, delta, eps, w_bar, xi, resolved)
        allowed = [iv for iv in intervals if iv["feasible"]
                   and (math.isinf(iv["high"]) or float32_above(max(iv["low"], min_bias),
                                                               iv["low"]) < iv["high"])]
        assert cert.n_accept == max(iv["counts"]["acc"] for iv in allowed)
    assert n_bound > 50 and n_inside > 20


def float32_above(value: float, low: float) -> float:
    """The smallest float32 that is >= value and > low."""
    point = np.float32(value)
    while float(point) < value or float(point) <= low:
        point = np.nextafter(point, np.float32(np.inf))
    return float(point)


def test_a_floor_inside_the_best_interval_keeps_it():
    # The unconstrained answer accepts all six samples at bias -2.414 (its interval reaches
    # down to -3.62); a floor of -3.5 lies inside that interval and does not bind. Skipping
    # the floor's interval would drop to the next feasible interval, here reject-all.
    d = torch.tensor([0.0, -0.5, 0.0, 0.5, 0.5, -1.0])
    c = torch.tensor([0, 1, 0, 0, 0, 1])
    table = ConservativeCounts(d, c, xi=0.5)
    delta = 0.33333366666666664
    free = table.calibrate(delta, 0.0, 1.0)
    assert free.n_accept == 6 and free.interval[0] < -3.5 < free.bias
    with warnings.catch_warnings():
        warnings.simplefilter("error", RejectAllWarning)
        floored = table.calibrate(delta, 0.0, 1.0, min_bias=-3.5)
    assert (floored.bias, floored.n_accept) == (free.bias, 6)
    # a floor above the interval's own point but inside it: a point of [floor, p) instead
    floor = free.bias + 0.5 * (free.interval[1] - free.bias)
    floored = table.calibrate(delta, 0.0, 1.0, min_bias=floor)
    assert floored.n_accept == 6 and floor <= floored.bias < free.interval[1]
    assert np.float32(floored.bias) == floored.bias


def test_error_min_bias_not_a_number():
    table = ConservativeCounts(torch.tensor([0.0, 1.0]), torch.tensor([0.0, 1.0]), xi=0.0)
    with pytest.raises(ValueError, match="min_bias"):
        table.calibrate(delta=0.5, min_bias=float("nan"))


def test_reject_all_forced_by_min_bias_names_the_floor():
    # margins [-3, -2, -1, 0.5, 1] with the last two unsafe: a finite bias is feasible (bound
    # 0.2 at delta 0.3), but none above min_bias = 5; the warning must blame the floor, not say
    # that no finite bias reaches delta.
    table = ConservativeCounts(torch.tensor([-3.0, -2.0, -1.0, 0.5, 1.0]),
                               torch.tensor([0.0, 0.0, 0.0, 1.0, 1.0]), xi=0.0)
    assert table.calibrate(delta=0.3, w_bar=1.0).feasible
    with pytest.warns(RejectAllWarning, match="the floor min_bias forces reject-all"):
        cert = table.calibrate(delta=0.3, w_bar=1.0, min_bias=5.0)
    assert cert.reject_all
