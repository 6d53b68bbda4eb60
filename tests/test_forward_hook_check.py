"""CPFFilter refuses networks whose modules would compute otherwise than their layers say
(forward hooks, pre-hooks, replaced forwards), since its evaluations, bounds and native
kernels compute the layers directly and never run them."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torch.nn.modules import module as torch_module
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cpf.modules.cpf_filter import CPFFilter
from torchrl_cpf.modules.forward_hook_check import (filter_network_parts, first_hooked_module,
                                                    hooked_module_names)
from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator


def bear_problem():  # noqa: ANN201
    torch.manual_seed(0)
    est = SafetyMarginEstimator(5, 2, [2, 3, 4], margins=0.5, hidden_sizes=(16, 16),
                                residual=True)
    grid = GaussianGridCandidates(2, half_width=1.0, step=0.1)
    td = TensorDict({"observation": torch.rand(6, 5), "loc": torch.randn(6, 2) * 0.5,
                     "scale": 0.2 + torch.rand(6, 2) * 0.5}, [6])
    return est, grid, td


def shift(module, args, output):  # noqa: ANN001, ANN201
    return output - 5.0  # every margin lower: more candidates predicted safe


def test_first_hooked_module_finds_each_kind_of_override():
    net = nn.Sequential(nn.Linear(2, 3), nn.ReLU(), nn.Sequential(nn.Linear(3, 1)))
    parts = [(("net",), net, frozenset({"forward", "decode"}), True)]
    assert first_hooked_module(parts) is None
    handle = net[2][0].register_forward_hook(shift)
    assert first_hooked_module(parts) is net[2][0]
    assert hooked_module_names(parts) == ["net.2.0"]
    handle.remove()
    handle = net[0].register_forward_pre_hook(lambda module, args: None)
    assert first_hooked_module(parts) is net[0]
    handle.remove()
    net[1].forward = lambda x: x  # an instance attribute replacing the class's forward
    assert first_hooked_module(parts) is net[1]
    del net[1].forward
    net.decode = lambda x: x  # one of the root's own methods
    assert first_hooked_module(parts) is net
    assert hooked_module_names(parts) == ["net"]
    del net.decode
    net[0].decode = lambda x: x  # below the root only forward counts
    assert first_hooked_module(parts) is None
    net[2].append(net)  # a cycle ends the walk
    assert first_hooked_module(parts) is None


@pytest.mark.parametrize("where", ["trunk", "first_layer", "pre_hook", "replaced_forward"])
@pytest.mark.parametrize("native", [True, False])
def test_a_hooked_estimator_raises_the_clear_error_on_every_path(where, native):
    """Before the check, a hook that shifted the margins made the native, eager and full-grid
    decisions disagree with each other (each path ran a different part of it)."""
    est, grid, td = bear_problem()
    net = est.module
    if where == "trunk":
        handle = net.trunk[-1].register_forward_hook(shift)
        name = "estimator.module.trunk.3"
    elif where == "first_layer":
        handle = net.first_layer.register_forward_hook(shift)
        name = "estimator.module.first_layer"
    elif where == "pre_hook":
        handle = net.trunk[0].register_forward_pre_hook(lambda module, args: None)
        name = "estimator.module.trunk.0"
    else:
        net.trunk[-1].forward = lambda x: x - 5.0
        name = "estimator.module.trunk.3"
    for fast in (True, False):
        filt = CPFFilter(grid, est, fast=fast, native=native)
        for mode in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
            with set_exploration_type(mode), pytest.raises(ValueError, match=name):
                filt(td.clone())
    if where == "replaced_forward":
        del net.trunk[-1].forward
    else:
        handle.remove()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        fast_out = CPFFilter(grid, est, native=native)(td.clone())
        full = CPFFilter(grid, est, fast=False)(td.clone())
    assert torch.equal(fast_out["cpf", "candidate_index"], full["cpf", "candidate_index"])


def test_global_module_hooks_and_the_filters_own_hooks_are_fine():
    """Global hooks are profilers' and trackers' (FlopCounterMode, ModuleTracker): they observe
    every module and run on the filter's module calls as before."""
    from torch.utils.flop_counter import FlopCounterMode

    est, grid, td = bear_problem()
    filt = CPFFilter(grid, est)
    seen = []
    handle = filt.register_forward_hook(lambda module, args, output: seen.append(1))
    with set_exploration_type(ExplorationType.RANDOM):
        filt(td.clone())
    assert seen == [1]
    handle.remove()
    handle = torch_module.register_module_forward_hook(lambda module, args, output: None)
    try:
        with set_exploration_type(ExplorationType.RANDOM):
            filt(td.clone())
    finally:
        handle.remove()
    with FlopCounterMode(display=False), set_exploration_type(ExplorationType.DETERMINISTIC):
        filt(td.clone())


def test_an_instance_override_of_the_candidate_evaluation_raises():
    """Replacing ``forward_candidates`` on the network made the native and eager paths
    disagree (the native kernel reads the weights)."""
    est, grid, td = bear_problem()
    original = est.module.forward_candidates
    est.module.forward_candidates = lambda observation, actions: original(observation, actions) - 5
    with set_exploration_type(ExplorationType.RANDOM), pytest.raises(
            ValueError, match=r"estimator\.module has a forward hook"):
        CPFFilter(grid, est)(td.clone())
    del est.module.forward_candidates
    with set_exploration_type(ExplorationType.RANDOM):
        CPFFilter(grid, est)(td.clone())


def test_the_message_names_every_hooked_module():
    est, grid, td = bear_problem()
    handles = [est.module.trunk[0].register_forward_pre_hook(lambda module, args: None),
               est.module.trunk[2].register_forward_hook(shift)]
    with pytest.raises(ValueError, match=r"estimator\.module\.trunk\.0, "
                                         r"estimator\.module\.trunk\.2 have a forward hook"):
        CPFFilter(grid, est)(td.clone())
    for handle in handles:
        handle.remove()


def test_a_hooked_bcq_decoder_raises_the_clear_error():
    from torchrl_cpf.modules.bcq_actor import BCQActor
    from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
    from torchrl_cpf.modules.conditional_vae import ConditionalVAE
    from torchrl_cpf.modules.latent_grid_candidates import LatentGridCandidates

    torch.manual_seed(0)
    actor = BCQActor(ConditionalVAE(5, 2, hidden_size=16), BCQPerturbation(5, 2, hidden_sizes=[16]),
                     num_samples=1)
    est, _, _ = bear_problem()
    grid = LatentGridCandidates(actor, points_per_axis=3)
    td = TensorDict({"observation": torch.rand(3, 5)}, [3])
    filt = CPFFilter(grid, est)
    for module, name in ((actor.vae.decoder_input, "candidates.vae.decoder_input"),
                         (actor.perturbation.output_layer,
                          "candidates.perturbation.output_layer")):
        handle = module.register_forward_hook(shift)
        with set_exploration_type(ExplorationType.RANDOM), pytest.raises(ValueError, match=name):
            filt(td.clone())
        handle.remove()
    # the encoder, which the filter never runs, and the VAE's own forward (the actor and the
    # filter call decode) may carry hooks
    handles = [actor.vae.encoder_hidden.register_forward_hook(lambda m, a, out: out * 0),
               actor.vae.register_forward_hook(lambda m, a, out: None)]
    assert [part[0] for part in filter_network_parts(est, grid)][:2] == [
        ("estimator", "module"), ("candidates", "vae")]
    with set_exploration_type(ExplorationType.RANDOM):
        filt(td.clone())
    for handle in handles:
        handle.remove()
    with set_exploration_type(ExplorationType.RANDOM):
        out = filt(td.clone())
    assert out["action"].shape == (3, 2)


def test_a_layer_subclass_with_its_own_forward_raises_and_one_without_does_not():
    """A Linear subclass that shifted its output by -5 in the estimator's trunk: the default
    full grid's interval pruning (bounds from the weights) found 3 of these 6 states
    infeasible that the plain evaluation of every candidate finds feasible."""
    from torchrl_cpf.modules.forward_hook_check import layer_class_departs

    class Shifted(nn.Linear):
        def forward(self, x):  # noqa: ANN001, ANN201
            return super().forward(x) - 5.0

    class Tagged(nn.Linear):  # the stock forward: fine
        pass

    assert layer_class_departs(Shifted) and not layer_class_departs(Tagged)
    est, grid, td = bear_problem()
    last = est.module.trunk[-1]
    for cls, raises in ((Shifted, True), (Tagged, False)):
        layer = cls(last.in_features, last.out_features)
        layer.load_state_dict(last.state_dict())
        est.module.trunk[-1] = layer
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            if raises:
                with pytest.raises(ValueError, match=r"estimator\.module\.trunk\.3 has .*layer "
                                                     r"class with its own forward"):
                    CPFFilter(grid, est, fast=False)(td.clone())
            else:
                pruned = CPFFilter(grid, est, fast=False)(td.clone())
                plain = CPFFilter(grid, est, fast=False, interval_pruning=False)(td.clone())
                assert torch.equal(pruned["cpf", "candidate_index"],
                                   plain["cpf", "candidate_index"])
