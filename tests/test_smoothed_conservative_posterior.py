"""smoothed_conservative_posterior: limits, closed form, gradients, stability, bad input."""
from __future__ import annotations

import math

import pytest
import torch

from torchrl_cpf.calibration.conservative_counts import ConservativeCounts
from torchrl_cpf.calibration.smoothed_conservative_posterior import (
    smoothed_conservative_posterior,
)


def make_case(n: int = 400, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    costs = (torch.rand(n, generator=gen) < 0.2).double()
    margins = torch.randn(n, generator=gen, dtype=torch.float64) + 1.5 * costs - 1.0
    return margins, costs


def test_low_temperature_recovers_the_hard_counts():
    margins, costs = make_case()
    table = ConservativeCounts(margins, costs, xi=0.1)
    for delta in (0.05, 0.1, 0.3):
        cert = table.calibrate(delta, w_bar=1.0)
        # distance from the bias to the nearest breakpoint sets how sharp the sigmoid must be
        soft = smoothed_conservative_posterior(margins, costs, cert.bias, xi=0.1,
                                               temperature=1e-6)
        assert soft.p_accept.item() == pytest.approx(cert.p_accept, abs=1e-6)
        assert soft.p_plus_unsafe.item() == pytest.approx(cert.p_plus_unsafe, abs=1e-6)
        assert soft.p_minus_safe.item() == pytest.approx(cert.p_minus_safe, abs=1e-6)
        assert soft.p_minus_unsafe.item() == pytest.approx(cert.p_minus_unsafe, abs=1e-6)
        assert soft.posterior.item() == pytest.approx(cert.posterior_xi, rel=1e-4, abs=1e-8)


def test_temperature_one_is_the_softmax_closed_form_with_a_given_prior():
    margins, costs = make_case(50, seed=3)
    bias, xi, prior = 0.3, 0.2, (0.7, 0.3)
    soft = smoothed_conservative_posterior(margins, costs, bias, xi=xi, temperature=1.0,
                                           prior=prior)
    r = math.sqrt(2) * xi
    unsafe = costs == 1
    # softmax probability of c_hat = 0 for logits [0, d + b] (and its ball extremes)
    accept = (1.0 / (1.0 + torch.exp(margins + bias))).mean()
    plus = 1.0 / (1.0 + torch.exp(margins + bias - r))
    minus = 1.0 / (1.0 + torch.exp(margins + bias + r))
    posterior = plus[unsafe].mean() * 0.3 / (minus[~unsafe].mean() * 0.7 + minus[unsafe].mean() * 0.3)
    torch.testing.assert_close(soft.p_accept, accept)
    torch.testing.assert_close(soft.posterior, posterior)


def test_gradients_match_finite_differences():
    margins, costs = make_case(30, seed=5)
    margins = margins.clone().requires_grad_(True)
    bias = torch.tensor(0.2, dtype=torch.float64, requires_grad=True)

    def posterior(m, b):
        return smoothed_conservative_posterior(m, costs, b, xi=0.1, temperature=0.3).posterior

    def accept(m, b):
        return smoothed_conservative_posterior(m, costs, b, xi=0.1, temperature=0.3).p_accept

    assert torch.autograd.gradcheck(posterior, (margins, bias))
    assert torch.autograd.gradcheck(accept, (margins, bias))


def test_stays_finite_when_every_sigmoid_underflows():
    margins, costs = make_case(100, seed=9)
    margins = margins.float()
    soft = smoothed_conservative_posterior(margins, costs, 500.0, xi=0.0, temperature=1e-3)
    naive = torch.sigmoid(-(margins + 500.0) / 1e-3)
    assert naive.sum().item() == 0.0  # a ratio of plain sums would be 0/0 here
    assert soft.p_accept.item() == 0.0  # underflows, as the hard count
    # with xi = 0 the posterior is dominated by the largest -d: the sample(s) nearest to
    # acceptance; it stays a finite probability
    assert 0.0 < soft.posterior.item() <= 1.0


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"temperature": 0.0}, ValueError, "temperature must be > 0.0, got 0.0"),
        ({"temperature": -1.0}, ValueError, "temperature must be > 0.0, got -1.0"),
        ({"xi": -0.1}, ValueError, "xi must be >= 0.0, got -0.1"),
        ({"bias": math.inf}, ValueError, "bias must be finite, got inf"),
        ({"bias": torch.tensor(math.inf)}, ValueError, "bias must be finite for the smoothed"),
        ({"bias": torch.zeros(2)}, ValueError, r"bias must be a scalar, got a tensor of shape \(2,\)"),
        ({"prior": 1.2}, ValueError, "prior must be < 1.0, got 1.2"),
    ],
)
def test_bad_scalars(kwargs, error, match):
    margins, costs = make_case(20)
    with pytest.raises(error, match=match):
        smoothed_conservative_posterior(margins, costs, **kwargs)


def test_bad_arrays():
    with pytest.raises(TypeError, match="floating-point tensor, got dtype torch.int64"):
        smoothed_conservative_posterior(torch.tensor([1, -1, 0]), torch.tensor([0, 1, 0]))
    with pytest.raises(ValueError, match=r"no c=1 \(unsafe\) sample"):
        smoothed_conservative_posterior(torch.tensor([1.0, -1.0]), torch.tensor([0, 0]))
    with pytest.raises(ValueError, match=r"margins\[0\] = nan"):
        smoothed_conservative_posterior(torch.tensor([math.nan, -1.0]), torch.tensor([0, 1]))
