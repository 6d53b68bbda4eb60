"""Tests of the CDT baseline: model, segments, actor, loss (issue 7)."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cpf.data.trajectory_segments import trajectory_segment_buffer
from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
from torchrl_cpf.modules.cdt_actor import CDTActor
from torchrl_cpf.modules.constrained_decision_transformer import ConstrainedDecisionTransformer
from torchrl_cpf.objectives.cdt_loss import CDTLoss

torch.set_num_threads(1)

OBS, ACT, K = 5, 2, 4


def small_model(**kwargs) -> ConstrainedDecisionTransformer:
    options = dict(context_length=K, max_timestep=50, embedding_dim=16, num_layers=2,
                   num_heads=2, dropout=0.0)
    options.update(kwargs)
    return ConstrainedDecisionTransformer(OBS, ACT, **options)


def random_inputs(batch: int = 3, steps: int = K, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [
        torch.randn(batch, steps, OBS, generator=g),
        torch.rand(batch, steps, ACT, generator=g) * 2 - 1,
        torch.randn(batch, steps, 1, generator=g) * 10,
        torch.randn(batch, steps, 1, generator=g) * 10,
        torch.randint(0, 50, (batch, steps, 1), generator=g),
    ]


def segment_batch(batch: int = 6, seed: int = 0) -> TensorDict:
    obs, act, rtg, ctg, t = random_inputs(batch, K, seed)
    g = torch.Generator().manual_seed(seed + 1)
    mask = torch.ones(batch, K, 1, dtype=torch.bool)
    mask[0, 2:] = False
    return TensorDict({"observation": obs, "action": act, "reward_to_go": rtg,
                       "cost_to_go": ctg, "timestep": t, "mask": mask,
                       ("next", "cost"): torch.randint(0, 2, (batch, K, 1), generator=g).float()},
                      [batch, K])


# ------------------------------------------------------------------ model
def test_causal_mask_brute_force():
    """Perturbing any input of step j leaves every prediction of steps < j unchanged."""
    torch.manual_seed(0)
    model = small_model().eval()
    with torch.no_grad():  # away from the GPT initialisation (zero biases), as after training
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    inputs = random_inputs()
    base = model(*inputs)
    for kind in range(4):  # observation, action, reward-to-go, cost-to-go
        for j in range(K):
            changed = [x.clone() for x in inputs]
            changed[kind][:, j] += 3.0
            out = model(*changed)
            for name, a, b in zip(("loc", "scale", "cost_logits"), base, out):
                assert torch.allclose(a[:, :j], b[:, :j], atol=1e-6), (kind, j, name)
            # the action of step j is invisible to the action prediction of step j ...
            if kind == 1:
                assert torch.allclose(base[0][:, j], out[0][:, j], atol=1e-6)
                # ... but seen by the cost prediction of step j
                assert not torch.allclose(base[2][:, j], out[2][:, j], atol=1e-6)
            else:  # the step's own targets and observation do reach its action
                assert not torch.allclose(base[0][:, j], out[0][:, j], atol=1e-6), (kind, j)
    changed = [x.clone() for x in inputs]
    changed[4][:, 2] = (changed[4][:, 2] + 7) % 50  # a timestep is an input of its step too
    out = model(*changed)
    assert torch.allclose(base[0][:, :2], out[0][:, :2], atol=1e-6)
    assert not torch.allclose(base[0][:, 2], out[0][:, 2], atol=1e-6)


def test_prefix_equals_padded_sequence():
    """A shorter sequence gives the same outputs as its first steps inside a longer one."""
    model = small_model().eval()
    inputs = random_inputs()
    full = model(*inputs)
    short = model(*[x[:, :2] for x in inputs])
    for a, b in zip(full, short):
        assert torch.allclose(a[:, :2], b, atol=1e-5)


@pytest.mark.parametrize("kwargs, match", [
    (dict(context_length=0), "context_length"),
    (dict(num_heads=3), "num_heads=3 must divide embedding_dim=16"),
    (dict(dropout=1.0), "dropout"),
    (dict(action_head="beta"), "action_head"),
    (dict(max_timestep=-1), "max_timestep"),
])
def test_model_bad_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        small_model(**kwargs)


def test_model_bad_inputs():
    model = small_model()
    obs, act, rtg, ctg, t = random_inputs()
    with pytest.raises(ValueError, match="observation width 4"):
        model(obs[..., :4], act, rtg, ctg, t)
    with pytest.raises(ValueError, match="action has shape"):
        model(obs, act[..., :1], rtg, ctg, t)
    with pytest.raises(ValueError, match="context_length=4"):
        model(*random_inputs(steps=K + 1))
    with pytest.raises(TypeError, match="integer"):
        model(obs, act, rtg, ctg, t.float())
    with pytest.raises(ValueError, match="max_timestep=50"):
        model(obs, act, rtg, ctg, t + 50)


# ------------------------------------------------------------------ segments
def _episodes_data() -> TensorDict:
    g = torch.Generator().manual_seed(3)
    lengths = [3, 6, 2]  # the last episode has no done flag: it ends with the data
    n = sum(lengths)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[2], done[8] = True, True
    return TensorDict({
        "observation": torch.randn(n, OBS, generator=g),
        "action": torch.rand(n, ACT, generator=g) * 2 - 1,
        ("next", "reward"): torch.randn(n, 1, generator=g),
        ("next", "cost"): torch.randint(0, 2, (n, 1), generator=g).float(),
        ("next", "done"): done,
    }, [n])


def test_segments_match_hand_computation():
    data = _episodes_data()
    n = data.batch_size[0]
    rb = trajectory_segment_buffer(data, K)
    episodes = [(0, 3), (3, 9), (9, 11)]
    segments = rb[torch.arange(n)]
    assert segments.batch_size == torch.Size([n, K])
    reward = data["next", "reward"].squeeze(-1).tolist()
    cost = data["next", "cost"].squeeze(-1).tolist()
    for i in range(n):
        lo, hi = next(e for e in episodes if e[0] <= i < e[1])
        for k in range(K):
            row = i + k
            real = row < hi
            assert bool(segments["mask"][i, k]) == real
            if not real:
                assert float(segments["observation"][i, k].abs().sum()) == 0.0
                continue
            assert torch.equal(segments["observation"][i, k], data["observation"][row])
            assert torch.equal(segments["action"][i, k], data["action"][row])
            assert int(segments["timestep"][i, k]) == row - lo
            assert float(segments["reward_to_go"][i, k]) == pytest.approx(sum(reward[row:hi]), abs=1e-5)
            assert float(segments["cost_to_go"][i, k]) == sum(cost[row:hi])


def test_segments_from_replay_buffer_and_sampling():
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    data = _episodes_data()
    source = TensorDictReplayBuffer(storage=LazyTensorStorage(data.batch_size[0]))
    source.extend(data)
    rb = trajectory_segment_buffer(source, K, batch_size=7)
    sample = rb.sample()
    assert sample.batch_size == torch.Size([7, K])
    direct = trajectory_segment_buffer(data, K)[sample["segment_start"][:, 0]]
    assert torch.equal(sample["reward_to_go"], direct["reward_to_go"])


def test_cost_weighting_frequencies():
    """Episodes are drawn in proportion to max(0, c - C), start rows uniformly inside."""
    n = 6  # episode A rows 0-1 (cost 0), B rows 2-4 (cost 1), C row 5 (cost 3)
    data = TensorDict({
        "observation": torch.zeros(n, 1), "action": torch.zeros(n, 1),
        ("next", "reward"): torch.zeros(n, 1),
        ("next", "cost"): torch.tensor([[0.], [0.], [1.], [0.], [0.], [3.]]),
        ("next", "done"): torch.tensor([[0], [1], [0], [0], [1], [1]]).bool(),
    }, [n])
    torch.manual_seed(0)
    rb = trajectory_segment_buffer(data, 2, batch_size=30000, cost_weighting=2.0)
    starts = rb.sample()["segment_start"][:, 0]
    freq = torch.bincount(starts, minlength=n).double() / starts.numel()
    expected = torch.tensor([1 / 3, 1 / 3, 1 / 9, 1 / 9, 1 / 9, 0.0], dtype=torch.float64)
    assert freq[5] == 0
    assert torch.allclose(freq, expected, atol=0.012)  # ~4.5 standard errors


def test_segments_bad_inputs():
    data = _episodes_data()
    with pytest.raises(ValueError, match="context_length"):
        trajectory_segment_buffer(data, 0)
    with pytest.raises(ValueError, match="'done'"):
        trajectory_segment_buffer(data.exclude(("next", "done")), K)
    with pytest.raises(TypeError, match="TensorDict"):
        trajectory_segment_buffer({"observation": 1}, K)
    with pytest.raises(ValueError, match="cost_weighting=0.5 gives every episode weight 0"):
        trajectory_segment_buffer(data.set(("next", "cost"), torch.ones(11, 1)), K,
                                  cost_weighting=0.5)


# ------------------------------------------------------------------ actor
def _toy_env(horizon: int, reward: float = 5.0, cost: float = 2.0) -> tuple[TransformedEnv, int]:
    base = ToyNavigationEnv(num_envs=2, horizon=horizon, seed=0)
    obs_dim = base.observation_spec["observation"].shape[-1]
    return TransformedEnv(base, CDTActor.target_transforms(reward, cost)), obs_dim


def test_actor_bookkeeping_over_rollout_with_resets():
    horizon, steps, k = 5, 12, 3
    env, obs_dim = _toy_env(horizon)
    torch.manual_seed(0)
    model = ConstrainedDecisionTransformer(obs_dim, 2, context_length=k, max_timestep=horizon,
                                           embedding_dim=16, num_layers=1, num_heads=2)
    actor = CDTActor(model).eval()
    td = env.rollout(steps, actor, break_when_any_done=False)
    step = td["step_count"].squeeze(-1)
    assert step[0].tolist() == [t % horizon for t in range(steps)]
    rtg, ctg = td["reward_to_go"], td["cost_to_go"]
    for t in range(steps):
        if t % horizon == 0:  # a new episode starts at the targets
            assert torch.all(rtg[:, t] == 5.0) and torch.all(ctg[:, t] == 2.0)
        else:
            assert torch.allclose(rtg[:, t], rtg[:, t - 1] - td["next", "reward"][:, t - 1])
            assert torch.equal(ctg[:, t], ctg[:, t - 1] - td["next", "cost"][:, t - 1])
    # every action equals the model's prediction on the episode's last <= k steps, recomputed
    for t in range(steps):
        lo = max(t - t % horizon, t - k + 1)
        window = slice(lo, t + 1)
        acts = td["action"][:, window].clone()
        acts[:, -1] = 0.0
        loc = model(td["observation"][:, window], acts, rtg[:, window], ctg[:, window],
                    td["step_count"][:, window])[0][:, -1]
        assert torch.allclose(td["action"][:, t], loc.clamp(-1, 1), atol=1e-5), t
    assert actor.context_size.tolist() == [min(k, (steps - 1) % horizon + 1)] * 2


def test_actor_new_cost_target_without_retraining():
    env, obs_dim = _toy_env(horizon=6)
    torch.manual_seed(1)
    model = ConstrainedDecisionTransformer(obs_dim, 2, context_length=3, max_timestep=6,
                                           embedding_dim=16, num_layers=1, num_heads=2)
    actor = CDTActor(model).eval()
    env.set_seed(0)
    low = env.rollout(3, actor)
    CDTActor.set_targets(env, cost=40.0)
    actor.reset_context()
    env.set_seed(0)
    high = env.rollout(3, actor)
    assert torch.all(high["cost_to_go"][:, 0] == 40.0)
    assert torch.equal(low["observation"][:, 0], high["observation"][:, 0])
    assert not torch.allclose(low["action"][:, 0], high["action"][:, 0])


def test_actor_sampling_follows_exploration_type():
    env, obs_dim = _toy_env(horizon=6)
    model = ConstrainedDecisionTransformer(obs_dim, 2, context_length=3, max_timestep=6,
                                           embedding_dim=16, num_layers=1, num_heads=2)
    actor = CDTActor(model).eval()
    td = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a = actor(td.clone())["action"]
        b = actor(td.clone())["action"]
    assert torch.equal(a, b)
    with set_exploration_type(ExplorationType.RANDOM):
        c = actor(td.clone())["action"]
    assert not torch.equal(a, c)


def test_actor_bad_inputs():
    model = small_model()
    actor = CDTActor(model)
    td = TensorDict({"observation": torch.zeros(2, OBS), "reward_to_go": torch.zeros(2, 1),
                     "cost_to_go": torch.zeros(2, 1),
                     "step_count": torch.zeros(2, 1, dtype=torch.long)}, [2])
    with pytest.raises(ValueError, match="'cost_to_go'"):
        actor(td.exclude("cost_to_go"))
    with pytest.raises(ValueError, match="trailing width of 5"):
        actor(td.set("observation", torch.zeros(2, 3)))
    with pytest.raises(TypeError, match="ConstrainedDecisionTransformer"):
        CDTActor(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="no TargetReturn writing 'cost_to_go'"):
        CDTActor.set_targets(ToyNavigationEnv(), cost=3.0)


# ------------------------------------------------------------------ loss
def test_loss_keys_and_set_keys():
    torch.manual_seed(0)
    loss = CDTLoss(small_model())
    assert loss.out_keys == ["loss_action", "loss_temperature", "loss_cost"]
    batch = segment_batch()
    reference = loss(batch)
    loss.set_keys(observation="obs", cost="unsafe", mask="valid")
    assert loss.in_keys[0] == "obs" and ("next", "unsafe") in loss.in_keys
    renamed = batch.clone().rename_key_("observation", "obs").rename_key_("mask", "valid")
    renamed.rename_key_(("next", "cost"), ("next", "unsafe"))
    out = loss(renamed)
    for key in loss.out_keys:
        assert torch.allclose(out[key], reference[key])
    with pytest.raises(ValueError, match="'obs'"):
        loss(batch)
    no_cost = CDTLoss(small_model(action_head="deterministic"), cost_loss_weight=0.0)
    assert no_cost.out_keys == ["loss_action"]
    assert ("next", "cost") not in no_cost.in_keys


def test_loss_padding_is_ignored():
    loss = CDTLoss(small_model())
    batch = segment_batch()
    out = loss(batch)
    changed = batch.clone()
    changed["action"][0, 2:] += 5.0  # padded steps of row 0 (mask False)
    changed["next", "cost"][0, 2:] = 1 - changed["next", "cost"][0, 2:]
    out2 = loss(changed)
    for key in ("loss_action", "loss_cost", "loss_temperature"):
        assert torch.allclose(out[key], out2[key]), key


def test_loss_gradients_flow_only_where_they_should():
    loss = CDTLoss(small_model())
    net = loss.actor_network
    out = loss(segment_batch())

    def grads(term):
        loss.zero_grad(set_to_none=True)
        out[term].backward(retain_graph=True)
        params = dict(net.named_parameters())
        nonzero = {name for name, p in params.items()
                   if p.grad is not None and p.grad.abs().sum() > 0}
        return nonzero, loss.log_temperature.grad

    action, temp_grad = grads("loss_action")
    assert "action_head.weight" in action and "observation_embedding.weight" in action
    assert not any(name.startswith("cost_head") for name in action)
    assert temp_grad is None or float(temp_grad.abs()) == 0.0
    cost, temp_grad = grads("loss_cost")
    assert "cost_head.weight" in cost and "action_embedding.weight" in cost
    assert not any(name.startswith("action_head") for name in cost)
    assert temp_grad is None or float(temp_grad.abs()) == 0.0
    temperature, temp_grad = grads("loss_temperature")
    assert temperature == set() and float(temp_grad.abs()) > 0


@pytest.mark.parametrize("head", ["deterministic", "gaussian"])
def test_loss_decreases_on_tiny_dataset(head):
    """Actions are a fixed function of the observation: the model learns to imitate them."""
    g = torch.Generator().manual_seed(0)
    n = 120
    obs = torch.randn(n, OBS, generator=g)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[19::20] = True
    data = TensorDict({"observation": obs, "action": torch.tanh(obs[:, :ACT] - obs[:, 2:4]),
                       ("next", "reward"): obs[:, :1], ("next", "cost"): (obs[:, 4:5] > 0).float(),
                       ("next", "done"): done}, [n])
    torch.manual_seed(0)
    loss = CDTLoss(small_model(action_head=head, num_layers=1, max_timestep=20))
    rb = trajectory_segment_buffer(data, K, batch_size=32)
    optimizer = torch.optim.Adam(loss.parameters(), lr=3e-3)
    eval_batch = rb[torch.arange(n)]
    with torch.no_grad():
        before = loss(eval_batch)
    for _ in range(150):
        out = loss(rb.sample())
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
    with torch.no_grad():
        after = loss(eval_batch)
    assert float(after["action_mse"]) < 0.3 * float(before["action_mse"])
    assert float(after["cost_nll"]) < float(before["cost_nll"])


def test_loss_bad_inputs():
    with pytest.raises(TypeError, match="ConstrainedDecisionTransformer"):
        CDTLoss(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="cost_loss_weight"):
        CDTLoss(small_model(), cost_loss_weight=-1.0)
    with pytest.raises(ValueError, match="init_temperature"):
        CDTLoss(small_model(), init_temperature=0.0)
    loss = CDTLoss(small_model())
    batch = segment_batch()
    with pytest.raises(ValueError, match="'timestep'"):
        loss(batch.exclude("timestep"))
    with pytest.raises(ValueError, match="segments"):
        loss(batch[:, 0])
