"""PIDLagrangian, per_step_cost_threshold and maximum_mean_discrepancy against plain references."""
from __future__ import annotations

import math
import random

import pytest
import torch

from torchrl_cpf.objectives.maximum_mean_discrepancy import maximum_mean_discrepancy
from torchrl_cpf.objectives.per_step_cost_threshold import per_step_cost_threshold
from torchrl_cpf.objectives.pid_lagrangian import PIDLagrangian


def relu(x: float) -> float:
    return max(x, 0.0)


def test_pid_matches_a_scalar_reference_and_round_trips():
    kp, ki, kd, threshold = 0.1, 0.003, 0.001, 0.5
    pid = PIDLagrangian(threshold, (kp, ki, kd))
    rng = random.Random(0)
    previous = integral = 0.0
    for step in range(60):
        estimate = rng.uniform(-1.0, 3.0)
        error = estimate - threshold
        integral = relu(integral + error)
        derivative = relu(error - previous)
        previous = error
        expected = relu(kp * relu(error) + ki * integral + kd * derivative)
        proposed = float(pid.propose(torch.full((8,), estimate)))
        got = float(pid.step(torch.full((8,), estimate)))
        assert got == pytest.approx(expected, rel=1e-5, abs=1e-7)
        assert proposed == pytest.approx(got, rel=1e-6, abs=1e-8)
        if step == 30:
            fresh = PIDLagrangian(threshold, (kp, ki, kd))
            fresh.load_state_dict(pid.state_dict())
            assert float(fresh.step(1.0)) == pytest.approx(float(pid.step(1.0)))
            previous, integral = 1.0 - threshold, relu(integral + 1.0 - threshold)
    assert set(pid.state_dict()) == {"error_previous", "error_integral", "multiplier"}


def test_pid_errors():
    with pytest.raises(ValueError, match="gains"):
        PIDLagrangian(1.0, (0.1, -0.1, 0.0))
    with pytest.raises(ValueError, match="gains"):
        PIDLagrangian(1.0, (0.1, 0.1))
    with pytest.raises(ValueError, match="threshold"):
        PIDLagrangian(float("nan"))
    with pytest.raises(ValueError, match="cost_estimate"):
        PIDLagrangian(1.0).step(torch.tensor(float("inf")))


def test_per_step_threshold_is_the_discounted_even_spread_of_the_limit():
    for limit, gamma, length in ((20.0, 0.99, 1000), (5.0, 0.9, 7), (1.0, 0.5, 1)):
        brute = sum(gamma**t * limit / length for t in range(length))
        assert per_step_cost_threshold(limit, gamma, length) == pytest.approx(brute, rel=1e-9)
    assert per_step_cost_threshold(20.0, 1.0, 1000) == 20.0
    for bad, match in (((-1.0, 0.99, 10), "cost_limit"), ((1.0, 0.0, 10), "gamma"),
                       ((1.0, 1.5, 10), "gamma"), ((1.0, 0.9, 0), "episode_length")):
        with pytest.raises(ValueError, match=match):
            per_step_cost_threshold(*bad)
    with pytest.raises(TypeError, match="episode_length"):
        per_step_cost_threshold(1.0, 0.9, 10.0)


@pytest.mark.parametrize("kernel", ["gaussian", "laplacian"])
def test_mmd_matches_double_loop(kernel):
    torch.manual_seed(0)
    x, y, sigma = torch.randn(3, 4, 2), torch.randn(3, 5, 2) + 1, 0.7

    def k(u, v):
        d = u - v
        dist = float((d * d).sum()) if kernel == "gaussian" else float(d.abs().sum())
        return math.exp(-dist / (2 * sigma))

    got = maximum_mean_discrepancy(x, y, kernel, sigma)
    for b in range(3):
        kxx = sum(k(a, c) for a in x[b] for c in x[b]) / 16
        kyy = sum(k(a, c) for a in y[b] for c in y[b]) / 25
        kxy = sum(k(a, c) for a in x[b] for c in y[b]) / 20
        assert float(got[b]) == pytest.approx(math.sqrt(kxx + kyy - 2 * kxy + 1e-6), rel=1e-5)


def test_mmd_errors():
    x = torch.randn(2, 3, 2)
    with pytest.raises(ValueError, match="kernel"):
        maximum_mean_discrepancy(x, x, "rbf")
    with pytest.raises(ValueError, match="sigma"):
        maximum_mean_discrepancy(x, x, sigma=0.0)
    with pytest.raises(ValueError, match="same d"):
        maximum_mean_discrepancy(x, torch.randn(2, 3, 3))
