"""SubEnvInputSelection: a SerialEnv step hands its sub-envs only their input keys, with the
same outputs as TorchRL's SerialEnv."""
from __future__ import annotations

from functools import partial as bind

import torch
from torchrl.envs import SerialEnv
from torchrl.envs.utils import step_mdp

from torchrl_cpf.envs import ThreadKeepingSerialEnv
from torchrl_cpf.envs.safety_goal_env import SafetyGoalEnv


class _RecordingGoalEnv(SafetyGoalEnv):
    """PointGoal1, recording the keys of every tensordict it is stepped with."""

    seen: list = []

    def _step(self, tensordict):
        type(self).seen.append(set(tensordict.keys(True, True)))
        return super()._step(tensordict)


def _stepped(cls: type, partial: bool = False):
    _RecordingGoalEnv.seen = []
    env = cls(3, [bind(_RecordingGoalEnv, "PointGoal1", seed=i) for i in range(3)])
    td = env.reset()
    outs = []
    generator = torch.Generator().manual_seed(1)
    for _ in range(4):
        td["action"] = torch.rand(3, 2, generator=generator) * 2 - 1
        td["diagnostic"] = torch.ones(3, 1)  # a policy output no sub-env reads
        if partial:
            td["_step"] = torch.tensor([True, False, True])
        td = env.step(td)
        outs.append(td.exclude("_step").clone())
        td = step_mdp(td)
    env.close()
    return outs, _RecordingGoalEnv.seen


def _assert_equal(ours: list, theirs: list) -> None:
    assert len(ours) == len(theirs) == 4
    for a, b in zip(ours, theirs):
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for key in b.keys(True, True):
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)


def test_the_sub_envs_see_only_their_input_keys():
    _, seen = _stepped(ThreadKeepingSerialEnv)
    assert seen and all("diagnostic" not in keys for keys in seen)
    assert all("action" in keys for keys in seen)
    _, plain = _stepped(SerialEnv)  # TorchRL's SerialEnv hands them everything
    assert all("diagnostic" in keys for keys in plain)


def test_the_step_outputs_equal_torchrls_serial_env():
    ours, _ = _stepped(ThreadKeepingSerialEnv)
    theirs, _ = _stepped(SerialEnv)
    _assert_equal(ours, theirs)


def test_a_partial_step_goes_through_unchanged():
    """With a ``"_step"`` mask the placeholders of the rows not stepped copy the input's other
    keys, so nothing is selected: the same result as TorchRL's."""
    ours, seen = _stepped(ThreadKeepingSerialEnv, partial=True)
    theirs, _ = _stepped(SerialEnv, partial=True)
    _assert_equal(ours, theirs)
    assert len(seen) == 8  # two of the three rows stepped, four times
