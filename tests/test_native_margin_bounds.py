"""The estimator's bounds of d in one native call (native_margin_bounds.py): the bounds of
SafetyMarginEstimator.unsafe_logit_bounds' PyTorch steps after the trunk (up to tanh's last
bit), holding every d it computes, and the cases left to those steps."""
from __future__ import annotations

import pytest
import torch

import torchrl_cpf.modules.safety_margin_estimator as estimator_module
from torchrl_cpf.modules.native_first_round import native_library
from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator

from conftest import on_threads

pytestmark = pytest.mark.skipif(native_library() is None, reason="no native kernel")


def estimator(seed: int = 0, **kwargs) -> SafetyMarginEstimator:
    torch.manual_seed(seed)
    est = SafetyMarginEstimator(12, 2, list(range(8)), hidden_sizes=[32, 24],
                                component_sizes=kwargs.pop("component_sizes", None), **kwargs)
    with torch.no_grad():
        est.observation_loc.uniform_(-0.5, 0.5)
        est.observation_scale.uniform_(0.5, 2.0)
    return est


def boxes(rows: int, m: int, seed: int = 1, width: float = 0.3):
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(rows, 12, generator=g)
    low = torch.rand(rows, m, 2, generator=g) * 1.6 - 1
    return obs, low, low + torch.rand(rows, m, 2, generator=g) * width


def eager_bounds(est, obs, low, high):
    native = estimator_module.native_margin_bounds
    estimator_module.native_margin_bounds = lambda *args, **kwargs: None
    try:
        return est.unsafe_logit_bounds(obs, low, high)
    finally:
        estimator_module.native_margin_bounds = native


def native_bounds(est, obs, low, high):
    calls = []
    native = estimator_module.native_margin_bounds

    def counted(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        result = native(*args, **kwargs)
        calls.append(result is not None)
        return result

    estimator_module.native_margin_bounds = counted
    try:
        return est.unsafe_logit_bounds(obs, low, high), calls
    finally:
        estimator_module.native_margin_bounds = native


KINDS = [
    dict(),
    dict(residual=True, heads="max", component_sizes=[3, 5]),
    dict(residual=True, heads="max", component_sizes=[8], max_change=0.2),
    dict(residual=True, heads="bins", max_change=0.5),
    dict(residual=True, heads="bins_and_max", component_sizes=[4, 4], max_change=0.1),
]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("rows,m", [(1, 1), (4, 16), (3, 70)])
def test_bounds_are_the_pytorch_steps_bounds(kind, rows, m):
    est = estimator(**kind)
    obs, low, high = boxes(rows, m)
    (lower, upper), calls = native_bounds(est, obs, low, high)
    assert calls == [True]  # the native call ran
    want_lower, want_upper = eager_bounds(est, obs, low, high)
    torch.testing.assert_close(lower, want_lower, rtol=0, atol=1e-13)
    torch.testing.assert_close(upper, want_upper, rtol=0, atol=1e-13)
    assert bool((lower <= upper).all())


@pytest.mark.parametrize("kind", KINDS[::2])
@pytest.mark.parametrize("rows,m", [(1, 1), (1, 9), (4, 16), (3, 70)])
def test_bounds_are_the_same_on_any_number_of_threads(kind, rows, m):
    """A call's boxes split into parts on up to torch's thread count, across and within
    states: the bounds are those of one thread, bit for bit."""
    est = estimator(**kind)
    obs, low, high = boxes(rows, m)
    (one, calls) = on_threads(1, native_bounds, est, obs, low, high)
    assert calls == [True]
    for threads in (2, 3, 8):
        (split, calls) = on_threads(threads, native_bounds, est, obs, low, high)
        assert calls == [True]
        assert torch.equal(split[0], one[0]) and torch.equal(split[1], one[1])


def test_bounds_hold_every_d_the_estimator_computes():
    est = estimator(**KINDS[2])
    obs, low, high = boxes(5, 6, width=0.5)
    (lower, upper), _ = native_bounds(est, obs, low, high)
    t = torch.rand(5, 6, 300, 2)
    t[:, :, :4] = torch.tensor([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0]])  # corners
    actions = low.unsqueeze(2) + t * (high - low).unsqueeze(2)
    d = est.unsafe_logit_for_candidates(obs, actions.reshape(5, -1, 2)).reshape(5, 6, 300).double()
    assert bool(((d >= lower.unsqueeze(-1)) & (d <= upper.unsqueeze(-1))).all())


def test_non_finite_boxes_give_the_pytorch_steps_bounds():
    est = estimator(**KINDS[2])
    obs, low, high = boxes(3, 4)
    low[0, 1, 0] = float("nan")
    high[1, 2, 1] = float("inf")
    (lower, upper), _ = native_bounds(est, obs, low, high)
    want_lower, want_upper = eager_bounds(est, obs, low, high)
    torch.testing.assert_close(lower, want_lower, rtol=0, atol=1e-13, equal_nan=True)
    torch.testing.assert_close(upper, want_upper, rtol=0, atol=1e-13, equal_nan=True)


def test_cases_left_to_the_pytorch_steps():
    obs, low, high = boxes(2, 3)
    logsumexp = estimator(output_mode="logsumexp", temperature=0.1)
    assert native_bounds(logsumexp, obs, low, high)[1] == []  # not tried
    interval = estimator(bound_method="interval")
    assert native_bounds(interval, obs, low, high)[1] == []
    double = estimator(**KINDS[1]).double()
    (lower, upper), calls = native_bounds(double, obs.double(), low.double(), high.double())
    assert calls == []
    want = eager_bounds(double, obs.double(), low.double(), high.double())
    assert torch.equal(lower, want[0]) and torch.equal(upper, want[1])


def test_replaced_bound_steps_are_left_to_pytorch():
    """A subclass or an instance that changes the bounded change or the reduction over heads
    gets its own steps, not the native call's."""

    class Halved(SafetyMarginEstimator):
        def _bounded_change(self, change):  # noqa: ANN001, ANN202
            return 0.5 * super()._bounded_change(change)

    torch.manual_seed(0)
    halved = Halved(12, 2, list(range(8)), hidden_sizes=[32, 24], residual=True, heads="max",
                    component_sizes=[8], max_change=0.2)
    obs, low, high = boxes(2, 3)
    assert native_bounds(halved, obs, low, high)[1] == []
    est = estimator(**KINDS[1])
    est.reduce_margins = lambda margins: margins.min(dim=-1).values
    (lower, upper), calls = native_bounds(est, obs, low, high)
    assert calls == []
    want = eager_bounds(est, obs, low, high)
    assert torch.equal(lower, want[0]) and torch.equal(upper, want[1])
