"""GaussianPolicyNet and BEARActor: keys, exploration modes, sampling law, widths."""
from __future__ import annotations

import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cpf.modules.bear_actor import BEARActor
from torchrl_cpf.modules.gaussian_policy_net import GaussianPolicyNet


def make_actor(obs: int = 3, act: int = 2) -> BEARActor:
    torch.manual_seed(0)
    return BEARActor(GaussianPolicyNet(obs, act, (16, 16)))


def test_keys_and_deterministic_modes():
    actor = make_actor()
    assert actor.in_keys == ["observation"]
    assert actor.out_keys == ["loc", "scale", "action"]
    td = TensorDict({"observation": torch.randn(6, 3)}, [6])
    for mode in (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN):
        with set_exploration_type(mode):
            out = actor(td.clone())
        torch.testing.assert_close(out["action"], out["loc"].tanh())
        assert out["loc"].shape == out["scale"].shape == (6, 2)
    out = actor(td.clone())  # no exploration type set: tensordict's default, deterministic
    torch.testing.assert_close(out["action"], out["loc"].tanh())


def test_random_actions_follow_the_tanh_gaussian():
    actor = make_actor(obs=3, act=1)
    td = TensorDict({"observation": torch.randn(1, 3).expand(4000, 3)}, [4000])
    torch.manual_seed(1)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        out = actor(td)
    pre = torch.atanh(out["action"].clamp(-1 + 1e-6, 1 - 1e-6)).squeeze(-1).double().numpy()
    loc, scale = float(out["loc"][0]), float(out["scale"][0])
    result = stats.kstest(pre, "norm", args=(loc, scale))
    assert result.pvalue > 0.01, result


def test_log_std_bounds_and_errors():
    net = GaussianPolicyNet(3, 2, (8,))
    with torch.no_grad():
        net.head.bias[2:] = -100.0
    _, scale = net(torch.randn(4, 3))
    torch.testing.assert_close(scale, torch.full_like(scale, torch.e**-20))
    with pytest.raises(ValueError, match="observation has width 5"):
        net(torch.randn(4, 5))
    with pytest.raises(ValueError, match="log_std_bounds"):
        GaussianPolicyNet(3, 2, log_std_bounds=(1.0, 0.0))
    with pytest.raises(TypeError, match="GaussianPolicyNet"):
        BEARActor(torch.nn.Linear(3, 4))


def test_width_checks():
    actor = make_actor()
    actor.check_compatible(3, 2)
    with pytest.raises(ValueError, match="got observation width 60 and action width 2"):
        actor.check_compatible(60, 2)
    with pytest.raises(TypeError, match="observation_dim"):
        actor.check_compatible(3.0, 2)
    wide = make_actor(obs=4)
    with pytest.raises(ValueError, match="checkpoint has observation width 3 and action width 2"):
        wide.load_state_dict(actor.state_dict())
    same = make_actor()
    same.load_state_dict(actor.state_dict())  # matching widths load fine
