from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from torchrl_cpf.modules.safety_margin_estimator import (
    HAZARD_ENTRY_CLOSENESS,
    SafetyMarginEstimator,
)


def make_estimator(**kwargs) -> SafetyMarginEstimator:
    torch.manual_seed(0)
    defaults = dict(obs_dim=7, action_dim=2, safety_indices=[4, 5, 6], hidden_sizes=[32, 16])
    defaults.update(kwargs)
    return SafetyMarginEstimator(**defaults)


def concat_reference(estimator: SafetyMarginEstimator, observation, action) -> torch.Tensor:
    """Independent evaluation: one Linear on cat([s, a]) followed by the rest of the MLP."""
    net = estimator.module
    weight = torch.cat(list(net.first_layer.weights), dim=1)
    hidden = torch.cat([observation, action], dim=-1) @ weight.T + net.first_layer.bias
    return net.trunk(hidden)


def test_hazard_entry_closeness_from_lidar_geometry():
    assert HAZARD_ENTRY_CLOSENESS == pytest.approx(2.8 / 3.0)
    assert SafetyMarginEstimator.lidar_entry_closeness(0.5, 2.0) == pytest.approx(0.75)
    assert SafetyMarginEstimator.lidar_entry_closeness(3.0, 2.0) == 0.0
    with pytest.raises(ValueError, match="lidar_max_dist"):
        SafetyMarginEstimator.lidar_entry_closeness(0.2, 0.0)


def test_output_shapes_batched_and_unbatched():
    estimator = make_estimator()
    td = TensorDict({"observation": torch.randn(4, 3, 7), "action": torch.rand(4, 3, 2)}, [4, 3])
    estimator(td)
    assert td["safety_margins"].shape == (4, 3, 3)
    assert td["unsafe_logit"].shape == (4, 3, 1)
    assert td["predicted_unsafe"].shape == (4, 3, 1)
    assert td["predicted_unsafe"].dtype == torch.bool
    single = estimator(TensorDict({"observation": torch.randn(7), "action": torch.rand(2)}, []))
    assert single["safety_margins"].shape == (3,) and single["unsafe_logit"].shape == (1,)


def test_forward_matches_concatenated_first_layer():
    estimator = make_estimator()
    observation, action = torch.randn(50, 7), torch.rand(50, 2) * 2 - 1
    td = estimator(TensorDict({"observation": observation, "action": action}, [50]))
    torch.testing.assert_close(td["safety_margins"], concat_reference(estimator, observation, action))


def test_initialisation_equals_a_joint_linear_layer_distribution():
    # The split layer is initialised as one nn.Linear on [s, a]: weights within +-1/sqrt(fan_in).
    estimator = make_estimator(obs_dim=60, action_dim=2, safety_indices=list(range(16)))
    bound = 1.0 / math.sqrt(62)
    obs_weight, action_weight = estimator.module.first_layer.weights
    assert obs_weight.shape == (32, 60) and action_weight.shape == (32, 2)
    assert action_weight.abs().max() <= bound and obs_weight.abs().max() <= bound
    assert action_weight.abs().max() > 0.3 * bound


def test_candidate_path_equals_naive_path():
    estimator = make_estimator()
    observation = torch.randn(5, 7)
    candidates = torch.rand(5, 300, 2) * 2 - 1
    fast = estimator.margins_for_candidates(observation, candidates)
    naive = estimator.predict_margins(observation.unsqueeze(1).expand(5, 300, 7), candidates)
    reference = concat_reference(estimator, observation.unsqueeze(1).expand(5, 300, 7), candidates)
    assert fast.shape == (5, 300, 3)
    torch.testing.assert_close(fast, naive, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast, reference, rtol=1e-5, atol=1e-6)
    logit = estimator.unsafe_logit_for_candidates(observation, candidates)
    torch.testing.assert_close(logit, naive.max(-1).values, rtol=1e-5, atol=1e-6)
    # unbatched state
    one = estimator.margins_for_candidates(observation[0], candidates[0])
    torch.testing.assert_close(one, fast[0], rtol=1e-5, atol=1e-6)


def test_unsafe_logit_is_max_or_logsumexp():
    observation, action = torch.randn(20, 7), torch.rand(20, 2)
    est_max = make_estimator()
    td = est_max(TensorDict({"observation": observation, "action": action}, [20]))
    torch.testing.assert_close(td["unsafe_logit"][:, 0], td["safety_margins"].max(-1).values)
    est_lse = make_estimator(output_mode="logsumexp", temperature=0.25)
    td2 = est_lse(TensorDict({"observation": observation, "action": action}, [20]))
    z = td2["safety_margins"]
    expected = 0.25 * torch.log(torch.exp(z / 0.25).sum(-1))
    torch.testing.assert_close(td2["unsafe_logit"][:, 0], expected)
    assert bool((td2["unsafe_logit"][:, 0] >= z.max(-1).values - 1e-6).all())


@pytest.mark.parametrize("bias", [0.0, -0.3, 0.2, math.inf, -math.inf])
def test_calibration_bias_semantics(bias):
    estimator = make_estimator()
    estimator.set_calibration_bias(bias)
    observation, action = torch.randn(200, 7), torch.rand(200, 2) * 2 - 1
    td = estimator(TensorDict({"observation": observation, "action": action}, [200]))
    d = td["unsafe_logit"]
    assert bool((td["predicted_unsafe"] == (d + bias > 0)).all())
    candidates = torch.rand(200, 10, 2) * 2 - 1
    decisions = estimator.predicted_unsafe_for_candidates(observation, candidates)
    logit = estimator.unsafe_logit_for_candidates(observation, candidates)
    assert bool((decisions == (logit + bias > 0)).all())
    if bias == math.inf:
        assert bool(decisions.all())
    if bias == -math.inf:
        assert not bool(decisions.any())


def test_unsafe_logit_has_no_bias():
    estimator = make_estimator()
    td = TensorDict({"observation": torch.randn(10, 7), "action": torch.rand(10, 2)}, [10])
    raw = estimator(td.clone())["unsafe_logit"]
    estimator.set_calibration_bias(5.0)
    torch.testing.assert_close(estimator(td.clone())["unsafe_logit"], raw)


def test_bias_is_a_saved_float32_buffer():
    estimator = make_estimator()
    assert estimator.calibration_bias.dtype == torch.float32 and estimator.calibration_bias.shape == ()
    estimator.set_calibration_bias(math.inf)
    state = estimator.state_dict()
    assert "calibration_bias" in state and "safety_indices" in state
    other = make_estimator()
    other.load_state_dict(state)
    assert other.calibration_bias.item() == math.inf
    estimator.calibration_bias.fill_(-0.5)  # in-place writes (as a calibrator would) work too
    assert estimator.state_dict()["calibration_bias"].item() == -0.5


def test_target_margins():
    estimator = make_estimator(margins=[0.9, 0.8, 0.7])
    next_observation = torch.rand(6, 7)
    expected = next_observation[:, [4, 5, 6]] - torch.tensor([0.9, 0.8, 0.7])
    torch.testing.assert_close(estimator.target_margins(next_observation), expected)
    scalar = make_estimator()
    torch.testing.assert_close(
        scalar.target_margins(next_observation), next_observation[:, 4:] - HAZARD_ENTRY_CLOSENESS
    )


def test_functional_call_and_sequential_composition():
    estimator = make_estimator()
    params = TensorDict.from_module(estimator)
    td = TensorDict({"observation": torch.randn(3, 7), "action": torch.rand(3, 2)}, [3])
    with params.to_module(estimator):
        out = estimator(td.clone())
    torch.testing.assert_close(out["safety_margins"], estimator(td.clone())["safety_margins"])
    actor = TensorDictModule(nn.Linear(7, 2), ["observation"], ["action"])
    seq = TensorDictSequential(actor, estimator)
    result = seq(TensorDict({"observation": torch.randn(3, 7)}, [3]))
    assert result["predicted_unsafe"].shape == (3, 1)


def test_error_observation_width_names_expected_and_got():
    estimator = make_estimator()
    td = TensorDict({"observation": torch.randn(3, 9), "action": torch.rand(3, 2)}, [3])
    with pytest.raises(ValueError, match=r"observation must have last dimension 7.*\(3, 9\)"):
        estimator(td)
    with pytest.raises(ValueError, match=r"observation must have last dimension 7"):
        estimator.margins_for_candidates(torch.randn(3, 8), torch.rand(3, 5, 2))


def test_error_action_width():
    estimator = make_estimator()
    td = TensorDict({"observation": torch.randn(3, 7), "action": torch.rand(3, 3)}, [3])
    with pytest.raises(ValueError, match=r"action must have last dimension 2.*\(3, 3\)"):
        estimator(td)
    with pytest.raises(ValueError, match=r"action must have last dimension 2"):
        estimator.margins_for_candidates(torch.randn(3, 7), torch.rand(3, 5, 1))


def test_error_nan_observation():
    estimator = make_estimator()
    observation = torch.randn(3, 7)
    observation[1, 2] = float("nan")
    with pytest.raises(ValueError, match=r"observation contains non-finite values \(nan at index \(1, 2\)"):
        estimator(TensorDict({"observation": observation, "action": torch.rand(3, 2)}, [3]))
    with pytest.raises(ValueError, match="observation contains non-finite"):
        estimator.margins_for_candidates(observation, torch.rand(3, 4, 2))
    with pytest.raises(ValueError, match="next_observation contains non-finite"):
        estimator.target_margins(observation)


def test_error_candidate_batch_mismatch():
    estimator = make_estimator()
    with pytest.raises(ValueError, match=r"batch shape \(3,\) must equal the candidates' batch shape \(4,\)"):
        estimator.margins_for_candidates(torch.randn(3, 7), torch.rand(4, 5, 2))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(safety_indices=[]), "safety_indices must be a non-empty"),
        (dict(safety_indices=[1.5]), "safety_indices must be a non-empty"),
        (dict(safety_indices=[3, 7]), r"safety_indices must lie in \[0, obs_dim=7\), got \[3, 7\]"),
        (dict(margins=[0.9, 0.9]), r"one value per safety index \(n_h=3\), got shape \(2,\)"),
        (dict(heads="mean"), "heads must be one of"),
        (dict(heads="max", component_sizes=[2, 2]), r"summing to the number of safety indices \(3\)"),
        (dict(heads="max", component_sizes=[3, 0]), "component_sizes must be positive ints"),
        (dict(margins=float("nan")), "margins must be finite"),
        (dict(hidden_sizes=[]), "hidden_sizes must be a non-empty"),
        (dict(hidden_sizes=[8, 0]), "hidden_sizes must be a non-empty"),
        (dict(output_mode="mean"), "output_mode must be one of"),
        (dict(temperature=0.0), "temperature must be a positive finite number, got 0.0"),
        (dict(obs_dim=0), "obs_dim must be a positive int, got 0"),
        (dict(action_dim=2.0), "action_dim must be a positive int, got 2.0"),
    ],
)
def test_constructor_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_estimator(**kwargs)


def test_error_nan_bias():
    estimator = make_estimator()
    with pytest.raises(ValueError, match="calibration bias must be a single non-NaN number, got nan"):
        estimator.set_calibration_bias(float("nan"))


def test_residual_adds_the_current_margins():
    estimator = make_estimator(residual=True, margins=0.25)
    plain = make_estimator(residual=False, margins=0.25)  # same seed: same weights
    observation, action = torch.randn(40, 7), torch.rand(40, 2) * 2 - 1
    current = observation[:, [4, 5, 6]] - 0.25
    torch.testing.assert_close(
        estimator.predict_margins(observation, action),
        plain.predict_margins(observation, action) + current,
    )
    candidates = torch.rand(40, 9, 2) * 2 - 1
    torch.testing.assert_close(
        estimator.margins_for_candidates(observation, candidates),
        estimator.predict_margins(observation.unsqueeze(1).expand(40, 9, 7), candidates),
        rtol=1e-5, atol=1e-6,
    )
    with torch.no_grad():  # a zero head predicts "no change": d = max_h o_h(s) - m
        estimator.module.trunk[-1].weight.zero_()
        estimator.module.trunk[-1].bias.zero_()
    torch.testing.assert_close(
        estimator(TensorDict({"observation": observation, "action": action}, [40]))[
            "unsafe_logit"
        ][:, 0],
        current.max(-1).values,
    )


@pytest.mark.parametrize("kwargs", [
    dict(),
    dict(residual=True, max_change=0.3),
    dict(residual=True, heads="max"),
    dict(residual=True, heads="bins_and_max", component_sizes=[1, 2], max_change=0.5),
])
def test_prepared_states_give_the_kernels_numbers(kwargs):
    """The per-state parts computed once and reused give exactly the plain kernel's ``d``."""
    estimator = make_estimator(**kwargs)
    estimator.fit_input_normalization(torch.randn(200, 7) * 3 + 1)
    observation, candidates = torch.randn(6, 7), torch.rand(6, 11, 2) * 2 - 1
    prepared = estimator.prepare_candidate_states(observation)
    assert (prepared[1] is None) == (not estimator.residual)
    with torch.no_grad():
        plain = estimator.unchecked_unsafe_logit_for_candidates(observation, candidates)
        for _ in range(2):  # reused: nothing in the parts is consumed
            reused = estimator.unchecked_unsafe_logit_for_prepared(prepared, candidates)
            assert torch.equal(reused, plain)
    torch.testing.assert_close(  # and against the independent one-Linear evaluation
        estimator.predict_margins(observation.unsqueeze(1).expand(6, 11, 7), candidates)
        .max(-1).values, plain, rtol=1e-5, atol=1e-5)


def test_one_max_head_is_the_components_maximum():
    """``heads="max"`` with one component: the head's current margin is the maximum of the
    safety components minus the threshold (the shortcut past the split)."""
    estimator = make_estimator(residual=True, heads="max", margins=0.25)
    observation = torch.randn(30, 7)
    expected = (observation[:, [4, 5, 6]] - 0.25).max(-1, keepdim=True).values
    assert torch.equal(estimator._current_margins(observation), expected)
    assert torch.equal(estimator.target_margins(observation), expected)


def test_input_normalization_equals_folded_first_layer_weights():
    estimator = make_estimator()
    data = torch.randn(500, 7) * torch.tensor([1.0, 10.0, 0.1, 3.0, 1.0, 1.0, 1.0]) + 4.0
    data[:, 2] = 9.81  # a constant sensor
    reference = make_estimator()
    estimator.fit_input_normalization(data)
    loc, scale = data.double().mean(0), data.double().std(0).clamp_min(1e-3)
    torch.testing.assert_close(estimator.module.observation_loc, loc.float())
    torch.testing.assert_close(estimator.module.observation_scale, scale.float())
    with torch.no_grad():  # W_s (s - loc) / scale + b = (W_s / scale) s + (b - W_s loc / scale)
        w_s = reference.module.first_layer.weights[0]
        folded = w_s / scale.float()
        reference.module.first_layer.bias.sub_(folded @ loc.float())
        w_s.copy_(folded)
    observation, action = data[:30], torch.rand(30, 2) * 2 - 1
    torch.testing.assert_close(
        estimator.predict_margins(observation, action),
        reference.predict_margins(observation, action), rtol=1e-3, atol=2e-3,
    )
    candidates = torch.rand(30, 5, 2) * 2 - 1
    torch.testing.assert_close(
        estimator.margins_for_candidates(observation, candidates),
        reference.margins_for_candidates(observation, candidates), rtol=1e-3, atol=2e-3,
    )
    state = estimator.state_dict()
    assert "module.observation_loc" in state and "module.observation_scale" in state


def test_error_input_normalization_bad_data():
    estimator = make_estimator()
    with pytest.raises(ValueError, match="at least 2 observations"):
        estimator.fit_input_normalization(torch.zeros(1, 7))
    with pytest.raises(ValueError, match="last dimension 7"):
        estimator.fit_input_normalization(torch.zeros(10, 6))
    bad = torch.zeros(10, 7)
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        estimator.fit_input_normalization(bad)


@pytest.mark.parametrize("heads", ["bins", "max", "bins_and_max"])
def test_component_max_heads_targets_and_residual(heads):
    # Two components: indices [2, 3] and [4, 5, 6]; per-index margins.
    margins = torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5])
    est = make_estimator(safety_indices=[2, 3, 4, 5, 6], margins=margins, heads=heads,
                         component_sizes=[2, 3], residual=True)
    nxt = torch.rand(30, 7)
    bins = nxt[:, 2:] - margins
    maxima = torch.stack([bins[:, :2].max(-1).values, bins[:, 2:].max(-1).values], -1)
    expected = {"bins": bins, "max": maxima, "bins_and_max": torch.cat([bins, maxima], -1)}[heads]
    assert est.num_heads == expected.shape[-1]
    torch.testing.assert_close(est.target_margins(nxt), expected)
    # The target d = max over heads is the same in every mode.
    torch.testing.assert_close(est.target_margins(nxt).max(-1).values, bins.max(-1).values)
    with torch.no_grad():  # a zero network predicts "no change": the current heads' margins
        est.module.trunk[-1].weight.zero_()
        est.module.trunk[-1].bias.zero_()
    obs, action = torch.rand(30, 7), torch.rand(30, 2)
    torch.testing.assert_close(est.predict_margins(obs, action), est.target_margins(obs))
    candidates = torch.rand(30, 4, 2)
    assert est.margins_for_candidates(obs, candidates).shape == (30, 4, est.num_heads)


def test_component_max_heads_interval_bound_holds():
    est = make_estimator(safety_indices=[4, 5, 6], heads="bins_and_max", residual=True)
    obs = torch.rand(5, 7)
    low = torch.rand(5, 3, 2) - 1.0
    high = low + 0.5
    bound = est.unsafe_logit_lower_bound(obs, low, high)
    points = low.unsqueeze(-2) + torch.rand(5, 3, 50, 2) * 0.5
    values = est.unsafe_logit_for_candidates(
        obs.unsqueeze(1).expand(5, 3, 7), points
    )
    assert bool((values >= bound.unsqueeze(-1) - 1e-5).all())


def test_max_change_bounds_every_predicted_change():
    est = make_estimator(residual=True, heads="bins_and_max", max_change=0.02)
    with torch.no_grad():  # a large last layer: the unbounded change would be far above 0.02
        est.module.trunk[-1].weight.mul_(100.0)
    observation, action = torch.randn(200, 7), torch.rand(200, 2) * 2 - 1
    change = est.predict_margins(observation, action) - est.target_margins(observation)
    assert float(change.abs().max()) <= 0.02 + 1e-6  # float32 rounding of (o + r) - o
    assert float(change.abs().max()) > 0.015  # the bound is reached, not a no-op
    candidates = torch.rand(200, 5, 2) * 2 - 1
    torch.testing.assert_close(
        est.margins_for_candidates(observation, candidates),
        est.predict_margins(observation.unsqueeze(1).expand(200, 5, 7), candidates),
        rtol=1e-5, atol=1e-6,
    )
    # The interval bound still bounds the (bounded) function from below.
    low = torch.full((200, 1, 2), -1.0)
    bound = est.unsafe_logit_lower_bound(observation, low, -low)
    assert bool((est.unsafe_logit_for_candidates(observation, candidates) >= bound - 1e-6).all())


def test_max_change_state_dict_round_trip_and_fit():
    est = make_estimator(residual=True, heads="max")
    s = torch.rand(50, 7)
    s_next = s + 0.01 * torch.randn(50, 7)
    fitted = est.fit_max_change(s, s_next, factor=1.5)
    brute = max(abs(float(s_next[i, 4:].max() - s[i, 4:].max())) for i in range(50)) * 1.5
    assert fitted == pytest.approx(brute, rel=1e-6)
    copy = make_estimator(residual=True, heads="max")
    assert math.isinf(float(copy.max_change))
    copy.load_state_dict(est.state_dict())
    assert float(copy.max_change) == pytest.approx(brute, rel=1e-6)


@pytest.mark.parametrize(
    "kwargs, value, match",
    [
        (dict(residual=False), 0.1, "needs residual=True"),
        (dict(residual=True), 0.0, r"max_change must be > 0 \(or inf\), got 0.0"),
        (dict(residual=True), float("nan"), "max_change must be > 0"),
    ],
)
def test_max_change_errors(kwargs, value, match):
    with pytest.raises(ValueError, match=match):
        make_estimator(max_change=value, **kwargs)


def test_fit_max_change_errors():
    est = make_estimator(residual=True)
    s = torch.rand(4, 7)
    with pytest.raises(ValueError, match="never change"):
        est.fit_max_change(s, s)
    with pytest.raises(ValueError, match="factor must be a positive finite number"):
        est.fit_max_change(s, s + 0.1, factor=0)
