"""ConditionalVAE, BCQPerturbation and BCQActor: shapes, bounds, selection rule, widths."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cpf.modules.bcq_actor import BCQActor
from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
from torchrl_cpf.modules.conditional_vae import ConditionalVAE
from torchrl_cpf.modules.q_value_ensemble import QValueEnsemble
from torchrl_cpf.objectives.pid_lagrangian import PIDLagrangian

OBS, ACT = 4, 2


def make_actor(num_samples: int = 6, lagrangian: bool = False) -> BCQActor:
    torch.manual_seed(0)
    vae = ConditionalVAE(OBS, ACT, hidden_size=16)
    pert = BCQPerturbation(OBS, ACT, (16,))
    q = QValueEnsemble(OBS, ACT, 2, (16,))
    extra = {}
    if lagrangian:
        extra = dict(cost_qvalue_network=QValueEnsemble(OBS, ACT, 2, (16,)), pid_lagrangian=PIDLagrangian(0.1))
    return BCQActor(vae, pert, q, num_samples=num_samples, **extra)


def test_vae_shapes_latent_box_and_std_clamp():
    torch.manual_seed(0)
    vae = ConditionalVAE(OBS, ACT, hidden_size=16)
    assert vae.latent_dim == 2 * ACT and vae.latent_clip == 0.5
    z = vae.sample_latent((1000,))
    assert float(z.abs().max()) <= 0.5
    # clipping keeps the N(0, 1) draws inside: about 38% of them are exactly at +-0.5
    at_edge = (z.abs() == 0.5).float().mean()
    assert 0.55 < float(at_edge) < 0.68  # P(|N(0,1)| > 0.5) = 0.617
    with torch.no_grad():
        vae.encoder_head.bias[vae.latent_dim :] = 100.0
    _, std = vae.encode(torch.randn(3, OBS), torch.zeros(3, ACT))
    torch.testing.assert_close(std, torch.full_like(std, torch.e**15))
    obs, zz = torch.randn(3, OBS), torch.randn(3, 5, vae.latent_dim)
    torch.testing.assert_close(
        vae.decode(obs.unsqueeze(1), zz), vae.decode(obs.unsqueeze(1).expand(3, 5, OBS), zz)
    )
    assert float(vae.decode(obs, zz[:, 0]).abs().max()) < 1
    with pytest.raises(ValueError, match="latent z has width 3"):
        vae.decode(obs, torch.randn(3, 3))
    with pytest.raises(ValueError, match="latent_clip"):
        ConditionalVAE(OBS, ACT, latent_clip=0.0)


def test_perturbation_is_bounded_by_phi_and_clamped():
    torch.manual_seed(0)
    pert = BCQPerturbation(OBS, ACT, (8,), phi=0.1)
    with torch.no_grad():
        pert.output_layer.bias.fill_(50.0)  # saturate: delta = +phi
    a = torch.tensor([[0.0, 0.95]])
    out = pert(torch.randn(1, OBS), a)
    torch.testing.assert_close(out, torch.tensor([[0.1, 1.0]]))
    with pytest.raises(ValueError, match="phi"):
        BCQPerturbation(OBS, ACT, phi=-1.0)
    with pytest.raises(ValueError, match="activation"):
        BCQPerturbation(OBS, ACT, activation="elu")


def test_deterministic_action_is_best_scored_candidate_of_fixed_latents():
    actor = make_actor()
    obs = torch.randn(7, OBS)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        action = actor(TensorDict({"observation": obs}, [7]))["action"]
        # brute force over the fixed latent codes
        for i in range(7):
            best, best_score = None, -float("inf")
            for z in actor.selection_latents:
                a = actor.perturbation(obs[i], actor.vae.decode(obs[i], z))
                score = float(actor.qvalue_network(obs[i], a).min())
                if score > best_score:
                    best, best_score = a, score
            torch.testing.assert_close(action[i], best)
    assert torch.equal(actor.selection_latents[0], torch.zeros(actor.vae.latent_dim))


def test_random_action_varies_and_single_sample_is_osrl_act():
    actor = make_actor(num_samples=1)
    obs = TensorDict({"observation": torch.randn(5, OBS)}, [5])
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        a1, a2 = actor(obs.clone())["action"], actor(obs.clone())["action"]
    assert not torch.allclose(a1, a2)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        a0 = actor(obs.clone())["action"]
        z0 = torch.zeros(5, actor.vae.latent_dim)
        expected = actor.perturbation(obs["observation"], actor.vae.decode(obs["observation"], z0))
    torch.testing.assert_close(a0, expected)


def test_lagrangian_score_uses_the_multiplier():
    actor = make_actor(lagrangian=True)
    obs = torch.randn(3, 1, OBS)
    acts = torch.rand(3, 4, ACT) * 2 - 1
    with torch.no_grad():
        actor.pid_lagrangian.multiplier.fill_(2.5)
        q = actor.qvalue_network(obs, acts).amin(0)
        qc = actor.cost_qvalue_network(obs, acts).amin(0)
        torch.testing.assert_close(actor.score(obs, acts), q - 2.5 * qc)


def test_widths_and_construction_errors():
    actor = make_actor()
    actor.check_compatible(OBS, ACT)
    with pytest.raises(ValueError, match="observation width 60"):
        actor.check_compatible(60, ACT)
    torch.manual_seed(0)
    other = BCQActor(
        ConditionalVAE(OBS + 1, ACT, hidden_size=16),
        BCQPerturbation(OBS + 1, ACT, (16,)),
        QValueEnsemble(OBS + 1, ACT, 2, (16,)),
    )
    with pytest.raises(ValueError, match="checkpoint has observation width 4"):
        other.load_state_dict(actor.state_dict())
    with pytest.raises(ValueError, match="has width 5"):
        actor(TensorDict({"observation": torch.randn(2, OBS + 1)}, [2]))
    vae, pert = ConditionalVAE(OBS, ACT, hidden_size=8), BCQPerturbation(OBS, ACT, (8,))
    with pytest.raises(ValueError, match="needs a qvalue_network"):
        BCQActor(vae, pert, num_samples=3)
    with pytest.raises(ValueError, match="go together"):
        BCQActor(vae, pert, QValueEnsemble(OBS, ACT, 2, (8,)), pid_lagrangian=PIDLagrangian(0.1))
    with pytest.raises(ValueError, match="perturbation has observation/action widths"):
        BCQActor(vae, BCQPerturbation(OBS + 1, ACT, (8,)), num_samples=1)
    with pytest.raises(TypeError, match="ConditionalVAE"):
        BCQActor(pert, pert)


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_perturbation_bounds_native_equal_pytorch_and_hold_every_action(activation):
    """The perturbation's interval bounds from the native kernel equal PyTorch's operations
    to float64 rounding (NaN and infinite box ends included), and both hold the float32
    perturbed actions at sampled points and corners of each box."""
    from torchrl_cpf.modules.native_first_round import native_library

    torch.manual_seed(3)
    xi = BCQPerturbation(5, 2, hidden_sizes=[24, 16], activation=activation, phi=0.3)
    obs = torch.randn(3, 1, 5) * 2
    low = torch.rand(3, 4, 2) * 1.6 - 0.8
    high = low + torch.rand(3, 4, 2) * torch.tensor([0.6, 0.06, 0.006, 0.0]).reshape(1, 4, 1)
    eager = xi.bounds(obs, low, high, native=False)
    native = xi.bounds(obs, low, high)
    if native_library() is not None:
        for a, b in zip(eager, native):
            assert torch.allclose(a, b, rtol=1e-12, atol=1e-15)
        odd_low, odd_high = low.clone(), high.clone()
        odd_low[0, 0, 0], odd_high[1, 1, 1] = float("nan"), float("inf")
        for a, b in zip(xi.bounds(obs, odd_low, odd_high, native=False),
                        xi.bounds(obs, odd_low, odd_high)):
            assert torch.equal(a.isnan(), b.isnan())
            finite = a.isfinite()
            assert torch.equal(finite, b.isfinite())
            assert torch.allclose(a[finite], b[finite], rtol=1e-12, atol=1e-15)
    u = torch.rand(3, 4, 200, 2)
    u[:, :, :4] = torch.tensor([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0]])
    points = low.unsqueeze(2) + u * (high - low).unsqueeze(2)  # [3, 4, 200, 2]
    with torch.no_grad():
        actions = xi(obs.unsqueeze(1), points).double()
    for lower, upper in (eager, native):
        assert (actions >= lower.unsqueeze(2)).all() and (actions <= upper.unsqueeze(2)).all()
