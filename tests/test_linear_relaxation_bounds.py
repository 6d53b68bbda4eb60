from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from torchrl_cpf.modules import linear_relaxation_bounds
from torchrl_cpf.modules.interval_safe_set import interval_safe_mask
from torchrl_cpf.modules.linear_relaxation_bounds import (float64_parameters, split_mlp_bounds,
                                                          supports_linear_relaxation)
from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
from torchrl_cpf.modules.split_input_linear import SplitInputLinear


def estimator(seed: int, method: str, **kwargs) -> SafetyMarginEstimator:
    torch.manual_seed(seed)
    kwargs.setdefault("hidden_sizes", [32, 32])
    est = SafetyMarginEstimator(6, 2, [3, 4, 5], margins=0.5, bound_method=method, **kwargs)
    est.fit_input_normalization(torch.randn(100, 6) * 2 + 1)
    return est


def assert_bounds_hold(est, obs, low, high, per_box=400):
    """Every sampled float32 ``d`` (corners included) lies within the estimator's bounds."""
    lower, upper = est.unsafe_logit_bounds(obs, low, high)
    d = sampled_d(est, obs, low, high, per_box=per_box)
    assert (d >= lower.unsqueeze(-1)).all() and (d <= upper.unsqueeze(-1)).all()


def sampled_d(est, obs, low, high, per_box=400):
    """The float32 ``d`` at random points and all corners of each box: ``[R, m, k]``."""
    rows, boxes, _ = low.shape
    u = torch.rand(rows, boxes, per_box, 2)
    u[:, :, :4] = torch.tensor([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0]])
    actions = low.unsqueeze(2) + u * (high - low).unsqueeze(2)
    d = est.unsafe_logit_for_candidates(obs, actions.reshape(rows, -1, 2))
    return d.reshape(rows, boxes, per_box).double()


@pytest.mark.parametrize("method", ["linear", "interval"])
@pytest.mark.parametrize(
    "kwargs",
    [{}, {"residual": True, "max_change": 0.2, "heads": "max"}, {"hidden_sizes": [16, 16, 16]},
     {"output_mode": "logsumexp", "temperature": 0.1}, {"hidden_sizes": [64]}],
)
@pytest.mark.parametrize("path", ["native", "pytorch"])
def test_bounds_hold_every_float32_output_in_the_box(method, kwargs, path, monkeypatch):
    if path == "pytorch":  # the native kernel declines: PyTorch's operations bound
        monkeypatch.setattr(linear_relaxation_bounds, "_native_split_mlp_bounds",
                            lambda *args: None)
    for seed in range(3):
        est = estimator(seed, method, **kwargs)
        obs = torch.randn(4, 6) * 3
        low = torch.rand(4, 9, 2) * 1.6 - 1
        high = low + torch.rand(4, 9, 2) * torch.tensor([0.4, 0.02]).repeat_interleave(
            torch.tensor([5, 4]), 0
        ).reshape(1, 9, 1)  # large and small boxes
        assert_bounds_hold(est, obs, low, high)


def test_linear_bounds_are_never_wider_and_much_tighter_on_small_boxes():
    est = estimator(1, "linear", residual=True)
    obs = torch.randn(6, 6)
    for width, least_gain in ((0.5, 1.0), (0.02, 4.0)):
        low = torch.rand(6, 20, 2) * 1.5 - 1
        high = low + width
        lin_low, lin_high = est.unsafe_logit_bounds(obs, low, high)
        est.bound_method = "interval"
        ibp_low, ibp_high = est.unsafe_logit_bounds(obs, low, high)
        est.bound_method = "linear"
        assert (lin_low >= ibp_low).all() and (lin_high <= ibp_high).all()  # intersected
        d = sampled_d(est, obs, low, high, per_box=2000)
        true_range = d.amax(-1) - d.amin(-1)
        # linear: close to the true range on small boxes; interval: a multiple of it
        assert ((ibp_high - ibp_low) / (lin_high - lin_low)).median() >= least_gain
        if width < 0.1:
            assert ((lin_high - lin_low) / true_range).median() < 1.5


def test_exact_for_an_affine_network():
    # All weights and inputs positive: every ReLU is active, the network is affine in a, and
    # its extremes over a box are at two corners; the bounds must equal them up to rounding.
    torch.manual_seed(0)
    first = SplitInputLinear((3, 2), 8)
    trunk = nn.Sequential(nn.ReLU(), nn.Linear(8, 8), nn.ReLU(), nn.Linear(8, 1))
    with torch.no_grad():
        for p in [*first.parameters(), *trunk.parameters()]:
            p.abs_().add_(0.01)
        first.weights[1].mul_(torch.tensor([1.0, -1.0]))  # decreasing in a_1: mixed signs
        first.bias.add_(5.0)  # keeps the first layer's pre-activations positive
    s = torch.rand(2, 1, 3)
    low, high = torch.rand(2, 3, 2) - 0.5, torch.rand(2, 3, 2) + 0.5
    lower, upper = split_mlp_bounds(first, trunk, s.double(), low, high)
    corners = torch.tensor([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0]])
    points = low.unsqueeze(2) + corners * (high - low).unsqueeze(2)  # [2, 3, 4, 2]
    y = trunk(first(s.unsqueeze(1), points)).double()  # [2, 3, 4, 1]
    torch.testing.assert_close(lower, y.amin(2), rtol=0, atol=1e-4)
    torch.testing.assert_close(upper, y.amax(2), rtol=0, atol=1e-4)
    exact_low, exact_high = split_mlp_bounds(first, trunk, s.double(), low, high, rounding=False)
    assert (lower <= exact_low).all() and (upper >= exact_high).all()


def test_safe_mask_equals_brute_force_and_evaluates_less_with_linear_bounds():
    est = estimator(3, "linear", residual=True, max_change=0.3)
    obs = torch.randn(10, 6)
    points = torch.linspace(-2, 2, 41)
    axis = torch.tanh(points * 0.5 + torch.randn(10, 2, 1) * 0.3)  # [R, D, P], increasing
    grid = torch.stack(torch.meshgrid(torch.arange(41), torch.arange(41), indexing="ij"), -1)
    grid = grid.reshape(-1, 2)
    actions = torch.stack([axis[:, 0, grid[:, 0]], axis[:, 1, grid[:, 1]]], -1)
    d = est.unsafe_logit_for_candidates(obs, actions).detach()
    # the boundary crosses many grids; the bias lies between two candidates' d (a d + b of
    # exactly 0 may round either way in a different batch, as the filter's docstring says)
    ordered = d.flatten().sort().values
    middle = ordered.numel() // 2
    est.set_calibration_bias(float(-(ordered[middle] + ordered[middle + 1]) / 2))
    full = ~est.predicted_unsafe_for_candidates(obs, actions)
    counts = {}
    for method in ("linear", "interval"):
        est.bound_method = method
        safe, evaluated = interval_safe_mask(est, obs, axis, leaf_size=16)
        assert torch.equal(safe, full)
        counts[method] = int(evaluated.sum())
    assert counts["linear"] < counts["interval"]


def test_supports_and_errors():
    first = SplitInputLinear((3, 2), 4)
    assert not supports_linear_relaxation(first, nn.Sequential(nn.Tanh(), nn.Linear(4, 1)))
    assert not supports_linear_relaxation(nn.Linear(5, 4), nn.Sequential(nn.ReLU()))
    reduced = SplitInputLinear((3, 2), 4, matmul_dtype=torch.bfloat16)
    assert not supports_linear_relaxation(reduced, nn.Sequential(nn.ReLU(), nn.Linear(4, 1)))
    with pytest.raises(TypeError, match="nn.Linear / nn.ReLU"):
        split_mlp_bounds(first, nn.Sequential(nn.Tanh(), nn.Linear(4, 1)), torch.zeros(1, 1, 3),
                         torch.zeros(1, 1, 2), torch.ones(1, 1, 2))
    with pytest.raises(ValueError, match="bound_method must be one of"):
        SafetyMarginEstimator(6, 2, [3], bound_method="crown")
    est = SafetyMarginEstimator(6, 2, [3])
    with pytest.raises(ValueError, match="bound_method must be one of"):
        est.bound_method = "exact"
    # a tanh trunk falls back to interval propagation (still sound)
    torch.manual_seed(0)
    tanh_est = SafetyMarginEstimator(6, 2, [3], hidden_sizes=[16], activation_class=nn.Tanh)
    obs, low = torch.randn(2, 6), torch.rand(2, 3, 2) - 0.5
    high = low + 0.3
    assert_bounds_hold(tanh_est, obs, low, high)


def test_cached_parameters_follow_every_kind_of_weight_change():
    # The float64 copies are cached per layer; any change of the weights must be seen.
    est = estimator(4, "linear", residual=True)
    obs = torch.randn(3, 6)
    low = torch.rand(3, 5, 2) - 0.5
    high = low + 0.2

    def bounds_hold():
        assert_bounds_hold(est, obs, low, high, per_box=200)

    bounds_hold()
    first, last = est.module.first_layer, est.module.trunk[-1]
    with torch.no_grad():
        first.weights[1].mul_(-3.0)  # the split first layer's own weights
    bounds_hold()
    first.weights[0].data.copy_(torch.randn_like(first.weights[0]))  # .data: no version bump
    bounds_hold()
    last.weight.data.mul_(5.0)
    bounds_hold()
    last.weight.detach().numpy()[:] *= -1.0  # through a numpy view
    bounds_hold()
    with torch.inference_mode():
        frozen = estimator(5, "linear")
    obs5 = torch.randn(2, 6)
    frozen.unsafe_logit_bounds(obs5, low[:2], high[:2])  # inference tensors: no crash


def test_cache_check_compares_the_tensors_bytes(monkeypatch):
    """The float64 copies are kept while the weights' bytes are unchanged (memcmp), which is
    stricter than torch.equal for signed zeros and looser for the same NaN (both sound: equal
    bytes make the same copy); non-contiguous tensors, and hosts without memcmp, compare with
    torch.equal."""
    from torchrl_cpf.modules import linear_relaxation_bounds as lrb

    a = torch.randn(40, 30)
    assert lrb._unchanged(a.clone(), a)
    changed = a.clone()
    changed[7, 3] = torch.nextafter(changed[7, 3], torch.tensor(math.inf))
    assert not lrb._unchanged(changed, a)
    zero, negative_zero = torch.zeros(5), torch.zeros(5)
    negative_zero[2] = -0.0
    assert torch.equal(zero, negative_zero) and not lrb._unchanged(zero, negative_zero)
    nan = torch.full((3,), math.nan)
    assert not torch.equal(nan, nan.clone()) and lrb._unchanged(nan.clone(), nan)
    assert not lrb._unchanged(a.clone(), a.double())
    assert not lrb._unchanged(a.clone(), a.reshape(30, 40))
    assert lrb._unchanged(a.t().clone(), a.t())  # non-contiguous: torch.equal
    assert lrb._unchanged(torch.empty(0, 3), torch.empty(0, 3))
    assert lrb._unchanged(zero, negative_zero, compare_bytes=False)  # under torch.compile
    monkeypatch.setattr(lrb, "_MEMCMP", False)  # no C library: torch.equal
    assert lrb._unchanged(zero, negative_zero) and not lrb._unchanged(nan.clone(), nan)
    assert not lrb._unchanged(changed, a)


def test_cache_check_of_tensors_without_plain_memory_does_not_read_it():
    """A wrapper subclass or a zero tensor reports a null data pointer without raising: the
    check compares them with torch.equal, never memcmp (a review found a crash there)."""
    from torchrl_cpf.modules import linear_relaxation_bounds as lrb

    zero = torch._efficientzerotensor(2, 3)
    assert zero.data_ptr() == 0 and lrb._unchanged(torch.zeros(2, 3), zero)
    layer = nn.Linear(2, 2)
    layer.weight.data = torch.zeros(2, 2)
    float64_parameters(SplitInputLinear((3, 2), 2), nn.Sequential(nn.ReLU(), layer))
    layer.weight.data = torch._efficientzerotensor(2, 2)
    values = float64_parameters(SplitInputLinear((3, 2), 2), nn.Sequential(nn.ReLU(), layer))[1]
    assert torch.equal(values["w"], torch.zeros(2, 2, dtype=torch.float64))
    two_tensor = pytest.importorskip("torch.testing._internal.two_tensor")
    a = torch.randn(2, 3)
    wrapped = two_tensor.TwoTensor(a, a.clone())
    assert wrapped.data_ptr() == 0 and lrb._unchanged(a.clone(), wrapped) is torch.equal(a, wrapped)


def test_cached_copies_are_kept_while_the_bytes_are_and_made_again_after():
    layer = nn.Linear(6, 4)
    with torch.no_grad():
        layer.weight[1, 2] = math.nan  # torch.equal would miss the cache at every call
    first = float64_parameters(SplitInputLinear((3, 2), 6), nn.Sequential(nn.ReLU(), layer))[1]
    again = float64_parameters(SplitInputLinear((3, 2), 6), nn.Sequential(nn.ReLU(), layer))[1]
    assert again is first
    with torch.no_grad():
        layer.weight[0, 0] = -layer.weight[0, 0]
    changed = float64_parameters(SplitInputLinear((3, 2), 6), nn.Sequential(nn.ReLU(), layer))[1]
    assert changed is not first and changed["w"][0, 0] == -first["w"][0, 0]


@pytest.mark.parametrize("method", ["linear", "interval"])
def test_float32_overflow_and_underflow_decide_nothing_wrongly(method):
    # overflow: the float32 network gives NaN (predicted unsafe) for a finite observation
    est = SafetyMarginEstimator(2, 1, [1], margins=0.0, hidden_sizes=[2], bound_method=method)
    with torch.no_grad():
        first = est.module.first_layer
        first.weights[0].copy_(torch.tensor([[1.2, 0.0], [1.2, 0.0]]))
        first.weights[1].fill_(0.01)
        first.bias.zero_()
        est.module.trunk[-1].weight.copy_(torch.tensor([[1.0, -2.0]]))
        est.module.trunk[-1].bias.zero_()
    obs = torch.tensor([[3e38, 0.0]])
    axis = torch.linspace(-1, 1, 5).reshape(1, 1, 5)
    full = ~est.predicted_unsafe_for_candidates(obs, axis.reshape(1, 5, 1))
    safe, _ = interval_safe_mask(est, obs, axis, leaf_size=1)
    assert torch.equal(safe, full)
    # underflow: a normalised state in the subnormal range has an absolute rounding error
    est = SafetyMarginEstimator(2, 1, [1], margins=0.0, hidden_sizes=[1], bound_method=method)
    with torch.no_grad():
        first = est.module.first_layer
        first.weights[0].copy_(torch.tensor([[1.0, 0.0]]))
        first.weights[1].zero_()
        first.bias.zero_()
        est.module.trunk[-1].weight.fill_(1.0)
        est.module.trunk[-1].bias.zero_()
        est.module.observation_scale.fill_(1e10)
    obs = torch.tensor([[1e-30, 0.0]])
    axis = torch.linspace(-1, 1, 4).reshape(1, 1, 4)
    d32 = est.unsafe_logit_for_candidates(obs, axis.reshape(1, 4, 1)).detach()
    est.set_calibration_bias(-d32[0, 0])
    lower, upper = est.unsafe_logit_bounds(obs, -torch.ones(1, 1, 1), torch.ones(1, 1, 1))
    assert float(lower) <= float(d32[0, 0]) <= float(upper)
    safe, _ = interval_safe_mask(est, obs, axis, leaf_size=1)
    assert torch.equal(safe, ~est.predicted_unsafe_for_candidates(obs, axis.reshape(1, 4, 1)))


def test_never_wider_than_intervals_at_large_observations():
    # large |s| makes the rounding term dominate; dead ReLUs must not carry it forward
    est = estimator(6, "linear", residual=True)
    est.module.observation_loc.zero_()
    est.module.observation_scale.fill_(1.0)
    obs = torch.randn(4, 6) * 1e4
    low = torch.rand(4, 50, 2) - 0.5
    high = low + 0.1
    lin = est.unsafe_logit_bounds(obs, low, high)
    est.bound_method = "interval"
    ibp = est.unsafe_logit_bounds(obs, low, high)
    assert ((lin[1] - lin[0]) <= (ibp[1] - ibp[0]) * (1 + 1e-9)).all()


@pytest.mark.parametrize("method", ["linear", "interval"])
def test_reduced_float32_matmul_precision_widens_the_bounds(method):
    """TF32 products round far more than float32 ones: the bounds (and the roundoff that
    ``bound_parameters`` hands to the unchecked bounds) must follow the matmul precision."""
    est = estimator(4, method, residual=True, max_change=0.2, heads="max")
    obs = torch.randn(3, 6)
    low = torch.rand(3, 5, 2) * 0.5 - 0.5
    high = low + 0.1
    exact = est.unsafe_logit_bounds(obs, low, high)
    previous = torch.get_float32_matmul_precision()
    try:
        torch.set_float32_matmul_precision("high")
        parameters = est.bound_parameters()
        reduced = est.unsafe_logit_bounds(obs, low, high)
        unchecked = est.unchecked_unsafe_logit_bounds(obs, low, high, parameters)
    finally:
        torch.set_float32_matmul_precision(previous)
    assert parameters["u_matmul"] > 100 * parameters["u"]
    assert (reduced[0] < exact[0]).all() and (reduced[1] > exact[1]).all()
    assert all(torch.equal(a, b) for a, b in zip(reduced, unchecked))


def test_widen_makes_a_nan_or_infinite_error_the_whole_line():
    from torchrl_cpf.modules.interval_bounds import widen

    low, high = torch.zeros(4, dtype=torch.float64), torch.ones(4, dtype=torch.float64)
    error = torch.tensor([0.5, float("nan"), float("inf"), -float("inf")], dtype=torch.float64)
    lower, upper = widen(low, high, error)
    assert torch.equal(lower, torch.tensor([-0.5, -float("inf"), -float("inf"), -float("inf")],
                                           dtype=torch.float64))
    assert torch.equal(upper, torch.tensor([1.5, float("inf"), float("inf"), float("inf")],
                                           dtype=torch.float64))


def random_split_mlp(generator: torch.Generator, d0: int, action_dim: int, widths: list[int],
                     out: int, biases: bool = True):
    """A SplitInputLinear and a ReLU trunk with random weights (some layers without bias)."""
    torch.manual_seed(int(torch.randint(0, 2**31 - 1, (), generator=generator)))
    first = SplitInputLinear((d0, action_dim), widths[0])
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths, widths[1:] + [out])):
        layers += [nn.ReLU(), nn.Linear(a, b, bias=biases or i % 2 == 0)]
    return first, nn.Sequential(*layers)


def test_native_bounds_equal_pytorch_bounds_to_float64_rounding():
    """The native kernel computes split_mlp_bounds' own operations (in another summation
    order): the same bounds to float64 rounding, on random networks and boxes, with and without
    rounding and a fixed radius, layers without bias, NaN and infinite box ends."""
    from torchrl_cpf.modules.native_first_round import native_library

    if native_library() is None:
        pytest.skip("no C compiler: the native kernel is not built")
    g = torch.Generator().manual_seed(0)
    worst = 0.0
    for trial in range(24):
        d0, a = (int(torch.randint(1, 70, (), generator=g)), int(torch.randint(1, 6, (),
                                                                                 generator=g)))
        widths = [int(torch.randint(1, 45, (), generator=g))
                  for _ in range(int(torch.randint(1, 4, (), generator=g)))]
        first, trunk = random_split_mlp(g, d0, a, widths, int(torch.randint(1, 5, (), generator=g)),
                                        biases=trial % 3 != 0)
        rows, boxes = int(torch.randint(1, 5, (), generator=g)), int(torch.randint(1, 14, (),
                                                                                 generator=g))
        fixed = torch.randn(rows, 1, d0, generator=g, dtype=torch.float64)
        low = torch.randn(rows, boxes, a, generator=g)
        high = low + torch.rand(rows, boxes, a, generator=g) * 3 * float(trial % 4 != 0)
        if trial == 5:
            low[0, 0, 0], high[-1, -1, -1] = float("nan"), float("inf")
        for rounding in (True, False):
            for radius in (None, torch.rand(rows, 1, d0, generator=g, dtype=torch.float64) * 1e-6):
                eager = split_mlp_bounds(first, trunk, fixed, low, high, rounding=rounding,
                                         fixed_radius=radius, native=False)
                native = split_mlp_bounds(first, trunk, fixed, low, high, rounding=rounding,
                                          fixed_radius=radius, native=True)
                for x, y in zip(eager, native):
                    assert x.shape == y.shape and x.dtype == y.dtype == torch.float64
                    assert torch.equal(x.isnan(), y.isnan())
                    assert torch.equal(x.isinf() & (x > 0), y.isinf() & (y > 0))
                    finite = x.isfinite()
                    gap = (x[finite] - y[finite]).abs() / x[finite].abs().clamp_min(1.0)
                    worst = max(worst, float(gap.max()) if gap.numel() else 0.0)
    assert worst < 1e-12


def test_native_bounds_hold_every_float32_output_in_the_box():
    """The native bounds hold what the float32 network computes (sampled points, corners)."""
    g = torch.Generator().manual_seed(1)
    first, trunk = random_split_mlp(g, 7, 3, [40, 24], 2)
    fixed = torch.randn(3, 1, 7, generator=g)
    low = torch.rand(3, 6, 3, generator=g) * 2 - 1
    high = low + torch.rand(3, 6, 3, generator=g) * torch.tensor([0.5, 0.05, 0.005]).repeat(2
                                                                                  ).reshape(1, 6, 1)
    lower, upper = split_mlp_bounds(first, trunk, fixed.double(), low, high, native=None)
    u = torch.rand(3, 6, 300, 3, generator=g)
    u[:, :, :8] = torch.cartesian_prod(*[torch.tensor([0.0, 1.0])] * 3)
    x = low.unsqueeze(2) + u * (high - low).unsqueeze(2)  # [3, 6, 300, 3]
    with torch.no_grad():
        y = trunk(first(fixed.unsqueeze(1), x)).double()  # [3, 6, 300, 2]
    assert (y >= lower.unsqueeze(2)).all() and (y <= upper.unsqueeze(2)).all()


def test_native_bounds_decline_what_they_do_not_cover():
    """native=True where the kernel does not apply (float64 networks, unbroadcast shapes) is
    a clear error; native=None computes those with PyTorch."""
    from torchrl_cpf.modules.native_first_round import native_library

    if native_library() is None:
        pytest.skip("no C compiler: the native kernel is not built")
    g = torch.Generator().manual_seed(2)
    first, trunk = random_split_mlp(g, 4, 2, [8], 1)
    fixed, low = torch.randn(2, 1, 4, dtype=torch.float64), torch.zeros(2, 3, 2)
    high = low + 0.1
    with pytest.raises(RuntimeError, match="native kernel does not apply"):
        split_mlp_bounds(first, trunk, fixed.expand(2, 3, 4), low, high, native=True)
    first64, trunk64 = first.double(), trunk.double()
    with pytest.raises(RuntimeError, match="native kernel does not apply"):
        split_mlp_bounds(first64, trunk64, fixed, low, high, native=True)
    eager = split_mlp_bounds(first64, trunk64, fixed, low, high, native=False)
    auto = split_mlp_bounds(first64, trunk64, fixed, low, high)
    assert all(torch.equal(a, b) for a, b in zip(eager, auto))


def test_native_bounds_skip_only_exact_zeros():
    """The kernel leaves out the inputs that are zero in a block of rows (ReLUs off on the
    whole box) only where every weight is finite: with most units off, and with an infinite
    weight (0 * inf is NaN), the bounds equal PyTorch's."""
    from torchrl_cpf.modules.native_first_round import native_library

    if native_library() is None:
        pytest.skip("no C compiler: the native kernel is not built")
    g = torch.Generator().manual_seed(4)
    first, trunk = random_split_mlp(g, 6, 3, [64, 48], 2)
    with torch.no_grad():
        first.bias.sub_(torch.rand(64, generator=g) * 3)  # most first-layer units off
    fixed = torch.randn(4, 1, 6, generator=g, dtype=torch.float64)
    low = torch.rand(4, 9, 3, generator=g) - 0.5
    high = low + 0.2
    for infinite in (False, True):
        if infinite:
            with torch.no_grad():
                trunk[1].weight[5, 7] = float("inf")
        eager = split_mlp_bounds(first, trunk, fixed, low, high, native=False)
        native = split_mlp_bounds(first, trunk, fixed, low, high, native=True)
        for x, y in zip(eager, native):
            assert torch.equal(x.isnan(), y.isnan()) and torch.equal(x.isinf(), y.isinf())
            finite = x.isfinite()
            assert torch.allclose(x[finite], y[finite], rtol=1e-12, atol=1e-15)


def test_native_bounds_follow_replaced_weights_and_decline_what_does_not_chain():
    """Weights replaced by ones of another shape (a stale out_features, a chain that does not
    fit) and boxes off the CPU: the native path computes as the layers do or leaves them to
    PyTorch (the review's reproducers: stale widths gave finite, unsound bounds)."""
    from torchrl_cpf.modules.native_first_round import native_library

    if native_library() is None:
        pytest.skip("no C compiler: the native kernel is not built")
    g = torch.Generator().manual_seed(5)
    first, trunk = random_split_mlp(g, 3, 2, [4], 1)
    with torch.no_grad():
        trunk[-1].weight = nn.Parameter(torch.randn(3, 4, generator=g))  # out_features stays 1
        trunk[-1].bias = nn.Parameter(torch.randn(3, generator=g))
    fixed, low = torch.randn(2, 1, 3, dtype=torch.float64, generator=g), torch.rand(2, 5, 2) - 0.5
    high = low + 0.3
    eager = split_mlp_bounds(first, trunk, fixed, low, high, native=False)
    auto = split_mlp_bounds(first, trunk, fixed, low, high)
    assert eager[0].shape == auto[0].shape == (2, 5, 3)
    assert all(torch.allclose(a, b, rtol=1e-12, atol=1e-15) for a, b in zip(eager, auto))
    with torch.no_grad():  # a hidden width that no longer chains: PyTorch's error
        trunk[-1].weight = nn.Parameter(torch.randn(3, 5, generator=g))
    with pytest.raises(RuntimeError):
        split_mlp_bounds(first, trunk, fixed, low, high)
    with pytest.raises(RuntimeError, match="native kernel does not apply"):
        split_mlp_bounds(first, trunk, fixed, low, high, native=True)
    first, trunk = random_split_mlp(g, 3, 2, [4], 1)
    meta = torch.empty(2, 5, 2, device="meta")
    for lower, upper, radius in ((low, meta, None), (low, high, torch.empty(2, 1, 3, device="meta"))):
        with pytest.raises(RuntimeError, match="native kernel does not apply"):
            split_mlp_bounds(first, trunk, fixed, lower, upper, fixed_radius=radius, native=True)
