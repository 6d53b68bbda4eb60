"""The native kernel for BCQ's latent-grid candidates (native_bcq_candidates.py): the same
networks as their PyTorch forward within float32 rounding, independent of the other
candidates of a call, inside the infeasibility proofs' bounds, tanh within two ulps, and the
cases it leaves to PyTorch."""
from __future__ import annotations

import math
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_cpf.modules.bcq_actor import BCQActor
from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
from torchrl_cpf.modules.conditional_vae import ConditionalVAE
from torchrl_cpf.modules.latent_grid_candidates import LatentGridCandidates
from torchrl_cpf.modules.native_bcq_candidates import native_candidate_actions, native_tanh
from torchrl_cpf.modules.native_first_round import native_library, native_threads

from conftest import on_threads

pytestmark = pytest.mark.skipif(native_library() is None, reason="no native kernel")


def networks(seed: int = 0, obs: int = 7, action: int = 2, hidden: int = 40,
             widths=(24, 20), activation: str = "tanh", scale: float = 1.0):
    torch.manual_seed(seed)
    vae = ConditionalVAE(obs, action, hidden_size=hidden)
    xi = BCQPerturbation(obs, action, hidden_sizes=list(widths), activation=activation, phi=0.3)
    with torch.no_grad():  # trained networks have larger weights than the initialisation
        for p in list(vae.parameters()) + list(xi.parameters()):
            p.mul_(scale)
    return vae, xi


def eager(vae, xi, obs, z):
    with torch.no_grad():
        o = obs.unsqueeze(-2)
        return xi(o, vae.decode(o, z))


def assert_left_to_the_forward(vae, xi, obs, z, name, compare=True):
    """The kernel declines these networks, and (``compare``) the latent grid's candidates are
    then exactly the networks' own forward."""
    with torch.no_grad():
        assert native_candidate_actions(vae, xi, obs, z) is None, name
        if compare:
            grid = LatentGridCandidates(BCQActor(vae, xi, num_samples=1), points_per_axis=3)
            td = TensorDict({"observation": obs}, [obs.shape[0]])
            index = torch.randint(81, (obs.shape[0], 5))
            assert torch.equal(grid.candidate_actions(td, index),
                               eager(vae, xi, obs, grid.candidate_points(td, index))), name


@pytest.mark.parametrize("activation", ["tanh", "relu"])
@pytest.mark.parametrize("scale", [1.0, 3.0])
def test_native_actions_match_the_pytorch_forward(activation, scale):
    vae, xi = networks(activation=activation, scale=scale)
    obs, z = torch.randn(5, 7) * 2, (torch.rand(5, 37, 4) - 0.5)
    with torch.no_grad():
        native = native_candidate_actions(vae, xi, obs, z)
    reference = eager(vae, xi, obs, z)
    assert native is not None and native.shape == reference.shape == (5, 37, 2)
    # float32 sums in another order: a few ulps of the inputs' magnitudes apart
    assert torch.allclose(native, reference, atol=2e-6, rtol=0)
    assert (native.abs() <= xi.max_action).all()


def test_native_actions_without_biases_and_one_hidden_layer():
    vae, xi = networks(widths=(16,))
    for layer in (vae.decoder_hidden, vae.decoder_head, xi.output_layer, *xi.hidden_layers):
        layer.bias = None
    vae.decoder_input.bias = None
    obs, z = torch.randn(3, 7), torch.rand(3, 9, 4) - 0.5
    with torch.no_grad():
        native = native_candidate_actions(vae, xi, obs, z)
    assert native is not None
    assert torch.allclose(native, eager(vae, xi, obs, z), atol=2e-6, rtol=0)


def test_a_candidates_action_does_not_depend_on_the_other_candidates_of_the_call():
    vae, xi = networks(scale=2.0)
    obs, z = torch.randn(6, 7), torch.rand(6, 70, 4) - 0.5
    with torch.no_grad():
        whole = native_candidate_actions(vae, xi, obs, z)
        alone = native_candidate_actions(vae, xi, obs[4:5], z[4:5, 33:34])
        # the same state and points as rows of a call with other states and sizes
        mixed = native_candidate_actions(vae, xi, obs[[4, 0]],
                                         torch.stack([z[4, 30:40], z[0, :10]]))
    assert torch.equal(whole[4, 33], alone[0, 0])
    assert torch.equal(whole[4, 30:40], mixed[0]) and torch.equal(whole[0, :10], mixed[1])


@pytest.mark.parametrize("rows,k", [(1, 1), (1, 100), (3, 77), (10, 130), (2, 1100), (40, 3)])
def test_the_actions_are_the_same_on_any_number_of_threads(rows, k):
    """A call's candidates split into parts on up to torch's thread count (one state's
    candidates too): the actions are those of one thread, bit for bit."""
    vae, xi = networks(scale=2.0)
    obs, z = torch.randn(rows, 7), torch.rand(rows, k, 4) - 0.5
    with torch.no_grad():
        one = on_threads(1, native_candidate_actions, vae, xi, obs, z)
        for threads in (2, 3, 8):
            assert on_threads(threads, native_threads) == threads
            assert torch.equal(on_threads(threads, native_candidate_actions, vae, xi, obs, z), one)


_SPLIT_CALLS_SCRIPT = """
import os, torch
from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
from torchrl_cpf.modules.conditional_vae import ConditionalVAE
from torchrl_cpf.modules.native_bcq_candidates import native_candidate_actions
torch.manual_seed(0)
vae, xi = ConditionalVAE(7, 2, hidden_size=48), BCQPerturbation(7, 2, hidden_sizes=[32])
obs, z = torch.randn(4, 7), torch.rand(4, 64, 4) - 0.5
with torch.no_grad():
    torch.set_num_threads(1)
    one = native_candidate_actions(vae, xi, obs, z)
    torch.set_num_threads(2)
    assert torch.equal(native_candidate_actions(vae, xi, obs, z), one)  # a parallel region ran
    pid = os.fork()
    if pid == 0:  # libgomp's threads are the parent's: the parts run on this thread
        os._exit(0 if torch.equal(native_candidate_actions(vae, xi, obs, z), one) else 3)
    assert os.waitpid(pid, 0)[1] == 0
print("same")
"""


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
@pytest.mark.parametrize("thread_limit", [None, "1"])
def test_split_calls_in_a_forked_child_and_with_fewer_openmp_threads(thread_limit):
    """After a split call, a forked child's calls run their parts on its one thread (a new
    OpenMP region there can hang); with fewer OpenMP threads than parts (OMP_THREAD_LIMIT),
    the parts no thread took run after the region. The same actions in both, within a
    timeout."""
    env = dict(os.environ)
    env.pop("OMP_THREAD_LIMIT", None)
    if thread_limit is not None:
        env["OMP_THREAD_LIMIT"] = thread_limit
    done = subprocess.run([sys.executable, "-c", _SPLIT_CALLS_SCRIPT], env=env, timeout=120,
                          capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.strip() == "same", done.stderr[-2000:]


def test_native_actions_lie_in_the_proofs_bounds():
    """The infeasibility proofs' boxes (decoder and perturbation bounds of each latent
    sub-box, float32 rounding included) hold the native kernel's actions of every grid
    point in the box."""
    vae, xi = networks(scale=2.0)
    actor = BCQActor(vae, xi, num_samples=1)
    grid = LatentGridCandidates(actor, points_per_axis=5)
    td = TensorDict({"observation": torch.randn(4, 7) * 2}, [4])
    with torch.no_grad():
        actions = grid.candidate_actions(td).double()  # native: [4, 625, 2]
        low, high = grid.grid_action_boxes(td, 2, 2)  # [4, 16, 2]
    member = grid.box_membership(2, torch.float32, torch.device("cpu"))  # [16, 625]
    inside = (actions.unsqueeze(1) >= low.unsqueeze(2)) & (actions.unsqueeze(1) <= high.unsqueeze(2))
    assert inside.all(-1)[:, member].all()


def test_latent_grid_uses_the_kernel_unless_told_not_to():
    vae, xi = networks()
    actor = BCQActor(vae, xi, num_samples=1)
    td = TensorDict({"observation": torch.randn(3, 7)}, [3])
    index = torch.randint(81, (3, 12))
    with torch.no_grad():
        native = LatentGridCandidates(actor, points_per_axis=3).candidate_actions(td, index)
        torch_grid = LatentGridCandidates(actor, points_per_axis=3, native=False)
        plain = torch_grid.candidate_actions(td, index)
        points = torch_grid.candidate_points(td, index)
        direct = native_candidate_actions(vae, xi, td["observation"], points)
    assert torch.equal(plain, eager(vae, xi, td["observation"], points))  # the forward itself
    assert torch.equal(native, direct)
    assert torch.allclose(native, plain, atol=2e-6, rtol=0)


def test_the_kernel_leaves_other_networks_and_settings_to_pytorch():
    vae, xi = networks()
    obs, z = torch.randn(2, 7), torch.rand(2, 5, 4) - 0.5
    with torch.no_grad():
        assert native_candidate_actions(vae, xi, obs.double(), z.double()) is None
        assert native_candidate_actions(vae, xi, obs.unsqueeze(0), z.unsqueeze(0)) is None
        assert native_candidate_actions(vae, xi, obs[:1], z) is None  # rows differ
        bf16 = BCQPerturbation(7, 2, hidden_sizes=[8], matmul_dtype=torch.bfloat16)
        assert native_candidate_actions(vae, bf16, obs, z) is None
        assert native_candidate_actions(vae, nn.Identity(), obs, z) is None
    assert native_candidate_actions(vae, xi, obs, z) is None  # autograd: the forward's graph

    class ShiftedVAE(ConditionalVAE):  # a subclass with its own decoding
        def decode(self, observation, z):
            return super().decode(observation, z) * 0.5

    shifted = ShiftedVAE(7, 2, hidden_size=40)
    relu_head = BCQPerturbation(7, 2, hidden_sizes=[8])
    relu_head.output_layer = type("Doubled", (nn.Linear,), {
        "forward": lambda self, x: 2 * nn.Linear.forward(self, x)})(8, 2)
    with torch.no_grad():
        assert native_candidate_actions(shifted, xi, obs, z) is None
        assert native_candidate_actions(vae, relu_head, obs, z) is None
        grid = LatentGridCandidates(BCQActor(shifted, xi, num_samples=1), points_per_axis=3)
        td = TensorDict({"observation": obs}, [2])
        index = torch.randint(81, (2, 4))
        assert torch.equal(grid.candidate_actions(td, index),
                           eager(shifted, xi, obs, grid.candidate_points(td, index)))


def test_non_finite_weights_are_not_skipped():
    """With an infinite decoder weight, 0 * inf is NaN in PyTorch: the kernel keeps every
    input of that layer, so its NaNs are PyTorch's."""
    vae, xi = networks()
    with torch.no_grad():
        vae.decoder_hidden.weight[3, 5] = math.inf
    obs, z = torch.randn(4, 7) * 3, torch.rand(4, 30, 4) - 0.5
    with torch.no_grad():
        native = native_candidate_actions(vae, xi, obs, z)
    reference = eager(vae, xi, obs, z)
    assert torch.isnan(reference).any() and torch.equal(torch.isnan(native), torch.isnan(reference))
    finite = ~torch.isnan(reference)
    assert torch.allclose(native[finite], reference[finite], atol=2e-6, rtol=0)


def ulp_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance in float32 steps (monotone integer order of the bit patterns)."""
    def ordered(x):
        i = x.view(np.int32).astype(np.int64)
        return np.where(i < 0, np.int64(-(2**31)) - i, i)
    return np.abs(ordered(a) - ordered(b))


def test_native_tanh_is_within_two_ulps():
    """Against float64 tanh rounded to float32, on 2,000,000 random bit patterns (every
    exponent) and the edges of the kernel's branches; a check of the built kernel over all
    2^32 floats found at most 2 ulps as well (docs/decisions.md), inside the proofs'
    ELEMENTWISE_ULPS."""
    rng = np.random.default_rng(0)
    bits = rng.integers(0, 2**32, size=2_000_000, dtype=np.uint64).astype(np.uint32)
    x = bits.view(np.float32)
    edges = np.array([0.0, -0.0, 0.5625, np.nextafter(np.float32(0.5625), np.float32(0)), 9.1,
                      9.0999, 1e-30, -1e-40, 20.0, -20.0, np.inf, -np.inf, 1.25017297, 1.0,
                      np.finfo(np.float32).tiny, 1e-45], dtype=np.float32)
    x = np.concatenate([x[~np.isnan(x)], edges])
    got = native_tanh(torch.from_numpy(x)).numpy()
    reference = np.tanh(x.astype(np.float64)).astype(np.float32)
    assert ulp_distance(got, reference).max() <= 2
    assert (np.signbit(got) == np.signbit(x)).all()  # tanh(-0) = -0
    nan = native_tanh(torch.tensor([math.nan, -math.nan]))
    assert torch.isnan(nan).all()


def test_error_latent_grid_native_must_be_a_bool():
    vae, xi = networks()
    with pytest.raises(TypeError, match="native must be a bool, got 'yes'"):
        LatentGridCandidates(BCQActor(vae, xi, num_samples=1), native="yes")


def test_modules_that_compute_otherwise_are_left_to_their_forward():
    """Parametrized weights (each read builds a new tensor), forward hooks, methods replaced
    on an instance, lazily negated inputs and hand-changed widths: the kernel would not
    compute what the modules do (a review's reproducers), so the forward runs."""
    import torch.nn.utils.parametrize as parametrize

    obs, z = torch.randn(3, 7), torch.rand(3, 20, 4) - 0.5

    class Double(nn.Module):
        def forward(self, w):
            return 2 * w

    def variants():
        vae, xi = networks()
        parametrize.register_parametrization(vae.decoder_hidden, "weight", Double())
        yield "parametrized", vae, xi
        vae, xi = networks()
        xi.register_forward_hook(lambda module, inputs, output: output.clamp(-0.1, 0.1))
        yield "hook", vae, xi
        vae, xi = networks()
        vae.decoder_input.register_forward_pre_hook(lambda module, inputs: tuple(2 * x for x in inputs))
        yield "pre-hook", vae, xi
        vae, xi = networks()
        vae.decode = lambda o, latent: torch.zeros(*latent.shape[:-1], 2)
        yield "instance method", vae, xi

    for name, vae, xi in variants():
        assert_left_to_the_forward(vae, xi, obs, z, name)
    vae, xi = networks()
    handle = torch.nn.modules.module.register_module_forward_hook(lambda m, i, o: o)
    try:
        with torch.no_grad():
            assert native_candidate_actions(vae, xi, obs, z) is None
    finally:
        handle.remove()
    with torch.no_grad():
        assert native_candidate_actions(vae, xi, torch._neg_view(obs), z) is None
        xi.observation_dim = 6
        assert native_candidate_actions(vae, xi, obs, z) is None
        with pytest.raises(ValueError):
            eager(vae, xi, obs, z)


def test_jit_tracing_records_the_forward():
    """Traced under no_grad with frozen weights, the kernel call would be recorded as an
    empty output; the forward is traced instead (a review's reproducer)."""
    vae, xi = networks()
    for p in list(vae.parameters()) + list(xi.parameters()):
        p.requires_grad_(False)
    grid = LatentGridCandidates(BCQActor(vae, xi, num_samples=1), points_per_axis=3)

    def actions(observation, latent):
        return grid.points_to_actions(TensorDict({"observation": observation}, [3]), latent)

    obs, z = torch.randn(3, 7), torch.rand(3, 6, 4) - 0.5
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the tracer's notes on Python values
        traced = torch.jit.trace(actions, (obs, z), check_trace=False)
        other_obs, other_z = torch.randn(3, 7), torch.rand(3, 6, 4) - 0.5
        assert torch.allclose(traced(other_obs, other_z), eager(vae, xi, other_obs, other_z),
                              atol=1e-6, rtol=0)


def test_weights_the_kernel_cannot_read_as_checked_are_left_to_the_forward():
    """The checks read every layer and tensor once, through the modules' own dicts: a
    parametrized item of the split first layer's ParameterList, a non-contiguous or float64
    weight, a hidden layer list that is not a ModuleList and a missing layer all fall back to
    the forward, which gives the eager actions."""
    import torch.nn.utils.parametrize as parametrize

    class Double(nn.Module):
        def forward(self, w):
            return 2 * w

    obs, z = torch.randn(3, 7), torch.rand(3, 20, 4) - 0.5

    def variants():
        vae, xi = networks()
        parametrize.register_parametrization(vae.decoder_input.weights, "0", Double())
        yield "parametrized list item", vae, xi
        vae, xi = networks()
        weight = xi.hidden_layers[0].weight.detach()
        xi.hidden_layers[0].weight = nn.Parameter(weight.t().contiguous().t())
        yield "non-contiguous weight", vae, xi
        vae, xi = networks()
        vae.decoder_head.double()
        yield "float64 head", vae, xi
    for name, vae, xi in variants():
        # the forward itself mixes dtypes with a float64 head: only the fallback is checked
        assert_left_to_the_forward(vae, xi, obs, z, name, compare=name != "float64 head")
    vae, xi = networks()
    xi.__dict__["_modules"]["hidden_layers"] = nn.Sequential(*xi.hidden_layers)
    with torch.no_grad():
        assert native_candidate_actions(vae, xi, obs, z) is None
    vae, xi = networks()
    del vae.decoder_hidden.bias  # a missing bias is None to the forward; here too
    vae.decoder_hidden.bias = None
    with torch.no_grad():
        native = native_candidate_actions(vae, xi, obs, z)
    assert native is not None and torch.allclose(native, eager(vae, xi, obs, z), atol=2e-6,
                                                 rtol=0)


def test_layers_that_look_their_weights_up_otherwise_are_computed_as_they_do():
    """A layer class with its own ``__getattr__`` or ``__getattribute__`` (serving another
    weight than its parameter dict holds), a ParameterList subclass with its own
    ``__getitem__`` and a plain list of weights: the kernel either computes what the forward
    does or leaves it to the forward (a review's reproducers)."""

    class Redirect(nn.Linear):
        def __getattr__(self, name):
            if name == "weight" and "shadow" in self.__dict__["_buffers"]:
                return super().__getattr__("shadow")
            return super().__getattr__(name)

    class RedirectAll(nn.Linear):
        def __getattribute__(self, name):
            if name == "weight" and "shadow" in object.__getattribute__(self, "_buffers"):
                return object.__getattribute__(self, "_buffers")["shadow"]
            return super().__getattribute__(name)

    class Scaled(nn.ParameterList):
        def __getitem__(self, i):
            item = super().__getitem__(i)
            return item * 2 if isinstance(i, int) else item

    obs, z = torch.randn(2, 7), torch.rand(2, 5, 4) - 0.5
    for kind in ("getattr", "getattribute", "list subclass", "plain list"):
        vae, xi = networks()
        if kind in ("getattr", "getattribute"):
            old = vae.decoder_hidden
            layer = (Redirect if kind == "getattr" else RedirectAll)(40, 40)
            with torch.no_grad():
                layer.weight.copy_(old.weight)
                layer.bias.copy_(old.bias)
            layer.register_buffer("shadow", torch.randn(40, 40))
            vae.decoder_hidden = layer
        else:
            weights = list(vae.decoder_input.weights)
            del vae.decoder_input.weights
            vae.decoder_input.weights = Scaled(weights) if kind == "list subclass" else weights
        with torch.no_grad():
            native = native_candidate_actions(vae, xi, obs, z)
        if native is not None:
            assert torch.allclose(native, eager(vae, xi, obs, z), atol=2e-6, rtol=0), kind
        if "list" in kind:  # left to the forward (the redirecting layers are read as it does)
            assert native is None, kind
