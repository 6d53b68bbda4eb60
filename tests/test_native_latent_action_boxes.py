"""BCQ's latent-box action bounds in one native call (native_latent_action_boxes.py): the
boxes of ConditionalVAE.decode_bounds then BCQPerturbation.bounds (up to tanh's last bit),
holding every decoded and perturbed action, and the cases left to the two methods."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_cpf.modules.bcq_actor import BCQActor
from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
from torchrl_cpf.modules.conditional_vae import ConditionalVAE
from torchrl_cpf.modules.latent_grid_candidates import LatentGridCandidates
from torchrl_cpf.modules.native_bcq_candidates import native_candidate_actions
from torchrl_cpf.modules.native_first_round import native_library
from torchrl_cpf.modules.native_latent_action_boxes import native_latent_action_boxes

from conftest import on_threads
from test_native_bcq_candidates import networks  # the same small networks

pytestmark = pytest.mark.skipif(native_library() is None, reason="no native kernel")
F64 = torch.float64


def latent_boxes(m: int, L: int = 4, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    low = torch.rand(m, L, generator=g, dtype=F64) * 0.8 - 0.5
    return low, low + torch.rand(m, L, generator=g, dtype=F64) * 0.4


def two_methods(vae, xi, obs, z_low, z_high):
    o = obs.unsqueeze(-2)
    shape = (obs.shape[0], *z_low.shape)
    low, high = vae.decode_bounds(o, z_low.expand(shape), z_high.expand(shape))
    return xi.bounds(o, low, high)


@pytest.mark.parametrize("activation", ["tanh", "relu"])
@pytest.mark.parametrize("scale", [1.0, 4.0])
@pytest.mark.parametrize("rows,boxes", [(1, 1), (3, 16), (70, 5)])
def test_boxes_are_the_two_methods_boxes(activation, scale, rows, boxes):
    vae, xi = networks(activation=activation, scale=scale)
    obs = torch.randn(rows, 7) * 2
    z_low, z_high = latent_boxes(boxes)
    fused = native_latent_action_boxes(vae, xi, obs, z_low, z_high)
    reference = two_methods(vae, xi, obs, z_low, z_high)
    assert fused is not None and fused[0].shape == (rows, boxes, 2)
    for got, want in zip(fused, reference):  # libm's tanh against torch's: the last bits
        torch.testing.assert_close(got, want, rtol=0, atol=1e-13)
    assert bool((fused[0] <= fused[1]).all())


@pytest.mark.parametrize("rows,boxes", [(1, 1), (1, 16), (4, 1), (3, 16), (7, 5)])
def test_boxes_are_the_same_on_any_number_of_threads(rows, boxes):
    """A call's boxes split into parts on up to torch's thread count, across and within
    states: the boxes are those of one thread, bit for bit."""
    vae, xi = networks(scale=4.0)
    obs = torch.randn(rows, 7) * 2
    z_low, z_high = latent_boxes(boxes)
    one = on_threads(1, native_latent_action_boxes, vae, xi, obs, z_low, z_high)
    for threads in (2, 3, 8):
        split = on_threads(threads, native_latent_action_boxes, vae, xi, obs, z_low, z_high)
        assert torch.equal(split[0], one[0]) and torch.equal(split[1], one[1])


def test_boxes_hold_every_decoded_and_perturbed_action():
    vae, xi = networks(scale=3.0, activation="relu")
    obs = torch.randn(6, 7) * 2
    z_low, z_high = latent_boxes(8, seed=4)
    low, high = native_latent_action_boxes(vae, xi, obs, z_low, z_high)
    t = torch.rand(6, 8, 200, 4, dtype=F64)
    t[..., :2, :] = t[..., :2, :].round()  # corners too
    z = (z_low.unsqueeze(1) + t * (z_high - z_low).unsqueeze(1)).to(torch.float32)  # [6, 8, 200, 4]
    with torch.no_grad():
        flat = z.reshape(6, -1, 4)
        native = native_candidate_actions(vae, xi, obs, flat).reshape(6, 8, 200, 2).double()
        o = obs.unsqueeze(-2)
        torch_actions = xi(o, vae.decode(o, flat)).reshape(6, 8, 200, 2).double()
    for actions in (native, torch_actions):
        assert bool(((actions >= low.unsqueeze(2)) & (actions <= high.unsqueeze(2))).all())


def test_non_finite_inputs_give_the_methods_boxes():
    vae, xi = networks()
    obs = torch.randn(3, 7)
    obs[1, 2] = float("nan")
    obs[2, 0] = float("inf")
    z_low, z_high = latent_boxes(4)
    fused = native_latent_action_boxes(vae, xi, obs, z_low, z_high)
    reference = two_methods(vae, xi, obs, z_low, z_high)
    for got, want in zip(fused, reference):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-13, equal_nan=True)


def test_cases_left_to_the_two_methods():
    vae, xi = networks()
    obs, (z_low, z_high) = torch.randn(2, 7), latent_boxes(3)
    assert native_latent_action_boxes(vae, xi, obs, z_low, z_high) is not None

    class OwnBounds(ConditionalVAE):
        def decode_bounds(self, *args, **kwargs):  # noqa: ANN002, ANN003, ANN201
            return super().decode_bounds(*args, **kwargs)

    own = OwnBounds(7, 2, hidden_size=40)
    assert native_latent_action_boxes(own, xi, obs, z_low, z_high) is None
    replaced = BCQPerturbation(7, 2, hidden_sizes=[24, 20])
    replaced.bounds = lambda *args, **kwargs: None
    assert native_latent_action_boxes(vae, replaced, obs, z_low, z_high) is None
    reduced = ConditionalVAE(7, 2, hidden_size=40, matmul_dtype=torch.bfloat16)
    assert native_latent_action_boxes(reduced, xi, obs, z_low, z_high) is None
    double_vae, double_xi = networks()
    double_vae, double_xi = double_vae.double(), double_xi.double()
    assert native_latent_action_boxes(double_vae, double_xi, obs, z_low, z_high) is None
    assert native_latent_action_boxes(vae, xi, obs, z_low, z_high[:2]) is None
    assert native_latent_action_boxes(vae, xi, obs[0], z_low, z_high) is None


def test_grid_boxes_are_the_same_with_and_without_the_native_call():
    vae, xi = networks(scale=2.0)
    actor = BCQActor(vae, xi, num_samples=1)
    td = TensorDict({"observation": torch.randn(5, 7)}, [5])
    native = LatentGridCandidates(actor, points_per_axis=5, native=True)
    eager = LatentGridCandidates(actor, points_per_axis=5, native=False)
    for splits in (1, 2):
        got = native.grid_action_boxes(td, 2, splits)
        want = eager.grid_action_boxes(td, 2, splits)
        assert got[0].shape == (5, splits ** 4, 2)
        for a, b in zip(got, want):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-13)


def test_networks_sharing_their_first_layer():
    """A review's reproducer: with one first layer for both networks, the second network's
    struct replaced the first's in the cache, which freed it before the call (a degenerate,
    unsound box); both now live through the call."""
    torch.manual_seed(0)
    vae = ConditionalVAE(5, 2, hidden_size=16, latent_dim=2)
    xi = BCQPerturbation(5, 2, hidden_sizes=[16], phi=0.3)
    xi.input_layer = vae.decoder_input
    obs = torch.randn(3, 5)
    z_low = torch.full((2, 2), -0.3, dtype=F64)
    for _ in range(3):
        fused = native_latent_action_boxes(vae, xi, obs, z_low, z_low + 0.2)
        reference = two_methods(vae, xi, obs, z_low, z_low + 0.2)
        for got, want in zip(fused, reference):
            torch.testing.assert_close(got, want, rtol=0, atol=1e-13)
