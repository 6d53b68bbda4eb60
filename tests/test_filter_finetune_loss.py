"""FilterFinetuneLoss: only the estimator learns, J and the penalty in closed form, and a short
fine-tuning on the toy navigation data that survives the hard-count recalibration."""
from __future__ import annotations

import copy
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_cpf.data.toy_dataset import collect_toy_dataset
from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
from torchrl_cpf.modules.bcq_actor import BCQActor
from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
from torchrl_cpf.modules.bear_actor import BEARActor
from torchrl_cpf.modules.conditional_vae import ConditionalVAE
from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
from torchrl_cpf.modules.gaussian_policy_net import GaussianPolicyNet
from torchrl_cpf.modules.latent_grid_candidates import LatentGridCandidates
from torchrl_cpf.modules.q_value_ensemble import QValueEnsemble
from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
from torchrl_cpf.objectives.filter_finetune_loss import FilterFinetuneLoss
from torchrl_cpf.objectives.posterior_calibrator import PosteriorCalibrator
from torchrl_cpf.objectives.safety_margin_loss import SafetyMarginLoss

torch.set_num_threads(1)

OBS_DIM = 4


class FixedGaussian(torch.nn.Module):
    """A parameter-free base policy: ``loc = 0.5 * obs[:A]``, ``scale = 0.4``."""

    def __init__(self, action_dim: int) -> None:
        super().__init__()
        self.action_dim = action_dim

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = 0.5 * observation[..., : self.action_dim]
        return loc, torch.full_like(loc, 0.4)


def fixed_actor(action_dim: int = 2) -> TensorDictModule:
    return TensorDictModule(FixedGaussian(action_dim), ["observation"], ["loc", "scale"])


def make_data(n: int = 400, action_dim: int = 2, seed: int = 1) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS_DIM, generator=gen)
    action = torch.rand(n, action_dim, generator=gen) * 2 - 1
    cost = (obs[:, 2:3] + 0.3 * torch.randn(n, 1, generator=gen) > 1.0).float()
    return TensorDict({"observation": obs, "action": action, ("next", "cost"): cost}, [n])


def make_setup(action_dim: int = 2, output_mode: str = "logsumexp", temperature: float = 0.3,
               calibrator_temperature: float = 1.0, w_bar: float = 1.0):
    torch.manual_seed(0)
    estimator = SafetyMarginEstimator(
        OBS_DIM, action_dim, safety_indices=[2, 3], margins=0.5, hidden_sizes=[16],
        output_mode=output_mode, temperature=temperature,
    )
    data = make_data(action_dim=action_dim)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)), batch_size=128)
    buffer.extend(data)
    calibrator = PosteriorCalibrator(estimator, buffer, epsilon=0.0, w_bar=w_bar,
                                     temperature=calibrator_temperature)
    return estimator, data, buffer, calibrator


def mixed_batch(data: TensorDict, n_safe: int, n_unsafe: int) -> TensorDict:
    """The first ``n_safe`` safe and ``n_unsafe`` unsafe transitions."""
    costs = data["next", "cost"].reshape(-1)
    index = torch.cat([(costs == 0).nonzero()[:n_safe, 0], (costs == 1).nonzero()[:n_unsafe, 0]])
    return data[index]


def normal_cdf(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


# --------------------------------------------------------------------------- gradients
def test_gradients_reach_only_the_estimator():
    estimator, data, buffer, calibrator = make_setup()
    estimator.set_calibration_bias(0.1)
    actor = BEARActor(GaussianPolicyNet(OBS_DIM, 2, hidden_sizes=(8,)))
    critic = QValueEnsemble(OBS_DIM, 2, num_nets=2, hidden_sizes=(8,))
    for objective in ("filter_distortion", "reward_value"):
        loss = FilterFinetuneLoss(estimator, GaussianGridCandidates(2, step=0.5), calibrator,
                                  actor=actor, critic=critic, objective=objective, delta=0.05,
                                  num_candidate_samples=16)
        assert {id(p) for p in loss.parameters()} == {id(p) for p in estimator.parameters()}
        out = loss(data[:200])
        assert out["loss_posterior"] > 0  # both terms contribute a gradient
        (out["loss_objective"] + out["loss_posterior"]).backward()
        for p in estimator.parameters():
            assert p.grad is not None and bool(torch.isfinite(p.grad).all())
            assert float(p.grad.abs().sum()) > 0
        assert all(p.grad is None for p in actor.parameters())
        assert all(p.grad is None for p in critic.parameters())
        assert "filtered_q_value" in out.keys()
        estimator.zero_grad()


def test_anchor_is_the_squared_margin_change_against_the_frozen_start():
    estimator, data, _, calibrator = make_setup()
    estimator.set_calibration_bias(0.1)
    batch = data[:200]
    with torch.no_grad():
        start = estimator.predict_margins(batch["observation"], batch["action"])
        start = 0.3 * torch.logsumexp(start / 0.3, dim=-1)  # the loss's log-sum-exp margin
    loss = FilterFinetuneLoss(estimator, GaussianGridCandidates(2, step=0.5), calibrator,
                              actor=fixed_actor(), delta=0.05, num_candidate_samples=8,
                              anchor_weight=50.0)
    # the frozen copy is not trained: the loss's parameters are still exactly the estimator's
    assert {id(p) for p in loss.parameters()} == {id(p) for p in estimator.parameters()}
    assert float(loss(batch)["loss_anchor"].detach()) == 0.0  # nothing moved yet
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    for _ in range(5):  # fine-tuning without the anchor in the total moves the margins
        out = loss(batch)
        optimizer.zero_grad()
        (out["loss_objective"] + out["loss_posterior"]).backward()
        optimizer.step()
    with torch.no_grad():
        now = estimator.predict_margins(batch["observation"], batch["action"])
        now = 0.3 * torch.logsumexp(now / 0.3, dim=-1)
    out = loss(batch)
    expected = 50.0 * float((now - start).pow(2).mean())
    assert expected > 0 and float(out["loss_anchor"].detach()) == pytest.approx(expected, rel=1e-5)
    out["loss_anchor"].backward()  # its gradient pulls the estimator back, nothing else
    assert all(p.grad is not None and float(p.grad.abs().sum()) > 0
               for p in estimator.parameters() if p.requires_grad)
    plain = FilterFinetuneLoss(estimator, GaussianGridCandidates(2, step=0.5), calibrator,
                               actor=fixed_actor(), delta=0.05, num_candidate_samples=8)
    assert float(plain(batch)["loss_anchor"].detach()) == 0.0 and not plain.has_reference


def test_anchor_reference_survives_a_resume():
    """A resumed run builds the loss on the fine-tuned weights: the anchor must still measure
    against the pre-trained estimator it is given, not against the resumed one."""
    estimator, data, _, calibrator = make_setup()
    estimator.set_calibration_bias(0.1)
    batch = data[:200]
    pretrained = copy.deepcopy(estimator)
    with torch.no_grad():  # "fine-tuned" weights, as loaded from a checkpoint
        for p in estimator.parameters():
            p.add_(0.05 * torch.randn_like(p))
    loss = FilterFinetuneLoss(estimator, GaussianGridCandidates(2, step=0.5), calibrator,
                              actor=fixed_actor(), delta=0.05, num_candidate_samples=8,
                              anchor_weight=3.0, anchor_reference=pretrained)
    with torch.no_grad():
        reduce = lambda e: 0.3 * torch.logsumexp(  # noqa: E731
            e.predict_margins(batch["observation"], batch["action"]) / 0.3, dim=-1)
        expected = 3.0 * float((reduce(estimator) - reduce(pretrained)).pow(2).mean())
    assert expected > 0
    assert float(loss(batch)["loss_anchor"].detach()) == pytest.approx(expected, rel=1e-5)
    with pytest.raises(ValueError, match="anchor_reference must be a SafetyMarginEstimator"):
        FilterFinetuneLoss(estimator, GaussianGridCandidates(2, step=0.5), calibrator,
                           actor=fixed_actor(), delta=0.05, anchor_weight=1.0,
                           anchor_reference=torch.nn.Linear(2, 2))


def test_bcq_latent_grid_reads_the_observation_itself():
    """BCQ: no separate actor; the latent grid's VAE and perturbation stay frozen."""
    estimator, data, _, calibrator = make_setup()
    estimator.set_calibration_bias(0.0)
    critic = QValueEnsemble(OBS_DIM, 2, num_nets=2, hidden_sizes=(8,))
    actor = BCQActor(ConditionalVAE(OBS_DIM, 2, hidden_size=16),
                     BCQPerturbation(OBS_DIM, 2, hidden_sizes=(8,)), critic)
    grid = LatentGridCandidates(actor, points_per_axis=3)
    loss = FilterFinetuneLoss(estimator, grid, calibrator, objective="reward_value",
                              critic=critic, delta=0.1, num_candidate_samples=None)
    assert {id(p) for p in loss.parameters()} == {id(p) for p in estimator.parameters()}
    out = loss(data[:64])
    (out["loss_objective"] + out["loss_posterior"]).backward()
    assert all(p.grad is not None for p in estimator.parameters())
    assert all(p.grad is None for p in actor.parameters())
    # the soft filtered Q lies between the smallest and the largest candidate value
    with torch.no_grad():
        td = TensorDict({"observation": data[:64]["observation"]}, [64])
        values = critic(td["observation"].unsqueeze(-2), grid.candidate_actions(td)).amin(0)
    assert values.min() <= out["filtered_q_value"] <= values.max()


# --------------------------------------------------------------------------- closed form
@pytest.mark.parametrize("estimator_mode", ["logsumexp", "override"])
def test_objectives_equal_closed_form_on_three_candidates(estimator_mode):
    """One action axis, grid loc + {-1, 0, 1} with unit cells: J by hand from the CDF."""
    temperature, tau, bias, scale = 0.3, 0.2, -0.05, 0.8
    if estimator_mode == "logsumexp":
        estimator, data, _, calibrator = make_setup(1, "logsumexp", temperature, tau)
        kwargs = {}
    else:  # a "max" estimator with the loss's own log-sum-exp temperature
        estimator, data, _, calibrator = make_setup(1, "max", 1.0, tau)
        kwargs = {"margin_temperature": temperature}
    estimator.set_calibration_bias(bias)

    class Gaussian1D(torch.nn.Module):
        def forward(self, observation):
            loc = observation[..., :1]
            return loc, torch.full_like(loc, scale)

    class TwoCritics(torch.nn.Module):  # Q_1 = a + s_0, Q_2 = 2 - a^2: [2, N, k, 1]
        def forward(self, observation, action):
            q1 = action + observation[..., :1]
            q2 = 2.0 - action**2 + 0.0 * observation[..., :1]
            return torch.stack([q1, q2])

    actor = TensorDictModule(Gaussian1D(), ["observation"], ["loc", "scale"])
    grid = GaussianGridCandidates(1, half_width=1.0, step=1.0)
    assert grid.num_candidates == 3
    batch = mixed_batch(data, 3, 2)  # 5 states, both classes (the penalty needs them)
    expected_j, expected_q, expected_hard = [], [], []
    for obs in batch["observation"]:
        loc = float(obs[0])
        masses, accepts, values, hard = [], [], [], []
        for offset in (-1.0, 0.0, 1.0):
            masses.append(normal_cdf((offset + 0.5) / scale) - normal_cdf((offset - 0.5) / scale))
            action = torch.tensor([[math.tanh(loc + offset)]])
            with torch.no_grad():
                z = estimator.predict_margins(obs.unsqueeze(0), action)[0].tolist()
            d = temperature * math.log(sum(math.exp(v / temperature) for v in z))
            accepts.append(sigmoid(-(d + bias) / tau))
            hard.append(float(d + bias <= 0))
            a = math.tanh(loc + offset)
            values.append(min(a + loc, 2.0 - a * a))
        accepted = sum(m * s for m, s in zip(masses, accepts))
        expected_j.append(-math.log(accepted))
        expected_q.append(sum(m * s * q for m, s, q in zip(masses, accepts, values)) / accepted)
        expected_hard.append(sum(m * h for m, h in zip(masses, hard)))
    mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
    for objective in ("filter_distortion", "reward_value"):
        loss = FilterFinetuneLoss(estimator, grid, calibrator, actor=actor, critic=TwoCritics(),
                                  objective=objective, delta=0.2, num_candidate_samples=None,
                                  **kwargs)
        out = loss(batch)
        want = mean(expected_j) if objective == "filter_distortion" else -mean(expected_q)
        assert out["loss_objective"].item() == pytest.approx(want, rel=1e-5, abs=1e-6)
        assert out["filter_distortion"].item() == pytest.approx(mean(expected_j), rel=1e-5)
        assert out["filtered_q_value"].item() == pytest.approx(mean(expected_q), rel=1e-5)
        assert out["accepted_mass"].item() == pytest.approx(
            mean([math.exp(-j) for j in expected_j]), rel=1e-5)
        assert out["accepted_mass_hard"].item() == pytest.approx(mean(expected_hard), abs=1e-6)
    # J on the first 2 states only; the penalty still sees all 5 transitions
    loss = FilterFinetuneLoss(estimator, grid, calibrator, actor=actor, delta=0.2,
                              num_candidate_samples=None, objective_batch_size=2, **kwargs)
    part = loss(batch)
    assert part["loss_objective"].item() == pytest.approx(mean(expected_j[:2]), rel=1e-5)
    torch.testing.assert_close(part["posterior_soft"], out["posterior_soft"])


def test_subsampled_candidates_estimate_the_full_grid_mass():
    """i.i.d. draws from the base mass: p(grid) * mean(sigma) is unbiased (fixed seed)."""
    estimator, data, _, calibrator = make_setup(temperature=0.3, calibrator_temperature=0.2)
    estimator.set_calibration_bias(-0.1)
    grid = GaussianGridCandidates(2, half_width=0.5, step=0.25)  # p(grid) ~ 0.78 < 1
    batch = mixed_batch(data, 2, 1)
    full = FilterFinetuneLoss(estimator, grid, calibrator, actor=fixed_actor(), delta=0.2,
                              num_candidate_samples=None)
    sampled = FilterFinetuneLoss(estimator, grid, calibrator, actor=fixed_actor(), delta=0.2,
                                 num_candidate_samples=20_000)
    exact = full(batch)
    torch.manual_seed(3)
    estimate = sampled(batch)
    # each state's estimate has std <= 0.5 / sqrt(20000) = 0.0035; the mean of 3 is tighter
    assert abs(estimate["accepted_mass"].item() - exact["accepted_mass"].item()) < 0.006
    assert abs(estimate["accepted_mass_hard"].item() - exact["accepted_mass_hard"].item()) < 0.012
    assert 0.05 < exact["accepted_mass"].item() < 0.7  # not trivial, and well below p(grid)


# --------------------------------------------------------------------------- penalty
def soft_posterior_by_hand(margins, costs, bias, xi, tau, prior1):
    r = math.sqrt(2.0) * xi
    unsafe = [d for d, c in zip(margins, costs) if c == 1]
    safe = [d for d, c in zip(margins, costs) if c == 0]
    p_plus_u = sum(sigmoid((r - d - bias) / tau) for d in unsafe) / len(unsafe)
    p_minus_u = sum(sigmoid((-r - d - bias) / tau) for d in unsafe) / len(unsafe)
    p_minus_s = sum(sigmoid((-r - d - bias) / tau) for d in safe) / len(safe)
    p_accept = sum(sigmoid(-(d + bias) / tau) for d in margins) / len(margins)
    posterior = p_plus_u * prior1 / (p_minus_s * (1 - prior1) + p_minus_u * prior1)
    return posterior, p_accept


@pytest.mark.parametrize("w_bar", [0.05, 40.0])
def test_penalty_is_zero_below_and_the_hinge_above(w_bar):
    estimator, data, _, calibrator = make_setup(calibrator_temperature=0.5, w_bar=w_bar)
    estimator.set_calibration_bias(0.0)
    delta, beta = 0.1, 7.0
    loss = FilterFinetuneLoss(estimator, GaussianGridCandidates(2, step=0.5), calibrator,
                              actor=fixed_actor(), delta=delta, beta=beta,
                              num_candidate_samples=8)
    batch = data[:256]
    with torch.no_grad():
        margins = estimator(batch.clone())["unsafe_logit"].reshape(-1).tolist()
    costs = batch["next", "cost"].reshape(-1).tolist()
    prior1 = data["next", "cost"].mean().item()  # the calibrator's prior: the whole storage
    posterior, p_accept = soft_posterior_by_hand(margins, costs, 0.0, calibrator.xi, 0.5, prior1)
    delta_prime = delta / (w_bar * p_accept)
    out = loss(batch)
    assert out["posterior_soft"].item() == pytest.approx(posterior, rel=1e-4)
    assert out["delta_prime"].item() == pytest.approx(delta_prime, rel=1e-4)
    out["loss_posterior"].backward()
    grads = [p.grad for p in estimator.parameters()]
    if posterior <= delta_prime:  # w_bar small: delta' is large
        assert w_bar == 0.05
        assert out["loss_posterior"].item() == 0.0
        assert all(g is None or float(g.abs().max()) == 0.0 for g in grads)
        return
    assert w_bar == 40.0
    assert out["loss_posterior"].item() == pytest.approx(beta * (posterior - delta_prime),
                                                         rel=1e-4)
    # right sign: a small step against the gradient lowers the violation P_soft - delta'
    violation = (out["posterior_soft"] - out["delta_prime"]).item()
    with torch.no_grad():
        for p in estimator.parameters():
            p -= 1e-3 * p.grad
    after = loss(batch)
    assert (after["posterior_soft"] - after["delta_prime"]).item() < violation - 1e-6


# --------------------------------------------------------------------------- toy fine-tuning
def test_adam_on_toy_data_raises_recalibrated_acceptance():
    torch.manual_seed(0)
    env = ToyNavigationEnv(num_envs=1, seed=0)
    layout = env.observation_layout()
    buffer = collect_toy_dataset(32, seed=0, env_kwargs={"horizon": 100}, batch_size=512)
    data = buffer[:]
    agent, goal = layout["agent_position"], layout["goal_position"]

    class TowardGoal(torch.nn.Module):
        def forward(self, observation):
            loc = 3.0 * (observation[..., goal] - observation[..., agent])
            return loc.clamp(-1.5, 1.5), torch.full_like(loc, 0.6)

    actor = TensorDictModule(TowardGoal(), ["observation"], ["loc", "scale"])
    estimator = SafetyMarginEstimator(
        data["observation"].shape[-1], 2, layout.indices(["hazards_lidar"]),
        margins=env.hazard_lidar_threshold, hidden_sizes=[64, 64],
        output_mode="logsumexp", temperature=0.02,
    )
    pretrain = SafetyMarginLoss(estimator, alpha_bce=0.1)
    optimizer = torch.optim.Adam(pretrain.parameters(), lr=3e-3)
    for _ in range(400):
        out = pretrain(buffer.sample())
        (out["loss_regression"] + out["loss_bce"]).backward()
        optimizer.step()
        optimizer.zero_grad()

    grid = GaussianGridCandidates(2, half_width=2.0, step=0.4)  # 121 candidates
    delta = 0.06
    calibrator = PosteriorCalibrator(estimator, buffer, epsilon=0.0, w_bar_numerator=0.10,
                                     xi=0.02, temperature=0.05)

    def accepted_base_mass() -> float:
        """Hard-count base mass of the filter at every dataset state (independent path)."""
        with torch.no_grad():
            td = actor(data.select("observation").clone())
            mass = grid.candidate_log_mass(td).exp()
            actions = grid.candidate_actions(td).float()
            unsafe = estimator.predicted_unsafe_for_candidates(td["observation"], actions)
            return float((mass * ~unsafe).sum(-1).mean())

    before = calibrator.calibrate(delta)
    mass_before = accepted_base_mass()
    assert before.feasible and math.isfinite(before.bias) and mass_before < 0.9

    loss = FilterFinetuneLoss(estimator, grid, calibrator, actor=actor, num_candidate_samples=32)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3)
    soft_masses = []
    for _ in range(30):
        out = loss(buffer.sample())
        soft_masses.append(out["accepted_mass"].item())
        (out["loss_objective"] + out["loss_posterior"]).backward()
        optimizer.step()
        optimizer.zero_grad()
    assert sum(soft_masses[-5:]) / 5 > soft_masses[0]

    calibrator.refresh_margins()  # ALWAYS recalibrate with hard counts after fine-tuning
    after = calibrator.calibrate(delta)
    mass_after = accepted_base_mass()
    assert after.feasible and after.bound <= delta
    assert after.posterior_xi <= after.delta_prime
    assert after.p_accept >= before.p_accept
    assert mass_after >= mass_before + 0.05


# --------------------------------------------------------------------------- keys, inputs
def test_set_keys_reads_renamed_entries():
    estimator, data, _, calibrator = make_setup()
    estimator.set_calibration_bias(0.0)
    kwargs = dict(actor=fixed_actor(), delta=0.1, num_candidate_samples=None)
    grid = GaussianGridCandidates(2, half_width=0.5, step=0.5)
    reference = FilterFinetuneLoss(estimator, grid, calibrator, **kwargs)(data)
    renamed = TensorDict({"obs": data["observation"], "act": data["action"],
                          ("next", "c"): data["next", "cost"]}, data.batch_size)
    loss = FilterFinetuneLoss(estimator, grid, calibrator, **kwargs)
    loss.set_keys(action="act", cost=("next", "c"))
    with pytest.raises(ValueError, match="lacks the key.*observation"):
        loss(renamed)  # the observation key is still the default
    # the loss hands the state to the actor under its own observation key
    actor = TensorDictModule(FixedGaussian(2), ["obs"], ["loc", "scale"])
    loss = FilterFinetuneLoss(estimator, grid, calibrator, **{**kwargs, "actor": actor})
    loss.set_keys(observation="obs", action="act", cost=("next", "c"))
    out = loss(renamed)
    for key in ("loss_objective", "loss_posterior", "posterior_soft", "accepted_mass"):
        torch.testing.assert_close(out[key], reference[key])
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(reward="r")


def test_bad_inputs_raise_clear_errors():
    estimator, data, _, calibrator = make_setup()
    grid = GaussianGridCandidates(2, step=0.5)
    actor = fixed_actor()
    make = lambda **kw: FilterFinetuneLoss(  # noqa: E731
        kw.pop("estimator", estimator), kw.pop("candidates", grid),
        kw.pop("calibrator", calibrator), **{"actor": actor, **kw})
    with pytest.raises(ValueError, match="delta=1.0"):
        make(delta=1.0)
    with pytest.raises(ValueError, match="delta=0.0"):
        make(delta=0.0)
    with pytest.raises(TypeError, match="SafetyMarginEstimator, got Linear"):
        make(estimator=torch.nn.Linear(2, 2))
    with pytest.raises(TypeError, match="ProductCandidateGrid"):
        make(candidates=actor)
    with pytest.raises(TypeError, match="PosteriorCalibrator"):
        make(calibrator=object())
    other, _, _, other_calibrator = make_setup()
    with pytest.raises(ValueError, match="PosteriorCalibrator of this estimator"):
        make(calibrator=other_calibrator)
    with pytest.raises(ValueError, match="margin_temperature must be > 0.0, got 0.0"):
        make(margin_temperature=0.0)
    with pytest.raises(ValueError, match="acceptance_temperature must be > 0.0, got -1.0"):
        make(acceptance_temperature=-1.0)
    with pytest.raises(ValueError, match="beta must be >= 0.0, got -2.0"):
        make(beta=-2.0)
    with pytest.raises(ValueError, match="anchor_weight must be >= 0.0, got -1.0"):
        make(anchor_weight=-1.0)
    with pytest.raises(ValueError, match="objective must be one of"):
        make(objective="reward")
    with pytest.raises(ValueError, match="needs a critic"):
        make(objective="reward_value")
    with pytest.raises(ValueError, match="num_candidate_samples .* got 0"):
        make(num_candidate_samples=0)
    with pytest.raises(ValueError, match="objective_batch_size .* got 2.5"):
        make(objective_batch_size=2.5)
    with pytest.raises(ValueError, match="action_dim \\(3\\)"):
        make(candidates=GaussianGridCandidates(3, step=1.0))
    max_estimator, _, _, max_calibrator = make_setup(output_mode="max")
    with pytest.raises(ValueError, match="output_mode is 'max'"):
        FilterFinetuneLoss(max_estimator, grid, max_calibrator, actor=actor)

    loss = make(num_candidate_samples=4)
    estimator.output_mode = "max"
    with pytest.raises(ValueError, match="output_mode changed to 'max'"):
        loss(data)
    estimator.output_mode = "logsumexp"
    with pytest.raises(ValueError, match="no delta"):
        loss(data)  # neither delta= nor a calibrate() call
    loss = make(delta=0.1, num_candidate_samples=4)
    with pytest.raises(ValueError, match=r"lacks the key\(s\) \[\('next', 'cost'\)\]"):
        loss(data.exclude(("next", "cost")))
    with pytest.raises(ValueError, match="the batch holds 0 unsafe and 5 safe"):
        loss(mixed_batch(data, 5, 0))
    estimator.set_calibration_bias(float("inf"))
    with pytest.raises(ValueError, match="calibration_bias is inf"):
        loss(data)
    estimator.set_calibration_bias(0.0)
    no_actor = FilterFinetuneLoss(estimator, grid, calibrator, delta=0.1)
    with pytest.raises(ValueError, match=r"reads \['loc', 'scale'\]"):
        no_actor(data)
    class NoEnsembleDim(torch.nn.Module):  # [N, k, 1] instead of [K, N, k, 1]
        def forward(self, observation, action):
            return action[..., :1] + observation[..., :1]

    bad_critic = FilterFinetuneLoss(estimator, grid, calibrator, actor=actor, delta=0.1,
                                    objective="reward_value", num_candidate_samples=4,
                                    critic=NoEnsembleDim())
    with pytest.raises(ValueError, match="critic must return \\[K, N, k, 1\\]"):
        bad_critic(mixed_batch(data, 4, 2))
