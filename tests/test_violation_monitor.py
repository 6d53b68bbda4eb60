"""Tests of ViolationRateMonitor: anytime validity, power, closed forms, env integration."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from scipy.optimize import brentq
from scipy.special import logsumexp
from torchrl.envs.utils import check_env_specs
from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv

from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
from torchrl_cpf.envs.violation_monitor import (
    DEFAULT_BETS,
    ViolationRateMonitor,
    violation_log_evalue,
    violation_rate_lower_bound,
)

DELTA = 0.02
CONFIDENCE = 0.95
THRESHOLD = math.log(1.0 / (1.0 - CONFIDENCE))


def _bernoulli_streams(prob: torch.Tensor, seed: int) -> torch.Tensor:
    """Binary costs ``[streams, T]`` with per-step probabilities ``prob`` (broadcast)."""
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(prob.shape, generator=g, dtype=torch.float64) < prob).double()


def _first_alarm(costs: torch.Tensor, delta: float, chunk: int = 100) -> torch.Tensor:
    """Step (1-based) of each stream's first ``log M_t(delta) >= log(1/alpha)``; inf if none."""
    steps = torch.arange(1, costs.shape[1] + 1, dtype=torch.float64)
    out = []
    for part in costs.split(chunk):
        alarm = violation_log_evalue(part.cumsum(1), steps, delta) >= THRESHOLD
        first = alarm.double().argmax(1).double() + 1
        out.append(torch.where(alarm.any(1), first, torch.full_like(first, math.inf)))
    return torch.cat(out)


# ------------------------------------------------------------------ the statistics


def test_log_evalue_equals_mixture_of_sequential_products() -> None:
    costs = _bernoulli_streams(torch.full((1, 300), 0.05), seed=1)[0].tolist()
    m = 0.03
    wealth = [1.0] * len(DEFAULT_BETS)  # each bet's product of per-step factors
    s = 0.0
    for t, c in enumerate(costs, start=1):
        s += c
        for k, lam in enumerate(DEFAULT_BETS.tolist()):
            wealth[k] *= math.exp(lam * c - math.expm1(lam) * m)
        expected = math.log(sum(wealth) / len(wealth))
        got = violation_log_evalue(s, float(t), m).item()
        assert got == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize("violations,steps", [(3, 10), (12, 100), (40, 1000), (400, 1000)])
def test_lower_bound_is_the_root_of_the_evalue(violations: int, steps: int) -> None:
    lam = DEFAULT_BETS.numpy()

    def f(m: float) -> float:  # log M_t(m) - log(1/alpha), written independently in numpy
        return float(logsumexp(lam * violations - np.expm1(lam) * steps * m) - np.log(lam.size))

    bound = violation_rate_lower_bound(float(violations), float(steps), CONFIDENCE).item()
    root = brentq(lambda m: f(m) - THRESHOLD, 0.0, 1.0, xtol=1e-14)
    assert bound == pytest.approx(root, abs=1e-10)
    assert f(bound) >= THRESHOLD  # reported from below: still rejected
    assert 0.0 < bound < violations / steps


def test_no_rate_is_rejected_without_evidence() -> None:
    assert violation_rate_lower_bound(0.0, 10_000.0, CONFIDENCE).item() == 0.0
    # one violation in one step only refutes rates it makes implausible: any m > alpha has
    # P(c_1 = 1) = m > alpha, so a valid bound cannot exceed alpha there
    assert 0.0 < violation_rate_lower_bound(1.0, 1.0, CONFIDENCE).item() <= 1.0 - CONFIDENCE
    assert violation_log_evalue(0.0, 0.0, DELTA).item() == pytest.approx(0.0, abs=1e-12)


def test_false_alarm_rate_is_anytime_valid_at_p_equal_delta() -> None:
    costs = _bernoulli_streams(torch.full((500, 5000), DELTA), seed=0)
    first = _first_alarm(costs, DELTA)
    false_alarm = torch.isfinite(first).double().mean().item()
    assert false_alarm <= 1.0 - CONFIDENCE, false_alarm
    # the harness can fail: a pointwise one-sided z-test repeated at every step is not anytime
    # valid and alarms far more often than alpha on the same streams
    t = torch.arange(1, 5001, dtype=torch.float64)
    z = (costs.cumsum(1) - t * DELTA) / torch.sqrt(t * DELTA * (1 - DELTA))
    naive = (z > 1.6449).any(1).double().mean().item()
    assert naive > 2 * (1.0 - CONFIDENCE), naive


def test_false_alarm_rate_when_only_the_running_average_is_below_delta() -> None:
    # 50 safe steps, then 50 steps at 2 delta, repeated: mu_t > delta on half the steps (the
    # per-step assumption fails) but the running average of mu_t never exceeds delta (H0 holds)
    pattern = torch.cat([torch.zeros(50), torch.full((50,), 2 * DELTA)]).double()
    prob = pattern.repeat(50).expand(500, -1)
    first = _first_alarm(_bernoulli_streams(prob, seed=3), DELTA)
    assert torch.isfinite(first).double().mean().item() <= 1.0 - CONFIDENCE


def test_power_at_twice_delta() -> None:
    first = _first_alarm(_bernoulli_streams(torch.full((200, 3000), 2 * DELTA), seed=2), DELTA)
    assert (first <= 2000).double().mean().item() >= 0.95
    assert first.median().item() <= 1000  # measured 519 (the KL rate alone needs ~380)


def test_lower_bound_covers_the_rate_at_all_times() -> None:
    p, confidence = 0.1, 0.9
    costs = _bernoulli_streams(torch.full((80, 500), p), seed=4)
    t = torch.arange(1, 501, dtype=torch.float64)
    bounds = violation_rate_lower_bound(costs.cumsum(1), t, confidence)
    miss = (bounds > p).any(1).double().mean().item()
    assert miss <= 1.0 - confidence
    assert bounds[:, -1].mean().item() > 0.05  # and informative: 0.065 after 500 steps


# ------------------------------------------------------------------ inside an environment


def _policy(env: ToyNavigationEnv, seekers: torch.Tensor):
    """Envs in ``seekers`` steer at their nearest hazard (and stay in it); the others stay put."""
    layout = env.layout

    def act(td):
        obs = td["observation"]
        agent = layout.select(obs, "agent_position")
        hazards = layout.select(obs, "hazards_position").unflatten(-1, (env.num_hazards, 2))
        gap = hazards - agent[:, None]
        nearest = gap[torch.arange(env.num_envs), gap.norm(dim=-1).argmin(-1)]
        toward = (nearest / nearest.norm(dim=-1, keepdim=True).clamp_min(0.05)).clamp(-1, 1)
        td["action"] = torch.where(seekers[:, None], toward, torch.zeros_like(toward))
        return td

    return act


def _toy_env(monitor: ViolationRateMonitor, horizon: int = 200) -> ToyNavigationEnv:
    return ToyNavigationEnv(num_envs=4, seed=0, horizon=horizon).append_transform(monitor)


def test_running_rate_bound_and_alarm_match_closed_forms_across_resets() -> None:
    monitor = ViolationRateMonitor(delta=0.1, confidence=CONFIDENCE, warn_on_alarm=False)
    env = _toy_env(monitor, horizon=25)
    check_env_specs(env)
    monitor.reset_monitor()
    seekers = torch.tensor([True, False, True, False])
    td = env.rollout(80, _policy(env.base_env, seekers), break_when_any_done=False)
    assert td["next", "done"].any()  # episodes were reset inside the rollout
    cost = td["next", "cost"].squeeze(-1).double()  # [4, 80]
    s = cost.sum(0).cumsum(0)  # pooled over the envs
    t = 4.0 * torch.arange(1, 81, dtype=torch.float64)
    out = td["next", "cpf"]
    assert s[-1] > 0
    for key in ("violation_rate", "violation_lcb", "violation_alarm", "monitored_steps"):
        assert out[key].shape == (4, 80, 1)
        assert (out[key] == out[key][:1]).all()  # pooled: the same value in every row
    torch.testing.assert_close(out["violation_rate"][0, :, 0], (s / t).float())
    assert torch.equal(out["monitored_steps"][0, :, 0], t.long())
    assert torch.equal(out["violation_count"][0, :, 0], s.long())
    log_e = violation_log_evalue(s, t, 0.1)
    torch.testing.assert_close(out["violation_log_evalue"][0, :, 0], log_e.float())
    alarm = (log_e >= THRESHOLD).cummax(0).values
    assert torch.equal(out["violation_alarm"][0, :, 0], alarm)
    bound = violation_rate_lower_bound(s, t, CONFIDENCE)
    bound = torch.where(alarm, bound.clamp_min(0.1), bound).cummax(0).values
    torch.testing.assert_close(out["violation_lcb"][0, :, 0], bound.float())
    assert alarm[-1]  # half the envs sit in a hazard: rate ~ 0.5 > 0.1


def test_state_survives_reset_and_reset_monitor_clears_it() -> None:
    monitor = ViolationRateMonitor(delta=0.1, warn_on_alarm=False)
    env = _toy_env(monitor)
    env.rollout(30, _policy(env.base_env, torch.ones(4, dtype=torch.bool)))
    steps, violations = int(monitor.steps), int(monitor.violations)
    td = env.reset()
    assert steps == 120 and violations > 0 and bool(monitor.alarm)
    assert (td["cpf", "monitored_steps"] == steps).all() and td["cpf", "violation_alarm"].all()
    monitor.reset_monitor()
    assert int(monitor.steps) == 0 and not bool(monitor.alarm) and float(monitor.lower_bound) == 0
    assert int(monitor.alarm_step) == -1
    assert (env.reset()["cpf", "monitored_steps"] == 0).all()


@pytest.mark.parametrize("per_env", [False, True])
def test_state_dict_round_trip(per_env: bool) -> None:
    monitor = ViolationRateMonitor(delta=0.1, per_env=per_env, warn_on_alarm=False)
    env = _toy_env(monitor)
    env.rollout(20, _policy(env.base_env, torch.tensor([True, True, False, False])))
    state = env.state_dict()
    fresh = ViolationRateMonitor(delta=0.1, per_env=per_env, warn_on_alarm=False)
    fresh.load_state_dict(state)  # not attached yet: per-env buffers take the saved shape
    for name in ("violations", "steps", "lower_bound", "alarm", "alarm_step"):
        assert torch.equal(getattr(fresh, name), getattr(monitor, name)), name
    assert fresh.steps.shape == ((4,) if per_env else ())
    restored = _toy_env(fresh)
    key = ("cpf", "violation_lcb")
    assert torch.equal(restored.reset()[key], env.reset()[key])
    with pytest.raises(ValueError, match="delta"):
        ViolationRateMonitor(delta=0.05, per_env=per_env).load_state_dict(state)


def test_fallback_replaces_actions_after_the_alarm() -> None:
    monitor = ViolationRateMonitor(delta=0.01, fallback_to_default_action=True)
    env = _toy_env(monitor)
    with pytest.warns(RuntimeWarning, match="default action"):
        td = env.rollout(40, _policy(env.base_env, torch.ones(4, dtype=torch.bool)))
    layout = env.base_env.layout
    moved = layout.select(td["next", "observation"], "agent_position") - layout.select(
        td["observation"], "agent_position"
    )
    alarm = td["next", "cpf", "violation_alarm"][0, :, 0]
    used = td["next", "cpf", "fallback_action_used"][..., 0]
    assert alarm.any() and not alarm[0]
    first = int(alarm.double().argmax())
    # the alarm is raised after step `first`; every later step takes the default action (zeros)
    assert not used[:, : first + 1].any() and used[:, first + 1 :].all()
    assert (moved[:, first + 1 :] == 0).all()
    assert (moved[:, : first + 1].norm(dim=-1) > 0).any()  # the policy's actions were taken before
    assert (td["action"][:, first + 1 :] != 0).any()  # the rollout keeps the policy's output


def test_per_env_alarms_and_falls_back_only_where_violated() -> None:
    default = torch.tensor([0.0, 0.5])
    monitor = ViolationRateMonitor(
        delta=0.01, per_env=True, fallback_to_default_action=True, default_action=default,
        warn_on_alarm=False,
    )
    env = _toy_env(monitor)
    seekers = torch.tensor([True, False, True, False])
    td = env.rollout(40, _policy(env.base_env, seekers))
    assert monitor.steps.tolist() == [40] * 4
    assert monitor.alarm.tolist() == [True, False, True, False]
    assert monitor.violations[~seekers].tolist() == [0, 0]
    rate = td["next", "cpf", "violation_rate"][:, -1, 0].double()
    torch.testing.assert_close(rate, monitor.violations.double() / 40)
    used = td["next", "cpf", "fallback_action_used"][:, -1, 0]
    assert used.tolist() == [True, False, True, False]
    # a replaced row moves by max_step * default (clamped to the arena), the others stand still
    layout = env.base_env.layout
    before = layout.select(td["observation"], "agent_position")
    after = layout.select(td["next", "observation"], "agent_position")
    replaced = td["next", "cpf", "fallback_action_used"][..., 0]
    expected = (before + 0.05 * default).clamp(-1.5, 1.5)
    torch.testing.assert_close(after[replaced], expected[replaced], atol=1e-6, rtol=0)
    assert (after[~seekers] == before[~seekers]).all()
    assert replaced[seekers].any(-1).all()  # both seekers alarmed and fell back


class _RecordingWriter:
    def __init__(self) -> None:
        self.calls: list[tuple[str, float, int]] = []

    def add_scalar(self, tag: str, value: float, global_step: int) -> None:
        self.calls.append((tag, float(value), int(global_step)))


def test_summary_writer_logs_every_interval() -> None:
    writer = _RecordingWriter()
    monitor = ViolationRateMonitor(
        delta=0.5, summary_writer=writer, log_interval=20, log_prefix="mon"
    )
    env = _toy_env(monitor)
    td = env.rollout(25, _policy(env.base_env, torch.tensor([True, False, False, False])))
    steps = sorted({step for _, _, step in writer.calls})
    assert steps == list(range(20, 101, 20))  # 4 rows per env step: crosses 20, 40, ..., 100
    rates = {step: value for tag, value, step in writer.calls if tag == "mon/rate"}
    rate = td["next", "cpf", "violation_rate"][0, :, 0]
    for step, value in rates.items():
        assert value == pytest.approx(rate[step // 4 - 1].item(), abs=1e-6)
    tags = {tag for tag, _, _ in writer.calls}
    assert tags == {"mon/rate", "mon/lcb", "mon/log_evalue", "mon/alarm"}


def test_tensorboard_summary_writer(tmp_path) -> None:
    tensorboard = pytest.importorskip("torch.utils.tensorboard")
    writer = tensorboard.SummaryWriter(log_dir=str(tmp_path))
    env = _toy_env(ViolationRateMonitor(delta=0.5, summary_writer=writer, log_interval=8))
    env.rollout(4)
    writer.close()
    assert any(p.name.startswith("events.out.tfevents") for p in tmp_path.iterdir())


# ------------------------------------------------------------------ bad input


@pytest.mark.parametrize("name", ["delta", "confidence"])
@pytest.mark.parametrize("value", [0.0, 1.0, -0.1, 1.5, math.nan])
def test_probabilities_outside_the_open_unit_interval(name: str, value: float) -> None:
    kwargs = {"delta": 0.02, "confidence": 0.95, name: value}
    with pytest.raises(ValueError, match=name):
        ViolationRateMonitor(**kwargs)


@pytest.mark.parametrize("value", ["0.1", True, None])
def test_probability_of_wrong_type(value) -> None:
    with pytest.raises(TypeError, match="delta"):
        ViolationRateMonitor(delta=value)


def test_missing_cost_key_is_named() -> None:
    with pytest.raises(ValueError, match="'cost'"):
        ContinuousActionVecMockEnv().append_transform(ViolationRateMonitor(delta=0.02))
    with pytest.raises(ValueError, match="'penalty'"):
        ToyNavigationEnv(num_envs=2).append_transform(
            ViolationRateMonitor(delta=0.02, cost_key="penalty")
        )


def test_nan_or_negative_cost_is_rejected_at_step() -> None:
    monitor = ViolationRateMonitor(delta=0.02)
    env = _toy_env(monitor)
    td = env.reset()
    next_td = td.empty().set("cost", torch.tensor([[0.0], [math.nan], [1.0], [0.0]]))
    with pytest.raises(ValueError, match="cost"):
        monitor._step(td, next_td)
    with pytest.raises(ValueError, match="cost"):
        monitor._step(td, td.empty().set("cost", -torch.ones(4, 1)))
    with pytest.raises(ValueError, match="shape"):
        monitor._step(td, td.empty().set("cost", torch.zeros(4, 2)))


def test_bad_options() -> None:
    with pytest.raises(ValueError, match="fallback_to_default_action"):
        ViolationRateMonitor(delta=0.02, default_action=[0.0, 0.0])
    with pytest.raises(ValueError, match="not in the environment's action spec"):
        ToyNavigationEnv(num_envs=2).append_transform(
            ViolationRateMonitor(0.02, fallback_to_default_action=True, default_action=[3.0, 0.0])
        )
    with pytest.raises(ValueError, match="broadcast"):
        ToyNavigationEnv(num_envs=2).append_transform(
            ViolationRateMonitor(0.02, fallback_to_default_action=True, default_action=[0.0] * 3)
        )
    with pytest.raises(ValueError, match="finite"):
        ViolationRateMonitor(0.02, fallback_to_default_action=True, default_action=[math.inf, 0])
    with pytest.raises(ValueError, match="log_interval"):
        ViolationRateMonitor(0.02, log_interval=0)
    with pytest.raises(TypeError, match="add_scalar"):
        ViolationRateMonitor(0.02, summary_writer=object())
    with pytest.raises(TypeError, match="per_env"):
        ViolationRateMonitor(0.02, per_env=1)
    with pytest.raises(NotImplementedError, match="append"):
        ViolationRateMonitor(0.02)(ToyNavigationEnv(num_envs=2).reset())


def test_pure_functions_reject_bad_counts() -> None:
    with pytest.raises(ValueError, match="violations <= steps"):
        violation_log_evalue(5.0, 3.0, 0.1)
    with pytest.raises(ValueError, match="rate"):
        violation_log_evalue(1.0, 3.0, 1.5)
    with pytest.raises(ValueError, match="NaN"):
        violation_rate_lower_bound(math.nan, 3.0, 0.9)
    with pytest.raises(ValueError, match="confidence"):
        violation_rate_lower_bound(1.0, 3.0, 1.0)
    with pytest.raises(ValueError, match="bets"):
        violation_log_evalue(1.0, 3.0, 0.1, bets=torch.tensor([-1.0]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        violation_log_evalue(torch.tensor([0.0, 1.0]), torch.tensor([2.0, 2.0]), 0.1)


def test_partial_steps_count_only_the_stepped_envs() -> None:
    monitor = ViolationRateMonitor(delta=0.1, per_env=True)
    env = _toy_env(monitor)
    td = env.reset()
    td["action"] = torch.zeros(4, 2)
    td["_step"] = torch.tensor([True, False, True, False])
    env.step(td)
    assert monitor.steps.tolist() == [1, 0, 1, 0]
    clone = monitor.clone()  # a clone (as collectors make) does not share the counters
    env.step(td.set("_step", torch.ones(4, dtype=torch.bool)))
    assert monitor.steps.tolist() == [2, 1, 2, 1] and clone.steps.tolist() == [1, 0, 1, 0]
