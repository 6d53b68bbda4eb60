"""CAPS: the multi-head actor, the switching policy, and CAPSLoss (SAC and IQL variants)."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate

from torchrl_cpf.modules.caps_actor import CAPSPolicy, MultiHeadActor, switch_heads
from torchrl_cpf.modules.q_value_ensemble import QValueEnsemble
from torchrl_cpf.objectives.caps_loss import CAPSLoss, caps_head_weights
from torchrl_cpf.objectives.per_step_cost_threshold import per_step_cost_threshold

OBS, ACT = 5, 2
SMALL = dict(hidden_sizes=(16, 16))
# torchrl warns when a loss with target parameters runs without a target updater; several tests
# call the loss without one on purpose
pytestmark = [
    pytest.mark.filterwarnings("ignore:No target network updater"),
    pytest.mark.usefixtures("one_thread"),  # tests/conftest.py
]


def make_loss(variant: str = "sac", seed: int = 0, num_heads: int = 2, **kwargs) -> CAPSLoss:
    torch.manual_seed(seed)
    return CAPSLoss.make(OBS, ACT, num_heads=num_heads, variant=variant, **{**SMALL, **kwargs})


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


def grads_by_network(loss: CAPSLoss) -> set[str]:
    return {
        name.split("_params.")[0]
        for name, p in loss.named_parameters()
        if p.grad is not None and p.grad.abs().sum() > 0
    }


def linear_critic(members: list[tuple[list[float], float]]) -> QValueEnsemble:
    """An ensemble whose member j is exactly ``Q_j(s, a) = w_j . a + c_j`` (for |w . a| < 10)."""
    q = QValueEnsemble(OBS, ACT, num_nets=len(members), hidden_sizes=(1,))
    with torch.no_grad():
        q.input_layer["observation_weight"].zero_()
        for j, (w, c) in enumerate(members):
            q.input_layer["action_weight"][j, :, 0] = torch.tensor(w)
            q.input_layer["bias"][j, 0, 0] = 10.0
            q.weights[0][j, 0, 0] = 1.0
            q.biases[0][j, 0, 0] = c - 10.0
    return q


def brute_force_choice(qr: torch.Tensor, qc: torch.Tensor, threshold: float) -> list[int]:
    """CAPS's select_head, one state and one head at a time."""
    choices = []
    for row_r, row_c in zip(qr.tolist(), qc.tolist()):
        best, best_r, least, least_c, any_ok = 0, -math.inf, 0, math.inf, False
        for k, (r, c) in enumerate(zip(row_r, row_c)):
            if max(c, 0.0) < threshold:
                any_ok = True
                if r > best_r:
                    best, best_r = k, r
            if c < least_c:
                least, least_c = k, c
        choices.append(best if any_ok else least)
    return choices


# ------------------------------------------------------------------------------ actor / policy
def test_multi_head_actor_shapes_and_shared_body():
    torch.manual_seed(0)
    actor = MultiHeadActor(OBS, ACT, num_heads=3, hidden_sizes=(8, 8))
    obs = torch.randn(4, 7, OBS)
    loc, scale = actor(obs)
    assert loc.shape == scale.shape == (4, 7, 3, ACT) and bool((scale > 0).all())
    # every head is a linear map of the same body features
    features = actor.body(obs)
    head = 1
    rows = slice(head * 2 * ACT, head * 2 * ACT + ACT)
    expected = features @ actor.heads.weight[rows].T + actor.heads.bias[rows]
    torch.testing.assert_close(loc[..., head, :], expected)


def test_switching_rule_matches_brute_force_on_random_values():
    g = torch.Generator().manual_seed(0)
    qr = torch.randn(200, 5, generator=g)
    qc = torch.randn(200, 5, generator=g) + 1.0  # some negative cost values too
    for threshold in (0.0, 0.3, 1.0, 2.0, math.inf):
        head, feasible = switch_heads(qr, qc, threshold)
        assert head.tolist() == brute_force_choice(qr, qc, threshold)
        assert feasible.tolist() == [bool((c.clamp_min(0) < threshold).any()) for c in qc]
    # ties go to the lowest index, in both branches
    head, _ = switch_heads(torch.tensor([[1.0, 1.0]]), torch.tensor([[0.0, 0.0]]), 1.0)
    assert head.tolist() == [0]
    head, _ = switch_heads(torch.tensor([[1.0, 2.0]]), torch.tensor([[3.0, 3.0]]), 1.0)
    assert head.tolist() == [0]


def hand_set_policy(threshold: float, num_heads: int = 4, seed: int = 0) -> CAPSPolicy:
    torch.manual_seed(seed)
    actor = MultiHeadActor(OBS, ACT, num_heads=num_heads, hidden_sizes=(8,))
    with torch.no_grad():
        actor.heads.weight.mul_(6.0)  # heads' actions spread over the box
    # Q_r = min(a0, a0 + 0.1) = a0; Q_c = max(a1 + 1, a1 + 1.2) = a1 + 1.2
    q_r = linear_critic([([1.0, 0.0], 0.0), ([1.0, 0.0], 0.1)])
    q_c = linear_critic([([0.0, 1.0], 1.0), ([0.0, 1.0], 1.2)])
    return CAPSPolicy(actor, q_r, q_c, cost_threshold=threshold)


@pytest.mark.parametrize("threshold", [0.0, 0.5, 1.2, 1.8, 3.0])
def test_policy_choice_matches_brute_force_on_hand_set_critics(threshold):
    policy = hand_set_policy(threshold)
    obs = torch.randn(64, OBS, generator=torch.Generator().manual_seed(3))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = policy(TensorDict({"observation": obs}, [64]))
    actions = policy.actor(obs)[0].tanh()  # [N, K, A], each head's mean action
    qr, qc = actions[..., 0], actions[..., 1] + 1.2  # the closed-form pessimistic values
    expected = brute_force_choice(qr, qc, threshold)
    assert out["caps", "head"].squeeze(-1).tolist() == expected
    rows = torch.arange(64)
    torch.testing.assert_close(out["action"], actions[rows, torch.tensor(expected)])
    torch.testing.assert_close(out["caps", "cost_value"].squeeze(-1),
                               qc[rows, torch.tensor(expected)], atol=1e-5, rtol=0)
    feasible = (qc.clamp_min(0) < threshold).any(-1)
    assert out["caps", "feasible"].squeeze(-1).tolist() == feasible.tolist()


def test_new_threshold_at_deployment_changes_the_choice_without_retraining():
    policy = hand_set_policy(3.0)
    weights = {k: v.clone() for k, v in policy.state_dict().items() if k != "cost_threshold"}
    obs = torch.randn(64, OBS, generator=torch.Generator().manual_seed(3))
    td = TensorDict({"observation": obs}, [64])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        loose = policy(td.clone())
        policy.set_cost_threshold(0.6)
        tight = policy(td.clone())
    assert bool(loose["caps", "feasible"].all())  # Q_c <= 2.2 < 3 everywhere
    assert (loose["caps", "head"] != tight["caps", "head"]).any()
    # tighter threshold: never a higher cost value among feasible rows, never more reward
    assert bool((tight["caps", "reward_value"] <= loose["caps", "reward_value"] + 1e-6).all())
    for key, value in policy.state_dict().items():
        if key != "cost_threshold":
            torch.testing.assert_close(value, weights[key])
    policy.set_cost_limit(20.0, gamma=0.99, episode_length=1000)
    assert float(policy.cost_threshold) == pytest.approx(per_step_cost_threshold(20.0, 0.99, 1000))


def test_per_row_threshold_key_overrides_the_buffer():
    policy = hand_set_policy(3.0)
    policy.threshold_key = ("caps", "cost_threshold")
    obs = torch.randn(10, OBS, generator=torch.Generator().manual_seed(5))
    rows = torch.tensor([[0.0]] * 5 + [[3.0]] * 5)
    td = TensorDict({"observation": obs, ("caps", "cost_threshold"): rows}, [10])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = policy(td)
    assert out["caps", "feasible"].squeeze(-1).tolist() == [False] * 5 + [True] * 5
    with pytest.raises(ValueError, match="trailing width"):
        bad = {"observation": obs, ("caps", "cost_threshold"): torch.zeros(10, 2)}
        policy(TensorDict(bad, [10]))


def test_deterministic_is_the_head_mean_and_random_samples():
    policy = hand_set_policy(1.5)
    td = TensorDict({"observation": torch.randn(32, OBS)}, [32])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = policy(td.clone())
    loc = policy.actor(td["observation"])[0]
    chosen = det["caps", "head"].squeeze(-1)
    torch.testing.assert_close(det["action"], loc[torch.arange(32), chosen].tanh())
    with set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(0)
        a = policy(td.clone())["action"]
        torch.manual_seed(0)
        b = policy(td.clone())["action"]
        c = policy(td.clone())["action"]
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c) and bool((a.abs() <= 1).all())


# ------------------------------------------------------------------------------ loss
@pytest.mark.parametrize("variant", ["sac", "iql"])
def test_keys_and_set_keys(variant):
    loss = make_loss(variant)
    expected = ["loss_actor", "loss_qvalue", "loss_cost_qvalue"]
    expected += ["loss_alpha"] if variant == "sac" else ["loss_value", "loss_cost_value"]
    assert loss.out_keys == expected
    torch.manual_seed(2)
    reference = loss(make_batch())
    loss.set_keys(reward="r", terminated="term", cost="unsafe")
    assert {("next", "r"), ("next", "term"), ("next", "unsafe")} <= set(loss.in_keys)
    data = make_batch()
    for old, new in (("reward", "r"), ("terminated", "term"), ("cost", "unsafe")):
        data.rename_key_(("next", old), ("next", new))
    torch.manual_seed(2)
    out = loss(data)
    for key in loss.out_keys:
        torch.testing.assert_close(out[key], reference[key])
    with pytest.raises(ValueError, match="bogus"):
        loss.set_keys(bogus="x")


def test_no_alpha_loss_with_a_fixed_temperature():
    loss = make_loss(learnable_temperature=False)
    assert "loss_alpha" not in loss.out_keys and "loss_alpha" not in loss(make_batch()).keys()
    assert not any(name == "log_alpha" for name, _ in loss.named_parameters())


@pytest.mark.parametrize("variant", ["sac", "iql"])
def test_tensordict_and_kwargs_calls_agree(variant):
    loss = make_loss(variant)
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
        next_cost=data["next", "cost"],
    )
    for key, value in zip(loss.out_keys, values):
        torch.testing.assert_close(value, out[key])


@pytest.mark.parametrize(
    "variant, term, network",
    [
        ("sac", "loss_actor", "actor_network"),
        ("sac", "loss_qvalue", "qvalue_network"),
        ("sac", "loss_cost_qvalue", "cost_qvalue_network"),
        ("sac", "loss_alpha", "log_alpha"),
        ("iql", "loss_actor", "actor_network"),
        ("iql", "loss_qvalue", "qvalue_network"),
        ("iql", "loss_cost_qvalue", "cost_qvalue_network"),
        ("iql", "loss_value", "value_network"),
        ("iql", "loss_cost_value", "cost_value_network"),
    ],
)
def test_gradient_isolation(variant, term, network):
    loss = make_loss(variant, num_heads=3)
    loss(make_batch())[term].backward()
    assert grads_by_network(loss) == {network}


def _sharpen_heads(loss: CAPSLoss, log_std: float = -12.0) -> None:
    """Near-deterministic heads: every sample is tanh(loc) to ~1e-5."""
    with torch.no_grad():
        heads = loss.actor.heads
        for k in range(loss.num_heads):
            rows = slice(k * 2 * ACT + ACT, (k + 1) * 2 * ACT)
            heads.weight[rows] = 0.0
            heads.bias[rows] = log_std


def _members(ensemble: QValueEnsemble, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    x = torch.cat([obs.expand(*act.shape[:-1], obs.shape[-1]), act], -1)
    return torch.stack([ensemble.member(j)(x) for j in range(ensemble.num_nets)]).squeeze(-1)


def test_sac_actor_loss_is_the_caps_head_objective():
    loss = make_loss(num_heads=3, learnable_temperature=False, init_temperature=1e-9)
    _sharpen_heads(loss)
    data = make_batch(n=16)
    obs, act = data["observation"], data["action"]
    out = loss(data)
    with torch.no_grad():
        a = loss.actor(obs)[0].tanh()  # [N, K, A]
        s = obs.unsqueeze(-2)
        qr = _members(loss.qvalue_network, s, a).amin(0)
        qc = _members(loss.cost_qvalue_network, s, a).amax(0)
        expected = []
        for k, (w_r, w_c) in enumerate([(1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]):
            m = w_r * qr[:, k] - w_c * qc[:, k]
            bc = (a[:, k] - act).square().mean()
            expected.append(-2.5 * m.mean() / m.abs().mean() + bc)
    torch.testing.assert_close(out["head_losses"], torch.stack(expected), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(out["loss_actor"], torch.stack(expected).sum(), rtol=1e-4, atol=1e-4)


def test_sac_critic_targets_use_the_target_critics_and_every_head():
    loss = make_loss(num_heads=2, learnable_temperature=False, init_temperature=1e-9, gamma=0.8)
    updater = SoftUpdate(loss, tau=0.5)
    with torch.no_grad():  # online != target
        for name in ("qvalue_network_params", "cost_qvalue_network_params"):
            for p in getattr(loss, name).values(True, True):
                p.add_(0.3 * torch.randn_like(p))
    _sharpen_heads(loss)
    data = make_batch(n=16)
    targets = {}
    for name in ("qvalue_network", "cost_qvalue_network"):
        net = QValueEnsemble(OBS, ACT, 2, SMALL["hidden_sizes"])
        net.load_state_dict(dict(getattr(loss, f"target_{name}_params").flatten_keys(".").items()),
                            strict=False)
        targets[name] = net
    with torch.no_grad():
        s2 = data["next", "observation"]
        a2 = loss.actor(s2)[0].tanh()
        not_term = 1 - data["next", "terminated"].float()
        s2_heads = s2.unsqueeze(-2)
        vr = _members(targets["qvalue_network"], s2_heads, a2).amin(0).mean(-1, keepdim=True)
        vc = _members(targets["cost_qvalue_network"], s2_heads, a2).amax(0).mean(-1, keepdim=True)
        yr = data["next", "reward"] + 0.8 * not_term * vr
        yc = data["next", "cost"] + 0.8 * not_term * vc
        obs, act = data["observation"], data["action"]
        qr = _members(loss.qvalue_network, obs, act).unsqueeze(-1)
        qc = _members(loss.cost_qvalue_network, obs, act).unsqueeze(-1)
    out = loss(data)
    expected_r = ((qr - yr) ** 2).mean((1, 2)).sum()
    expected_c = ((qc - yc) ** 2).mean((1, 2)).sum()
    torch.testing.assert_close(out["loss_qvalue"], expected_r, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out["loss_cost_qvalue"], expected_c, rtol=1e-4, atol=1e-5)
    del updater


def test_iql_value_and_critic_losses_closed_form():
    loss = make_loss("iql", expectile=0.7, cost_expectile=0.8, gamma=0.9)
    data = make_batch(n=16)
    out = loss(data)
    with torch.no_grad():
        obs, act, s2 = data["observation"], data["action"], data["next", "observation"]
        # (the target critics equal the online ones at initialisation)
        qr_t = _members(loss.qvalue_network, obs, act).amin(0).unsqueeze(-1)
        qc_t = _members(loss.cost_qvalue_network, obs, act).amax(0).unsqueeze(-1)
        v, vc = loss.value_network(obs), loss.cost_value_network(obs)
        u, uc = qr_t - v, vc - qc_t
        ev = torch.where(u > 0, 0.7, 0.3) * u**2
        evc = torch.where(uc > 0, 0.8, 0.2) * uc**2
        not_term = 1 - data["next", "terminated"].float()
        yr = data["next", "reward"] + 0.9 * not_term * loss.value_network(s2)
        qr = _members(loss.qvalue_network, obs, act).unsqueeze(-1)
    torch.testing.assert_close(out["loss_value"], ev.mean(), rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(out["loss_cost_value"], evc.mean(), rtol=1e-4, atol=1e-6)
    expected = ((qr - yr) ** 2).mean((1, 2)).sum()
    torch.testing.assert_close(out["loss_qvalue"], expected, rtol=1e-4, atol=1e-6)


def test_soft_update_moves_the_critic_targets_by_tau():
    loss = make_loss()
    updater = SoftUpdate(loss, tau=0.01)
    names = ("qvalue_network", "cost_qvalue_network")
    before = {name: getattr(loss, f"target_{name}_params").clone() for name in names}
    with torch.no_grad():
        for p in loss.parameters():
            p.add_(0.5)
    updater.step()
    for name, old in before.items():
        online = getattr(loss, f"{name}_params")
        for key, value in getattr(loss, f"target_{name}_params").items(True, True):
            torch.testing.assert_close(value, 0.99 * old[key] + 0.01 * online[key].detach())


def test_policy_shares_the_trained_weights_and_checkpoint_round_trip():
    loss = make_loss()
    policy = loss.make_policy(cost_threshold=1.0)
    obs = TensorDict({"observation": torch.randn(6, OBS)}, [6])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        before = policy(obs.clone())["action"]
        with torch.no_grad():
            loss.actor_network_params["heads", "bias"].add_(1.0)
        after = policy(obs.clone())["action"]
        assert not torch.allclose(before, after)
        fresh = make_loss(seed=9)
        fresh.load_state_dict(loss.state_dict())
        torch.testing.assert_close(fresh.make_policy(1.0)(obs.clone())["action"], after)
    other = CAPSLoss.make(OBS + 1, ACT, **SMALL)
    with pytest.raises(ValueError, match="observation width"):
        other.load_state_dict(loss.state_dict())


# ------------------------------------------------------------------------------ learning
def bandit_batch(n: int, g: torch.Generator) -> TensorDict:
    """One-step episodes: reward a0, cost 1[a0 > 0], uniform behaviour actions."""
    action = torch.rand(n, ACT, generator=g) * 2 - 1
    return TensorDict(
        {
            "observation": torch.randn(n, OBS, generator=g),
            "action": action,
            ("next", "observation"): torch.randn(n, OBS, generator=g),
            ("next", "reward"): action[:, :1].clone(),
            ("next", "cost"): (action[:, :1] > 0).float(),
            ("next", "terminated"): torch.ones(n, 1, dtype=torch.bool),
        },
        [n],
    )


@pytest.mark.parametrize("variant", ["sac", "iql"])
def test_learns_a_reward_head_and_a_cost_head_and_switches_by_threshold(variant):
    """Reward a0, cost 1[a0 > 0]: head 0 pushes a0 up, head 1 down; the switch follows kappa."""
    loss = make_loss(variant, seed=0, hidden_sizes=(32, 32), init_temperature=0.01)
    optimizer = torch.optim.Adam(loss.parameters(), lr=3e-3)
    updater = SoftUpdate(loss, tau=0.05)
    g = torch.Generator().manual_seed(0)
    for _ in range(300):
        out = loss(bandit_batch(256, g))
        optimizer.zero_grad()
        sum(out[k] for k in loss.out_keys).backward()
        optimizer.step()
        updater.step()
    test = bandit_batch(512, g)
    obs = test["observation"]
    with torch.no_grad():
        heads = loss.actor(obs)[0].tanh()  # [N, 2, A]
        q = loss.qvalue_network(obs, test["action"]).amin(0)
        qc = loss.cost_qvalue_network(obs, test["action"]).amax(0)
    assert float(heads[:, 0, 0].mean()) > 0.3  # the reward head goes for a0 > 0
    assert float(heads[:, 1, 0].mean()) < -0.3  # the cost head for a0 < 0
    assert float((q - test["next", "reward"]).abs().mean()) < 0.15
    assert float((qc - test["next", "cost"]).abs().mean()) < 0.25
    policy = loss.make_policy(cost_threshold=0.5)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        tight = policy(test.select("observation"))
        policy.set_cost_threshold(5.0)
        loose = policy(test.select("observation"))
    assert float((tight["caps", "head"] == 1).float().mean()) > 0.9
    assert float((loose["caps", "head"] == 0).float().mean()) > 0.9
    assert float((tight["action"][:, 0] > 0).float().mean()) < 0.1


# ------------------------------------------------------------------------------ bad inputs
def test_head_weight_schedule():
    assert caps_head_weights(3) == ([1.0, 1.0, 0.0], [0.0, 1.0, 1.0])
    r, c = caps_head_weights(11)
    assert c[:10] == pytest.approx([0.2 * k for k in range(10)]) and (r[-1], c[-1]) == (0.0, 1.0)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(num_heads=0), ValueError, "num_heads must be a positive int, got 0"),
        (dict(num_heads=True), ValueError, "num_heads"),
        (dict(hidden_sizes=(16, 0)), ValueError, "hidden_sizes"),
        (dict(observation_dim=-1), ValueError, "observation_dim"),
        (dict(log_std_bounds=(2.0, -20.0)), ValueError, "log_std_bounds"),
    ],
)
def test_actor_bad_inputs(kwargs, error, match):
    args = dict(observation_dim=OBS, action_dim=ACT, num_heads=2, hidden_sizes=(16,))
    with pytest.raises(error, match=match):
        MultiHeadActor(**{**args, **kwargs})


def test_policy_bad_inputs():
    actor = MultiHeadActor(OBS, ACT, 2, (8,))
    q = QValueEnsemble(OBS, ACT, 2, (8,))
    qc = QValueEnsemble(OBS, ACT, 2, (8,))
    for bad, error in ((-0.5, ValueError), (math.nan, ValueError), ("1", TypeError),
                       (torch.ones(2), ValueError)):
        with pytest.raises(error, match="cost_threshold"):
            CAPSPolicy(actor, q, qc, cost_threshold=bad)
    policy = CAPSPolicy(actor, q, qc, cost_threshold=1.0)
    with pytest.raises(ValueError, match="-1.0"):
        policy.set_cost_threshold(-1.0)
    with pytest.raises(ValueError, match="cost_limit"):
        policy.set_cost_limit(-3.0, 0.99, 1000)
    with pytest.raises(ValueError, match="cost_qvalue_network has observation/action widths"):
        CAPSPolicy(actor, q, QValueEnsemble(OBS + 1, ACT, 2, (8,)), cost_threshold=1.0)
    with pytest.raises(TypeError, match="MultiHeadActor"):
        CAPSPolicy(q, q, qc, cost_threshold=1.0)
    with pytest.raises(ValueError, match="observation has width 4"):
        policy(TensorDict({"observation": torch.zeros(3, 4)}, [3]))
    with pytest.raises(ValueError, match="observation width 60"):
        policy.check_compatible(60, ACT)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(variant="td3"), ValueError, "variant must be one of"),
        (dict(reward_weights=[1.0]), ValueError, "reward_weights must have one entry per head"),
        (dict(cost_weights=[0.0, -1.0]), ValueError, "cost_weights must be finite numbers >= 0"),
        (dict(reward_weights=[1.0, 0.0], cost_weights=[0.0, 0.0]), ValueError, "head 1"),
        (dict(gamma=0.0), ValueError, "gamma must be in"),
        (dict(gamma=1.5), ValueError, "gamma must be in"),
        (dict(init_temperature=0.0), ValueError, "init_temperature"),
        (dict(bc_weight=-1.0), ValueError, "bc_weight"),
        (dict(reward_scale="0.1"), TypeError, "reward_scale"),
        (dict(learnable_temperature=1), TypeError, "learnable_temperature"),
    ],
)
def test_loss_bad_inputs(kwargs, error, match):
    with pytest.raises(error, match=match):
        make_loss(**kwargs)


def test_loss_bad_networks_and_batches():
    actor = MultiHeadActor(OBS, ACT, 2, (8,))
    q = QValueEnsemble(OBS, ACT, 2, (8,))
    with pytest.raises(ValueError, match="different network"):
        CAPSLoss(actor, q, q)
    with pytest.raises(TypeError, match="variant='iql' needs value_network"):
        CAPSLoss(actor, q, QValueEnsemble(OBS, ACT, 2, (8,)), variant="iql")
    with pytest.raises(ValueError, match="only used by variant='iql'"):
        CAPSLoss(actor, q, QValueEnsemble(OBS, ACT, 2, (8,)), value_network=torch.nn.Linear(OBS, 1))
    with pytest.raises(ValueError, match="qvalue_network has observation/action widths"):
        CAPSLoss(actor, QValueEnsemble(OBS, ACT + 1, 2, (8,)), q)
    loss = make_loss()
    data = make_batch()
    del data["next", "cost"]
    with pytest.raises(KeyError, match="cost"):
        loss(data)
    data = make_batch()
    data["action"] = torch.zeros(12, ACT + 1)
    with pytest.raises(ValueError, match="trailing width of 2"):
        loss(data)
