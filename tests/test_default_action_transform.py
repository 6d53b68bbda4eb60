from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, SerialEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from torchrl_cpf.envs.default_action_transform import DefaultActionTransform


class ActionEchoEnv(EnvBase):
    """Tiny env whose next observation is the action it received (so tests see what it got)."""

    def __init__(self, batch_size=(), low=-1.0, high=1.0):
        super().__init__(batch_size=torch.Size(batch_size))
        shape = (*self.batch_size, 2)
        self.observation_spec = Composite(observation=Unbounded(shape), shape=self.batch_size)
        self.action_spec = Bounded(low, high, shape)
        self.reward_spec = Unbounded((*self.batch_size, 1))
        self.received: list[torch.Tensor] = []

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        return TensorDict({"observation": torch.zeros(*self.batch_size, 2)}, self.batch_size)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict["action"].clone()
        self.received.append(action)
        return TensorDict(
            {
                "observation": action,
                "reward": torch.zeros(*self.batch_size, 1),
                "done": torch.zeros(*self.batch_size, 1, dtype=torch.bool),
                "terminated": torch.zeros(*self.batch_size, 1, dtype=torch.bool),
            },
            self.batch_size,
        )

    def _set_seed(self, seed):
        return seed


class FlaggingPolicy(torch.nn.Module):
    """Writes action 0.5 * (1, -1) and flags the steps/rows given by `pattern` as infeasible."""

    def __init__(self, pattern: torch.Tensor):
        super().__init__()
        self.pattern = pattern  # [T, *B] bool
        self.t = 0

    def forward(self, observation):
        flags = self.pattern[self.t % len(self.pattern)]
        self.t += 1
        action = torch.tensor([0.5, -0.5]).expand(*observation.shape[:-1], 2).clone()
        return action, flags.reshape(*observation.shape[:-1], 1)


def flagging_module(pattern):
    return TensorDictModule(
        FlaggingPolicy(pattern), ["observation"], ["action", ("cpf", "infeasible")]
    )


def test_replaces_exactly_the_infeasible_rows_in_a_batched_env():
    base = ActionEchoEnv(batch_size=(3,))
    transform = DefaultActionTransform(torch.tensor([0.0, -1.0]))
    env = TransformedEnv(base, transform)
    pattern = torch.tensor([[True, False, False], [False, False, False], [True, True, True], [False, True, False]])
    rollout = env.rollout(4, flagging_module(pattern))
    received = torch.stack(base.received)  # [T, B, 2] what the env actually got
    expected = torch.where(pattern.unsqueeze(-1), torch.tensor([0.0, -1.0]), torch.tensor([0.5, -0.5]))
    assert torch.equal(received, expected)
    assert transform.default_action_count == int(pattern.sum()) == 5
    assert transform.step_count == 12
    assert torch.equal(rollout["next", "cpf", "default_action_used"].squeeze(-1).T, pattern)
    # the rollout keeps the policy's own output under "action"
    assert torch.equal(rollout["action"], torch.tensor([0.5, -0.5]).expand(3, 4, 2))


def test_zeros_by_default_and_unbatched_env():
    base = ActionEchoEnv()
    env = TransformedEnv(base, DefaultActionTransform())
    pattern = torch.tensor([True, False, True])
    env.rollout(3, flagging_module(pattern))
    assert torch.equal(base.received[0], torch.zeros(2))
    assert torch.equal(base.received[1], torch.tensor([0.5, -0.5]))
    assert env.transform.default_action_count == 2
    assert torch.equal(env.transform.default_action, torch.zeros(2))


def test_without_the_flag_nothing_changes():
    base = ActionEchoEnv(batch_size=(2,))
    env = TransformedEnv(base, DefaultActionTransform(torch.tensor([0.0, 0.0])))
    policy = TensorDictModule(lambda obs: torch.full_like(obs, 0.25), ["observation"], ["action"])
    rollout = env.rollout(3, policy)
    assert all(torch.equal(a, torch.full((2, 2), 0.25)) for a in base.received)
    assert env.transform.default_action_count == 0 and env.transform.step_count == 6
    assert not rollout["next", "cpf", "default_action_used"].any()


def test_inv_leaves_the_callers_tensordict_unchanged():
    """``inv`` works on a copy of every level of the tensordict's structure (as TorchRL's
    ``Transform.inv``, whose ``TransformedEnv._step`` relies on it), made by ``select``: writes
    into what it returns, top-level or nested, and in place into its action, never reach the
    caller, with or without a flagged row, a ``"_step"`` mask, or a nested action key."""
    transform = DefaultActionTransform(torch.tensor([0.0, -1.0]))
    action = torch.tensor([[0.5, -0.5], [0.25, 0.75]])

    def root(flags, **extra):
        return TensorDict({"observation": torch.zeros(2, 2), "action": action.clone(),
                           "cpf": {"infeasible": torch.tensor(flags).reshape(2, 1)},
                           **extra}, [2])

    for flags, expected in (([False, False], action),
                            ([False, True], torch.tensor([[0.5, -0.5], [0.0, -1.0]]))):
        caller = root(flags, _step=torch.tensor([True, False]))
        out = transform.inv(caller)
        assert torch.equal(out["action"], expected)
        out["scratch"] = torch.ones(2)
        out["cpf", "scratch"] = torch.ones(2)
        out["action"].clamp_(-0.1, 0.1)
        out.pop("_step")
        assert set(caller.keys(True)) == {"observation", "action", "cpf", ("cpf", "infeasible"),
                                         "_step"}
        assert torch.equal(caller["action"], action)
    assert transform.default_action_count == 1 and transform.step_count == 4
    twin = transform.clone()  # a shallow copy keeps its own counts
    twin.reset_counters()
    assert transform.step_count == 4 and twin.step_count == 0

    nested = DefaultActionTransform(torch.tensor([0.0, -1.0]), action_key=("agent", "action"))
    td = TensorDict({"agent": {"action": action.clone()},
                     "cpf": {"infeasible": torch.tensor([[True], [False]])}}, [2])
    out = nested.inv(td)
    assert torch.equal(td["agent", "action"], action)
    assert torch.equal(out["agent", "action"], torch.tensor([[0.0, -1.0], [0.25, 0.75]]))


def test_specs_are_consistent():
    env = TransformedEnv(ActionEchoEnv(batch_size=(2,)), DefaultActionTransform())
    check_env_specs(env)
    assert env.observation_spec["cpf", "default_action_used"].shape == (2, 1)
    quiet = TransformedEnv(ActionEchoEnv(), DefaultActionTransform(flag_key=None))
    check_env_specs(quiet)
    assert ("cpf", "default_action_used") not in quiet.observation_spec.keys(True)


def test_serial_env_and_the_real_filter_reject_all():
    from torchrl_cpf.modules.cpf_filter import CPFFilter
    from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
    from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator

    base = SerialEnv(2, ActionEchoEnv)
    env = TransformedEnv(base, DefaultActionTransform(torch.tensor([-0.25, 0.0])))

    class GaussianHead(torch.nn.Module):
        def forward(self, observation):
            loc = torch.full_like(observation, 0.3)
            return loc, torch.full_like(loc, 0.4), torch.tanh(loc)

    actor = TensorDictModule(GaussianHead(), ["observation"], ["loc", "scale", "action"])
    torch.manual_seed(0)
    estimator = SafetyMarginEstimator(2, 2, safety_indices=[0, 1], hidden_sizes=[8])
    estimator.set_calibration_bias(math.inf)  # nothing is safe: the default action every step
    policy = TensorDictSequential(actor, CPFFilter(GaussianGridCandidates(2, step=0.2), estimator))
    with set_exploration_type(ExplorationType.RANDOM):
        rollout = env.rollout(3, policy)
    assert rollout["cpf", "infeasible"].all()
    assert torch.equal(rollout["next", "observation"], torch.tensor([-0.25, 0.0]).expand(2, 3, 2))
    assert env.transform.default_action_count == 6
    estimator.set_calibration_bias(-math.inf)  # everything is safe: never the default action
    env.transform.reset_counters()
    with set_exploration_type(ExplorationType.RANDOM):
        rollout = env.rollout(3, policy)
    assert not rollout["next", "cpf", "default_action_used"].any()
    assert env.transform.default_action_count == 0 and env.transform.step_count == 6


def test_error_default_action_outside_the_action_spec():
    with pytest.raises(ValueError, match=r"default_action \[2.0, 0.0\] is not in the environment's action spec"):
        TransformedEnv(ActionEchoEnv(), DefaultActionTransform(torch.tensor([2.0, 0.0])))
    with pytest.raises(ValueError, match=r"default_action \[0.0, 0.0\] is not in"):
        TransformedEnv(ActionEchoEnv(low=0.5, high=1.0), DefaultActionTransform())


def test_error_default_action_shape():
    with pytest.raises(ValueError, match=r"default_action of shape \(3,\) does not broadcast"):
        TransformedEnv(ActionEchoEnv(), DefaultActionTransform(torch.zeros(3)))
    with pytest.raises(ValueError, match="default_action must be a float vector"):
        DefaultActionTransform(torch.tensor(0.0))
    with pytest.raises(ValueError, match="default_action must be finite"):
        DefaultActionTransform(torch.tensor([float("nan"), 0.0]))


def test_error_infeasible_flag_shape():
    env = TransformedEnv(ActionEchoEnv(batch_size=(2,)), DefaultActionTransform())
    td = env.reset()
    td["action"] = torch.zeros(2, 2)
    td["cpf", "infeasible"] = torch.zeros(2, 2, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"\('cpf', 'infeasible'\) has shape \(2, 2\), expected \(2, 1\)"):
        env.step(td)


class FallbackPolicy(torch.nn.Module):
    """Action 0.5 * (1, -1); rows flagged by `pattern`; a per-row fallback action (-0.9, row/10)."""

    def __init__(self, pattern: torch.Tensor):
        super().__init__()
        self.inner = FlaggingPolicy(pattern)

    def forward(self, observation):
        action, flags = self.inner(observation)
        rows = torch.arange(action.shape[0], dtype=action.dtype) / 10
        fallback = torch.stack([torch.full_like(rows, -0.9), rows], -1)
        return action, flags, fallback


def test_fallback_key_replaces_infeasible_rows_by_the_per_row_action():
    base = ActionEchoEnv(batch_size=(3,))
    transform = DefaultActionTransform(fallback_key=("cpf", "least_unsafe_action"))
    env = TransformedEnv(base, transform)
    pattern = torch.tensor([[True, False, True], [False, False, False]])
    policy = TensorDictModule(
        FallbackPolicy(pattern),
        ["observation"],
        ["action", ("cpf", "infeasible"), ("cpf", "least_unsafe_action")],
    )
    env.rollout(2, policy)
    received = torch.stack(base.received)
    fallback = torch.tensor([[-0.9, 0.0], [-0.9, 0.1], [-0.9, 0.2]])
    expected = torch.where(pattern.unsqueeze(-1), fallback, torch.tensor([0.5, -0.5]))
    torch.testing.assert_close(received, expected)
    assert transform.default_action_count == 2
    # without the entry, the constant default action (zeros) is used
    base.received.clear()
    env.rollout(1, flagging_module(torch.tensor([[True, True, False]])))
    assert torch.equal(base.received[0][:2], torch.zeros(2, 2))


def test_error_fallback_shape():
    env = TransformedEnv(ActionEchoEnv(batch_size=(2,)), DefaultActionTransform(fallback_key="fb"))
    td = env.reset()
    td["action"] = torch.zeros(2, 2)
    td["cpf", "infeasible"] = torch.ones(2, 1, dtype=torch.bool)
    td["fb"] = torch.zeros(2, 3)
    with pytest.raises(ValueError, match="'fb' has shape"):
        env.step(td)
