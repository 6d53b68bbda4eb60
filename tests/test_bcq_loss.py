"""BCQLoss and BCQL: keys, call styles, gradient isolation, targets, learning, checkpoints."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate

from torchrl_cpf.modules.bcq_actor import BCQActor
from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
from torchrl_cpf.modules.conditional_vae import ConditionalVAE
from torchrl_cpf.modules.q_value_ensemble import QValueEnsemble
from torchrl_cpf.objectives.bcq_loss import BCQLoss
from torchrl_cpf.objectives.per_step_cost_threshold import per_step_cost_threshold
from torchrl_cpf.objectives.pid_lagrangian import PIDLagrangian

OBS, ACT = 5, 2
# torchrl warns when a loss with target parameters runs without a target updater; several tests
# call the loss without one on purpose
pytestmark = [
    pytest.mark.filterwarnings("ignore:No target network updater"),
    pytest.mark.usefixtures("one_thread"),  # tests/conftest.py
]

SMALL = dict(hidden_sizes=(16, 16), vae_hidden_size=16)


def make_loss(lagrangian: bool = False, seed: int = 0, **kwargs) -> BCQLoss:
    torch.manual_seed(seed)
    return BCQLoss.make(OBS, ACT, lagrangian=lagrangian, **{**SMALL, **kwargs})


def make_batch(n: int = 12, seed: int = 1, obs_key: str = "observation") -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            obs_key: torch.randn(n, OBS, generator=g),
            "action": torch.rand(n, ACT, generator=g) * 2 - 1,
            ("next", obs_key): torch.randn(n, OBS, generator=g),
            ("next", "reward"): torch.randn(n, 1, generator=g),
            ("next", "terminated"): torch.rand(n, 1, generator=g) < 0.2,
            ("next", "cost"): (torch.rand(n, 1, generator=g) < 0.3).float(),
        },
        [n],
    )


def grads_by_network(loss: BCQLoss) -> set[str]:
    return {
        name.split("_params.")[0]
        for name, p in loss.named_parameters()
        if p.grad is not None and p.grad.abs().sum() > 0
    }


# ----------------------------------------------------------------------------- keys
def test_out_and_in_keys():
    loss = make_loss()
    assert loss.out_keys == ["loss_actor", "loss_qvalue", "loss_vae"]
    assert ("next", "cost") not in loss.in_keys
    lag = make_loss(lagrangian=True)
    assert lag.out_keys == ["loss_actor", "loss_qvalue", "loss_vae", "loss_cost_qvalue"]
    assert set(lag.in_keys) == {
        "observation",
        "action",
        ("next", "observation"),
        ("next", "reward"),
        ("next", "terminated"),
        ("next", "cost"),
    }


def test_set_keys_reads_renamed_entries_with_same_result():
    loss = make_loss(lagrangian=True)
    torch.manual_seed(5)
    reference = loss(make_batch())
    loss.set_keys(observation="obs", cost="unsafe")
    assert "obs" in loss.in_keys and ("next", "unsafe") in loss.in_keys
    assert "observation" not in loss.in_keys
    data = make_batch(obs_key="obs")
    data.rename_key_(("next", "cost"), ("next", "unsafe"))
    torch.manual_seed(5)
    renamed = loss(data)
    for key in loss.out_keys:
        torch.testing.assert_close(renamed[key], reference[key])
    with pytest.raises(KeyError, match="observation"):
        loss.set_keys(observation="nope")
        loss(data)


def test_set_keys_rejects_unknown_name():
    with pytest.raises(ValueError, match="not_a_key"):
        make_loss().set_keys(not_a_key="x")


def test_bad_batches_raise_clear_errors():
    loss = make_loss()
    data = make_batch()
    with pytest.raises(ValueError, match="observation"):
        loss(data.set("observation", torch.randn(12, OBS + 1)))
    data = make_batch()
    with pytest.raises(ValueError, match="reward"):
        loss(data.set(("next", "reward"), torch.randn(12, 3)))
    data = make_batch()
    del data[("next", "terminated")]
    with pytest.raises(KeyError, match="terminated"):
        loss(data)


def test_tensordict_and_kwargs_calls_agree():
    loss = make_loss(lagrangian=True)
    data = make_batch()
    torch.manual_seed(3)
    out = loss(data)
    torch.manual_seed(3)
    values = loss(
        observation=data["observation"],
        action=data["action"],
        next_observation=data["next", "observation"],
        next_reward=data["next", "reward"],
        next_terminated=data["next", "terminated"],
        next_cost=data["next", "cost"],
    )
    assert len(values) == len(loss.out_keys)
    for key, value in zip(loss.out_keys, values):
        torch.testing.assert_close(value, out[key])


# ----------------------------------------------------------------------------- gradients
@pytest.mark.parametrize(
    "term, network",
    [
        ("loss_vae", "vae_network"),
        ("loss_qvalue", "qvalue_network"),
        ("loss_cost_qvalue", "cost_qvalue_network"),
        ("loss_actor", "perturbation_network"),
    ],
)
def test_gradient_isolation(term, network):
    loss = make_loss(lagrangian=True)
    loss(make_batch())[term].backward()
    assert grads_by_network(loss) == {network}
    for _, buffer in loss.named_buffers():
        assert buffer.grad is None


def test_sum_of_losses_equals_separate_updates():
    """With isolated gradients, one backward of the sum gives each network its own gradient."""
    loss = make_loss(lagrangian=True)
    data = make_batch()
    torch.manual_seed(0)
    out = loss(data)
    sum(out[k] for k in loss.out_keys).backward()
    total = {n: p.grad.clone() for n, p in loss.named_parameters()}
    for key in loss.out_keys:
        loss.zero_grad(set_to_none=True)
        torch.manual_seed(0)
        loss(data)[key].backward()
        for name, p in loss.named_parameters():
            if p.grad is not None and p.grad.abs().sum() > 0:
                torch.testing.assert_close(p.grad, total[name])


# ----------------------------------------------------------------------------- targets
def deterministic_decoder(loss: BCQLoss) -> None:
    """Makes the VAE decoder ignore z, so the next actions (hence the targets) are not random."""
    with torch.no_grad():
        loss.actor.vae.decoder_input.weights[1].zero_()


def test_td_target_matches_brute_force_with_target_networks():
    loss = make_loss(lagrangian=True, num_target_samples=3, lmbda=0.6, gamma=0.9)
    updater = SoftUpdate(loss, tau=0.5)
    # move online nets away from the targets, so using the wrong ones would show
    with torch.no_grad():
        for p in loss.parameters():
            p.add_(0.1 * torch.randn_like(p))
    deterministic_decoder(loss)
    data = make_batch()
    vae, critic = loss.actor.vae, loss.actor.qvalue_network
    with torch.no_grad():
        target_pert = BCQPerturbation(OBS, ACT, (16, 16))
        target_pert.load_state_dict(
            {k: v for k, v in loss.target_perturbation_network_params.flatten_keys(".").items()}
        )
        target_q = QValueEnsemble(OBS, ACT, 4, (16, 16))
        target_q.load_state_dict(
            {k: v for k, v in loss.target_qvalue_network_params.flatten_keys(".").items()}
        )
        s2 = data["next", "observation"]
        a2 = target_pert(s2, vae.decode(s2, torch.zeros(12, vae.latent_dim)))
        x = torch.cat([s2, a2], -1)
        qs = torch.stack([target_q.member(i)(x) for i in range(4)])  # [4, N, 1]
        q1, q2 = qs[:2].min(0).values, qs[2:].min(0).values
        mixed = 0.6 * torch.minimum(q1, q2) + 0.4 * torch.maximum(q1, q2)
        not_done = 1 - data["next", "terminated"].float()
        y = data["next", "reward"] + 0.9 * not_done * mixed
        q = torch.stack(
            [critic.member(i)(torch.cat([data["observation"], data["action"]], -1)) for i in range(4)]
        )
        expected = ((q - y) ** 2).mean(dim=(1, 2)).sum()
    out = loss(data)
    torch.testing.assert_close(out["loss_qvalue"], expected, rtol=1e-5, atol=1e-6)
    del updater


def test_mixed_target_is_lambda_soft_clipped_max_over_samples():
    loss = make_loss(lmbda=0.75)
    q = torch.randn(4, 6, 5, 1)
    got = loss._mixed_target_value(q)
    for i in range(6):
        best = -float("inf")
        for j in range(5):
            a, b = min(q[0, i, j, 0], q[1, i, j, 0]), min(q[2, i, j, 0], q[3, i, j, 0])
            best = max(best, 0.75 * min(a, b) + 0.25 * max(a, b))
        assert abs(float(got[i, 0]) - float(best)) < 1e-6


def test_cost_ensemble_targets_match_brute_force():
    loss = make_loss(lmbda=0.75)
    q = torch.randn(4, 6, 5, 1)
    got_max, got_mean = loss._mixed_target_value(q, "max"), loss._mixed_target_value(q, "mean")
    for i in range(6):
        best_max = best_mean = -float("inf")
        for j in range(5):
            a, b = max(q[0, i, j, 0], q[1, i, j, 0]), max(q[2, i, j, 0], q[3, i, j, 0])
            best_max = max(best_max, 0.75 * max(a, b) + 0.25 * min(a, b))
            best_mean = max(best_mean, sum(float(q[k, i, j, 0]) for k in range(4)) / 4)
        assert abs(float(got_max[i, 0]) - float(best_max)) < 1e-6
        assert abs(float(got_mean[i, 0]) - best_mean) < 1e-6


@pytest.mark.parametrize("reduction", ["min", "mean", "max"])
def test_cost_estimate_reduces_the_ensemble_at_the_actor_action(reduction):
    loss = make_loss(lagrangian=True, cost_ensemble=reduction)
    deterministic_decoder(loss)  # the actor's action no longer depends on the latent draw
    data = make_batch()
    obs, vae = data["observation"], loss.actor.vae
    with torch.no_grad():
        action = loss.actor.perturbation(obs, vae.decode(obs, torch.zeros(12, vae.latent_dim)))
        costs = loss.actor.cost_qvalue_network(obs, action)  # [K, N, 1]
        expected = {"min": costs.min(0).values, "mean": costs.sum(0) / costs.shape[0],
                    "max": costs.max(0).values}[reduction].mean()
    torch.testing.assert_close(loss(data)["cost_value_estimate"], expected)


def test_cost_ensemble_orders_the_cost_target_and_leaves_the_reward_target():
    """With lmbda >= 0.5 the min-side (OSRL) target <= the mean's <= the max-side's."""
    data = make_batch()
    outs = {}
    for reduction in ("min", "mean", "max"):
        loss = make_loss(lagrangian=True, cost_ensemble=reduction)
        deterministic_decoder(loss)
        torch.manual_seed(0)
        outs[reduction] = loss(data)
    for reduction in ("mean", "max"):
        torch.testing.assert_close(outs[reduction]["target_value"], outs["min"]["target_value"])
    low, mid, high = (outs[r]["cost_target_value"] for r in ("min", "mean", "max"))
    assert low < mid < high


@pytest.mark.parametrize("reduction", ["min", "mean", "max"])
def test_actor_scores_the_cost_with_the_same_reduction(reduction):
    actor = make_loss(lagrangian=True, cost_ensemble=reduction).actor
    actor.pid_lagrangian.multiplier.fill_(2.0)
    obs, act = torch.randn(7, OBS), torch.rand(7, ACT) * 2 - 1
    with torch.no_grad():
        costs = actor.cost_qvalue_network(obs, act)
        cost = {"min": costs.min(0).values, "mean": costs.mean(0), "max": costs.max(0).values}
        expected = actor.qvalue_network(obs, act).min(0).values - 2.0 * cost[reduction]
        torch.testing.assert_close(actor.score(obs, act), expected)


def test_chunked_targets_equal_unchunked():
    data = make_batch(n=20)
    outs = []
    for rows in (1, 7, 10_000):
        loss = make_loss(lagrangian=True, target_chunk_rows=rows)
        deterministic_decoder(loss)
        torch.manual_seed(0)
        outs.append(loss(data))
    for out in outs[1:]:
        for key in ("loss_qvalue", "loss_cost_qvalue", "target_value", "cost_target_value"):
            torch.testing.assert_close(out[key], outs[0][key])


def test_reward_scale_is_the_same_as_scaling_the_dataset_reward():
    """OSRL's BCQL trains on rewards times 0.1: the loss's reward_scale must equal that."""
    data = make_batch()
    scaled = data.clone()
    scaled["next", "reward"] = scaled["next", "reward"] * 0.1
    outs = []
    for scale, batch in ((0.1, data), (1.0, scaled)):
        loss = make_loss(lagrangian=True, reward_scale=scale)
        deterministic_decoder(loss)
        torch.manual_seed(0)
        outs.append(loss(batch))
    for key in ("loss_qvalue", "target_value", "loss_cost_qvalue", "cost_target_value"):
        torch.testing.assert_close(outs[0][key], outs[1][key])
    loss = make_loss(lagrangian=True)
    deterministic_decoder(loss)
    torch.manual_seed(0)
    unscaled = loss(data)  # the reward target moves, the cost target does not
    assert not torch.allclose(unscaled["target_value"], outs[0]["target_value"])
    torch.testing.assert_close(unscaled["cost_target_value"], outs[0]["cost_target_value"])


def test_soft_update_moves_targets_by_tau():
    loss = make_loss(lagrangian=True)
    updater = SoftUpdate(loss, tau=0.005)
    before = loss.target_qvalue_network_params.clone()
    with torch.no_grad():
        for p in loss.qvalue_network_params.values(True, True):
            p.add_(1.0)
    online = loss.qvalue_network_params.detach().clone()
    updater.step()
    after = loss.target_qvalue_network_params
    for key, value in after.items(True, True):
        expected = 0.995 * before[key] + 0.005 * online[key]
        torch.testing.assert_close(value, expected)
        assert not torch.allclose(value, online[key])


def test_forward_has_no_side_effects():
    loss = make_loss(lagrangian=True)
    state = {k: v.clone() for k, v in loss.state_dict().items()}
    loss(make_batch())
    for key, value in loss.state_dict().items():
        torch.testing.assert_close(value, state[key])


# ----------------------------------------------------------------------------- Lagrangian
def test_threshold_is_the_per_step_conversion():
    loss = make_loss(lagrangian=True, cost_limit=20.0, episode_length=1000, gamma=0.99)
    expected = 20.0 * (1 - 0.99**1000) / (1 - 0.99) / 1000
    assert loss.pid_lagrangian.threshold == pytest.approx(expected)
    assert loss.pid_lagrangian.threshold == pytest.approx(per_step_cost_threshold(20, 0.99, 1000))


def test_update_lagrangian_commits_the_multiplier_the_forward_used():
    loss = make_loss(lagrangian=True, cost_limit=0.0)
    data = make_batch()
    for shift in (0.0, 2.0, 1.0):
        with torch.no_grad():  # raise the cost critic's output so the controller has work
            loss.cost_qvalue_network_params["biases", "1"].add_(shift)
        out = loss(data)
        committed = loss.update_lagrangian(out["cost_value_estimate"])
        torch.testing.assert_close(committed, out["lagrange_multiplier"])
    assert float(loss.pid_lagrangian.multiplier) > 0
    assert loss.actor.pid_lagrangian is loss.pid_lagrangian
    with pytest.raises(RuntimeError, match="lagrangian=False"):
        make_loss().update_lagrangian(torch.tensor(1.0))


def test_checkpoint_round_trip_with_pid_state():
    loss = make_loss(lagrangian=True, cost_limit=0.0)
    updater = SoftUpdate(loss, tau=0.1)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    data = make_batch()
    for _ in range(3):
        out = loss(data)
        optim.zero_grad()
        sum(out[k] for k in loss.out_keys).backward()
        optim.step()
        updater.step()
        loss.update_lagrangian(out["cost_value_estimate"])
    loss.update_lagrangian(torch.tensor(3.0))  # a non-trivial controller state to carry over
    assert float(loss.pid_lagrangian.error_integral) > 0
    fresh = make_loss(lagrangian=True, cost_limit=0.0, seed=123)
    fresh.load_state_dict(loss.state_dict())
    for name in ("error_previous", "error_integral", "multiplier"):
        assert torch.equal(getattr(fresh.pid_lagrangian, name), getattr(loss.pid_lagrangian, name))
    torch.manual_seed(9)
    a = loss(data)
    torch.manual_seed(9)
    b = fresh(data)
    for key in (*loss.out_keys, "lagrange_multiplier"):
        torch.testing.assert_close(a[key], b[key])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        obs = data.select("observation")
        torch.testing.assert_close(loss.actor(obs.clone())["action"], fresh.actor(obs.clone())["action"])


# ----------------------------------------------------------------------------- widths
def test_width_mismatch_errors():
    loss = make_loss()
    loss.check_compatible(OBS, ACT)
    with pytest.raises(ValueError, match="observation width 7"):
        loss.check_compatible(7, ACT)
    torch.manual_seed(0)
    other = BCQLoss.make(OBS + 2, ACT, **SMALL)
    with pytest.raises(ValueError, match=r"checkpoint has observation width 7 .* expects observation width 5"):
        loss.load_state_dict(other.state_dict())
    with pytest.raises(ValueError, match="action width 3"):
        loss.actor.check_compatible(OBS, 3)


# ----------------------------------------------------------------------------- construction
def test_construction_errors():
    vae = ConditionalVAE(OBS, ACT, hidden_size=8)
    pert = BCQPerturbation(OBS, ACT, (8,))
    critic = QValueEnsemble(OBS, ACT, 2, (8,))
    actor = BCQActor(vae, pert, critic)
    with pytest.raises(ValueError, match="cost at deployment"):
        BCQLoss(actor, lagrangian=True)
    with pytest.raises(ValueError, match="lagrangian=False"):
        BCQLoss(actor, cost_qvalue_network=QValueEnsemble(OBS, ACT, 2, (8,)))
    with pytest.raises(ValueError, match="same object"):
        BCQLoss(actor, QValueEnsemble(OBS, ACT, 2, (8,)))
    with pytest.raises(ValueError, match="num_nets=3"):
        BCQLoss(BCQActor(vae, pert, QValueEnsemble(OBS, ACT, 3, (8,))))
    with pytest.raises(ValueError, match="gamma"):
        BCQLoss(actor, gamma=1.5)
    with pytest.raises(ValueError, match="lmbda"):
        BCQLoss(actor, lmbda=-0.1)
    cost_critic = QValueEnsemble(OBS, ACT, 2, (8,))
    osrl_actor = BCQActor(vae, pert, critic, cost_qvalue_network=cost_critic,
                          pid_lagrangian=PIDLagrangian(1.0))
    with pytest.raises(ValueError, match="cost_ensemble='min' but the loss has cost_ensemble='max'"):
        BCQLoss(osrl_actor, lagrangian=True, cost_ensemble="max")
    with pytest.raises(ValueError, match="cost_ensemble must be one of"):
        BCQLoss(actor, cost_ensemble="median")
    with pytest.raises(ValueError, match="cost_ensemble must be one of"):
        BCQActor(vae, pert, critic, cost_ensemble=True)
    for bad in (0.0, -0.1, float("inf"), float("nan"), True, "0.1"):
        with pytest.raises(ValueError, match="reward_scale must be a finite number > 0"):
            BCQLoss(actor, reward_scale=bad)
    with pytest.raises(ValueError, match="num_target_samples"):
        BCQLoss(actor, num_target_samples=0)
    with pytest.raises(TypeError, match="BCQActor"):
        BCQLoss(critic)
    single = BCQActor(vae, pert, num_samples=1)
    with pytest.raises(ValueError, match="needs a qvalue_network"):
        BCQLoss(single)
    lag = BCQLoss(single, critic, lagrangian=True, cost_qvalue_network=QValueEnsemble(OBS, ACT, 2, (8,)), cost_limit=5.0)
    assert lag.pid_lagrangian.threshold == pytest.approx(per_step_cost_threshold(5.0, 0.99, 1000))


# ----------------------------------------------------------------------------- learning
def bandit_data(n: int, seed: int) -> TensorDict:
    """One-step contextual bandit with two behaviour modes, A = (0.6, 0.6) and B = -A.

    Reward: 1 for the mode that matches sign(s_0), 0 otherwise; cost: 1 for mode A.
    """
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS, generator=g)
    mode_a = torch.rand(n, 1, generator=g) < 0.5
    centre = torch.where(mode_a, 0.6, -0.6).expand(n, ACT)
    action = (centre + 0.05 * torch.randn(n, ACT, generator=g)).clamp(-1, 1)
    good = (obs[:, :1] > 0) == mode_a
    return TensorDict(
        {
            "observation": obs,
            "action": action,
            ("next", "observation"): torch.randn(n, OBS, generator=g),
            ("next", "reward"): good.float(),
            ("next", "terminated"): torch.ones(n, 1, dtype=torch.bool),
            ("next", "cost"): mode_a.float(),
        },
        [n],
    )


def train(loss: BCQLoss, data: TensorDict, steps: int, seed: int = 0) -> None:
    torch.manual_seed(seed)
    updater = SoftUpdate(loss, tau=0.05)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-3)
    for _ in range(steps):
        batch = data[torch.randint(0, data.shape[0], (128,))]
        out = loss(batch)
        optim.zero_grad(set_to_none=True)
        sum(out[k] for k in loss.out_keys).backward()
        optim.step()
        updater.step()
        if loss.lagrangian:
            loss.update_lagrangian(out["cost_value_estimate"])


def test_bcq_learns_the_best_in_distribution_action():
    data = bandit_data(2000, seed=0)
    loss = make_loss(hidden_sizes=(32, 32), vae_hidden_size=32)
    train(loss, data, steps=300)
    test = bandit_data(200, seed=1)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        action = loss.actor(test.select("observation"))["action"]
    target = torch.where(test["observation"][:, :1] > 0, 0.6, -0.6)
    clear = test["observation"][:, 0].abs() > 0.2  # away from the decision boundary
    correct = ((action - target).abs().max(-1).values < 0.25)[clear].float().mean()
    assert correct > 0.9, float(correct)


def test_bcql_trades_reward_for_cost():
    """Mode A is costly: with a zero cost limit BCQL learns to avoid it, unlike BCQ."""
    data = bandit_data(2000, seed=0)
    # Mode A pays 1 in reward when s_0 > 0; make B pay 0.5 there instead of 0
    reward = data["next", "reward"]
    mode_b_good_side = (data["observation"][:, :1] > 0) & (data["next", "cost"] == 0)
    data["next", "reward"] = torch.where(mode_b_good_side, torch.full_like(reward, 0.5), reward)
    test = bandit_data(200, seed=1)
    positive = test["observation"][:, 0] > 0.2  # clearly on the side where mode A pays more
    chose_a = {}
    for lagrangian in (False, True):
        kwargs = dict(cost_limit=0.0, episode_length=1, pid_gains=(1.0, 0.05, 0.0)) if lagrangian else {}
        loss = make_loss(lagrangian, hidden_sizes=(32, 32), vae_hidden_size=32, **kwargs)
        train(loss, data, steps=200)
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            action = loss.actor(test.select("observation"))["action"]
        chose_a[lagrangian] = float((action[positive].mean(-1) > 0).float().mean())
    assert chose_a[False] > 0.9, chose_a
    assert chose_a[True] < 0.1, chose_a
