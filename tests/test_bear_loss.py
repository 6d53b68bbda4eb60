"""BEARLoss and BEARL: keys, call styles, gradient isolation, dual variable, learning, checkpoints."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate

from torchrl_cpf.modules.bear_actor import BEARActor
from torchrl_cpf.modules.conditional_vae import ConditionalVAE
from torchrl_cpf.modules.gaussian_policy_net import GaussianPolicyNet
from torchrl_cpf.modules.q_value_ensemble import QValueEnsemble
from torchrl_cpf.objectives.bear_loss import BEARLoss
from torchrl_cpf.objectives.per_step_cost_threshold import per_step_cost_threshold

OBS, ACT = 5, 2
# torchrl warns when a loss with target parameters runs without a target updater; several tests
# call the loss without one on purpose
pytestmark = [
    pytest.mark.filterwarnings("ignore:No target network updater"),
    pytest.mark.usefixtures("one_thread"),  # tests/conftest.py
]

SMALL = dict(hidden_sizes=(16, 16), vae_hidden_size=16)


def make_loss(lagrangian: bool = False, seed: int = 0, **kwargs) -> BEARLoss:
    torch.manual_seed(seed)
    return BEARLoss.make(OBS, ACT, lagrangian=lagrangian, **{**SMALL, **kwargs})


def make_batch(n: int = 12, seed: int = 1) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(n, OBS, generator=g),
            "action": torch.rand(n, ACT, generator=g) * 2 - 1,
            ("next", "observation"): torch.randn(n, OBS, generator=g),
            ("next", "reward"): torch.randn(n, 1, generator=g),
            ("next", "terminated"): torch.rand(n, 1, generator=g) < 0.2,
            ("next", "cost"): (torch.rand(n, 1, generator=g) < 0.3).float(),
        },
        [n],
    )


def grads_by_network(loss: BEARLoss) -> set[str]:
    return {
        name.split("_params.")[0]
        for name, p in loss.named_parameters()
        if p.grad is not None and p.grad.abs().sum() > 0
    }


def test_keys_and_set_keys():
    loss = make_loss(lagrangian=True)
    assert loss.out_keys == [
        "loss_actor",
        "loss_qvalue",
        "loss_vae",
        "loss_alpha",
        "loss_cost_qvalue",
    ]
    torch.manual_seed(2)
    reference = loss(make_batch())
    loss.set_keys(reward="r", terminated="term")
    assert ("next", "r") in loss.in_keys and ("next", "term") in loss.in_keys
    data = make_batch()
    data.rename_key_(("next", "reward"), ("next", "r"))
    data.rename_key_(("next", "terminated"), ("next", "term"))
    torch.manual_seed(2)
    out = loss(data)
    for key in loss.out_keys:
        torch.testing.assert_close(out[key], reference[key])
    with pytest.raises(ValueError, match="bogus"):
        loss.set_keys(bogus="x")


def test_tensordict_and_kwargs_calls_agree():
    loss = make_loss()
    data = make_batch()
    torch.manual_seed(4)
    out = loss(data)
    torch.manual_seed(4)
    values = loss(
        observation=data["observation"],
        action=data["action"],
        next_observation=data["next", "observation"],
        next_reward=data["next", "reward"],
        next_terminated=data["next", "terminated"],
    )
    for key, value in zip(loss.out_keys, values):
        torch.testing.assert_close(value, out[key])


@pytest.mark.parametrize(
    "term, network",
    [
        ("loss_vae", "vae_network"),
        ("loss_qvalue", "qvalue_network"),
        ("loss_cost_qvalue", "cost_qvalue_network"),
        ("loss_actor", "policy_network"),
        ("loss_alpha", "log_alpha"),
    ],
)
def test_gradient_isolation(term, network):
    loss = make_loss(lagrangian=True)
    with torch.no_grad():
        loss.log_alpha.fill_(0.5)
    loss(make_batch())[term].backward()
    assert grads_by_network(loss) == {network}


def test_dual_variable_gradient_is_osrl_ascent_step_and_respects_the_box():
    loss = make_loss(mmd_threshold=0.05)
    data = make_batch()
    for start, expect_grad in ((0.0, True), (6.0, None), (-6.0, None)):
        loss.zero_grad(set_to_none=True)
        with torch.no_grad():
            loss.log_alpha.fill_(start)
        torch.manual_seed(0)
        out = loss(data)
        violation = float(out["mmd"]) - 0.05
        out["loss_alpha"].backward()
        grad = float(loss.log_alpha.grad)
        clamped = min(max(start, -5.0), 5.0)
        assert float(out["alpha"]) == pytest.approx(math.exp(clamped))
        if expect_grad:
            # d loss_alpha / d log_alpha = -exp(log_alpha) * (MMD - threshold)
            assert grad == pytest.approx(-math.exp(start) * violation, rel=1e-5)
        else:
            outward = (start > 5 and violation > 0) or (start < -5 and violation < 0)
            if outward:
                assert grad == 0.0
            else:  # pulled back into the box, at the clamped value
                assert grad == pytest.approx(-math.exp(clamped) * violation, rel=1e-5)


def test_actor_loss_matches_osrl_formula():
    loss = make_loss(lagrangian=False, mmd_threshold=0.05)
    data = make_batch()
    with torch.no_grad():
        loss.log_alpha.fill_(1.0)
    torch.manual_seed(0)
    out = loss(data)
    # -Q + alpha (MMD - threshold), averaged; Q and MMD are reported as their batch means
    expected = -out["actor_q_value"] + math.e * (out["mmd"] - 0.05)
    torch.testing.assert_close(out["loss_actor"], expected, rtol=1e-5, atol=1e-6)


def test_soft_update_moves_policy_and_critic_targets_by_tau():
    loss = make_loss()
    updater = SoftUpdate(loss, tau=0.01)
    before = {
        name: getattr(loss, f"target_{name}_params").clone()
        for name in ("policy_network", "qvalue_network")
    }
    with torch.no_grad():
        for p in loss.parameters():
            p.add_(0.5)
    updater.step()
    for name, old in before.items():
        online = getattr(loss, f"{name}_params")
        for key, value in getattr(loss, f"target_{name}_params").items(True, True):
            torch.testing.assert_close(value, 0.99 * old[key] + 0.01 * online[key].detach())


def test_td_target_uses_the_target_policy():
    """Zeroing the target policy's scale makes the next actions tanh(target loc), exactly."""
    loss = make_loss(num_target_samples=4, gamma=0.8, lmbda=1.0)
    updater = SoftUpdate(loss, tau=0.5)
    with torch.no_grad():
        head = loss.target_policy_network_params["head"]
        head["weight"][ACT:] = 0.0
        head["bias"][ACT:] = -100.0  # log-scale clamped at -20: scale ~ 2e-9
    data = make_batch()
    policy = GaussianPolicyNet(OBS, ACT, (16, 16))
    policy.load_state_dict(dict(loss.target_policy_network_params.flatten_keys(".").items()))
    target_q = QValueEnsemble(OBS, ACT, 4, (16, 16))
    target_q.load_state_dict(dict(loss.target_qvalue_network_params.flatten_keys(".").items()))
    with torch.no_grad():
        s2 = data["next", "observation"]
        loc, scale = policy(s2)
        assert float(scale.max()) < 1e-8
        x = torch.cat([s2, loc.tanh()], -1)
        qs = torch.stack([target_q.member(i)(x) for i in range(4)])
        y = data["next", "reward"] + 0.8 * (1 - data["next", "terminated"].float()) * qs.min(0).values
        critic = loss.qvalue_network
        q = torch.stack(
            [critic.member(i)(torch.cat([data["observation"], data["action"]], -1)) for i in range(4)]
        )
        expected = ((q - y) ** 2).mean(dim=(1, 2)).sum()
    torch.testing.assert_close(loss(data)["loss_qvalue"], expected, rtol=1e-5, atol=1e-5)
    del updater


def test_lagrangian_threshold_checkpoint_and_widths():
    loss = make_loss(lagrangian=True, cost_limit=20.0, episode_length=100, gamma=0.95)
    assert loss.pid_lagrangian.threshold == pytest.approx(20 * (1 - 0.95**100) / 0.05 / 100)
    assert loss.pid_lagrangian.threshold == pytest.approx(per_step_cost_threshold(20.0, 0.95, 100))
    data = make_batch()
    for _ in range(2):
        out = loss(data)
        loss.update_lagrangian(out["cost_value_estimate"] + 10.0)
    with torch.no_grad():
        loss.log_alpha.fill_(0.3)
    fresh = make_loss(lagrangian=True, cost_limit=20.0, episode_length=100, gamma=0.95, seed=7)
    fresh.load_state_dict(loss.state_dict())
    assert float(fresh.log_alpha) == pytest.approx(0.3)
    for name in ("error_previous", "error_integral", "multiplier"):
        assert torch.equal(getattr(fresh.pid_lagrangian, name), getattr(loss.pid_lagrangian, name))
    assert float(fresh.pid_lagrangian.multiplier) > 0
    torch.manual_seed(1)
    a = loss(data)
    torch.manual_seed(1)
    b = fresh(data)
    for key in loss.out_keys:
        torch.testing.assert_close(a[key], b[key])
    # widths
    with pytest.raises(ValueError, match="action width 3"):
        loss.check_compatible(OBS, 3)
    torch.manual_seed(0)
    other = BEARLoss.make(OBS, ACT + 1, lagrangian=True, cost_limit=20.0, **SMALL)
    with pytest.raises(ValueError, match="checkpoint has observation width 5 and action width 3"):
        loss.load_state_dict(other.state_dict())
    actor = BEARActor(GaussianPolicyNet(OBS + 1, ACT, (8,)))
    with pytest.raises(ValueError, match="checkpoint has observation width 5"):
        actor.load_state_dict(loss.actor.state_dict())


def test_cost_ensemble_orders_the_cost_target_and_estimate_only():
    """With lmbda >= 0.5 the min-side (OSRL) values <= the mean's <= the max-side's."""
    data = make_batch()
    outs = {}
    for reduction in ("min", "mean", "max"):
        loss = make_loss(lagrangian=True, cost_ensemble=reduction)
        torch.manual_seed(0)  # the same next actions and actor samples in each
        outs[reduction] = loss(data)
    for reduction in ("mean", "max"):
        for key in ("target_value", "loss_qvalue", "loss_vae"):
            torch.testing.assert_close(outs[reduction][key], outs["min"][key])
    for key in ("cost_target_value", "cost_value_estimate"):
        low, mid, high = (outs[r][key] for r in ("min", "mean", "max"))
        assert low < mid < high, key


def test_construction_errors():
    actor = BEARActor(GaussianPolicyNet(OBS, ACT, (8,)))
    critic = QValueEnsemble(OBS, ACT, 2, (8,))
    vae = ConditionalVAE(OBS, ACT, hidden_size=8)
    BEARLoss(actor, critic, vae)
    with pytest.raises(ValueError, match="kernel"):
        BEARLoss(actor, critic, vae, kernel="rbf")
    with pytest.raises(ValueError, match="mmd_sigma"):
        BEARLoss(actor, critic, vae, mmd_sigma=0.0)
    with pytest.raises(ValueError, match="num_mmd_samples"):
        BEARLoss(actor, critic, vae, num_mmd_samples=0)
    with pytest.raises(ValueError, match="reward_scale"):
        BEARLoss(actor, critic, vae, reward_scale=0.0)
    with pytest.raises(ValueError, match="cost_ensemble must be one of"):
        BEARLoss(actor, critic, vae, cost_ensemble=None)
    with pytest.raises(ValueError, match="log_alpha_bounds"):
        BEARLoss(actor, critic, vae, log_alpha_bounds=(1.0, -1.0))
    with pytest.raises(ValueError, match="needs a cost_qvalue_network"):
        BEARLoss(actor, critic, vae, lagrangian=True)
    with pytest.raises(ValueError, match="widths"):
        BEARLoss(actor, critic, ConditionalVAE(OBS + 1, ACT, hidden_size=8))
    with pytest.raises(ValueError, match="either cost_limit"):
        from torchrl_cpf.objectives.pid_lagrangian import PIDLagrangian

        BEARLoss(
            actor, critic, vae, lagrangian=True, cost_qvalue_network=QValueEnsemble(OBS, ACT, 2, (8,)),
            pid_lagrangian=PIDLagrangian(1.0), cost_limit=3.0,
        )


def test_bear_learns_the_best_in_distribution_action():
    """One-step bandit, behaviour uniform on [-0.5, 0.5]^2, reward -|a - a*(s)|^2 with
    a*(s) = 0.4 tanh(s_0, s_1) inside the support: the deterministic BEAR action approaches
    a*(s), much closer than the behaviour's mean action (0) is."""
    g = torch.Generator().manual_seed(0)
    n = 2000
    obs = torch.randn(n, OBS, generator=g)
    best = 0.4 * torch.tanh(obs[:, :2])
    action = torch.rand(n, ACT, generator=g) - 0.5
    data = TensorDict(
        {
            "observation": obs,
            "action": action,
            ("next", "observation"): torch.randn(n, OBS, generator=g),
            ("next", "reward"): -((action - best) ** 2).sum(-1, keepdim=True),
            ("next", "terminated"): torch.ones(n, 1, dtype=torch.bool),
        },
        [n],
    )
    loss = make_loss(hidden_sizes=(32, 32), vae_hidden_size=32)
    torch.manual_seed(0)
    updater = SoftUpdate(loss, tau=0.05)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-3)
    for _ in range(300):
        out = loss(data[torch.randint(0, n, (128,))])
        optim.zero_grad(set_to_none=True)
        sum(out[k] for k in loss.out_keys).backward()
        optim.step()
        updater.step()
    test_obs = torch.randn(200, OBS, generator=g)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        got = loss.actor(TensorDict({"observation": test_obs}, [200]))["action"]
    target = 0.4 * torch.tanh(test_obs[:, :2])
    error = (got - target).abs().max(-1).values
    assert float((error < 0.2).float().mean()) > 0.9, float(error.median())
    assert float(error.mean()) < 0.5 * float(target.abs().max(-1).values.mean())
