"""QValueEnsemble against K independent nn.Linear stacks (values, gradients, chunking, bf16)."""
from __future__ import annotations

import pytest
import torch

from torchrl_cpf.modules.q_value_ensemble import QValueEnsemble
from torchrl_cpf.modules.reduced_precision_linear import reduced_precision_linear
from torchrl_cpf.modules.split_input_linear import SplitInputLinear


def reference(q: QValueEnsemble, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    batch = torch.broadcast_shapes(obs.shape[:-1], act.shape[:-1])
    x = torch.cat([obs.expand(*batch, obs.shape[-1]), act.expand(*batch, act.shape[-1])], -1)
    return torch.stack([q.member(i)(x) for i in range(q.num_nets)])


@pytest.mark.parametrize("chunk", [2**20, 50])
@pytest.mark.parametrize(
    "obs_shape, act_shape",
    [((6, 1), (6, 4)), ((6, 4), (6, 4)), ((1,), (6, 4)), ((6,), (6,)), ((), ()), ((6, 1), (4,))],
)
def test_values_match_independent_networks(chunk, obs_shape, act_shape):
    torch.manual_seed(0)
    q = QValueEnsemble(3, 2, num_nets=4, hidden_sizes=(8, 8), max_chunk_elements=chunk)
    obs, act = torch.randn(*obs_shape, 3), torch.randn(*act_shape, 2)
    out = q(obs, act)
    expected = reference(q, obs, act)
    assert out.shape == expected.shape
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-6)


def test_gradients_match_independent_networks():
    torch.manual_seed(0)
    q = QValueEnsemble(3, 2, num_nets=2, hidden_sizes=(8,), activation="tanh", max_chunk_elements=20)
    obs = torch.randn(5, 1, 3, requires_grad=True)
    act = torch.randn(5, 3, 2, requires_grad=True)
    weights = torch.randn(2, 5, 3, 1)
    (q(obs, act) * weights).sum().backward()
    members = [q.member(i) for i in range(2)]
    obs2, act2 = obs.detach().clone().requires_grad_(), act.detach().clone().requires_grad_()
    x = torch.cat([obs2.expand(5, 3, 3), act2], -1)
    (torch.stack([m(x) for m in members]) * weights).sum().backward()
    torch.testing.assert_close(obs.grad, obs2.grad)
    torch.testing.assert_close(act.grad, act2.grad)
    # the output-layer weight gradient of member 1 equals the stacked one
    torch.testing.assert_close(q.weights[-1].grad[1, :, 0], members[1][-1].weight.grad[0])


def test_bfloat16_is_close_and_output_float32():
    torch.manual_seed(0)
    q = QValueEnsemble(6, 2, num_nets=4, hidden_sizes=(32, 32))
    qb = QValueEnsemble(6, 2, num_nets=4, hidden_sizes=(32, 32), matmul_dtype=torch.bfloat16)
    qb.load_state_dict(q.state_dict())
    obs, act = torch.randn(50, 1, 6), torch.rand(50, 10, 2) * 2 - 1
    exact = q(obs, act)
    for full in (True, False):
        approx = qb(obs, act, full_precision_output=full)
        assert approx.dtype == torch.float32
        assert float((approx - exact).abs().max()) < 0.03 * float(exact.abs().max()) + 1e-3


def test_errors():
    with pytest.raises(ValueError, match="num_nets"):
        QValueEnsemble(3, 2, num_nets=0)
    with pytest.raises(ValueError, match="hidden_sizes"):
        QValueEnsemble(3, 2, hidden_sizes=())
    with pytest.raises(ValueError, match="activation"):
        QValueEnsemble(3, 2, activation="gelu")
    with pytest.raises(ValueError, match="matmul_dtype"):
        QValueEnsemble(3, 2, matmul_dtype=torch.int8)
    q = QValueEnsemble(3, 2, hidden_sizes=(4,))
    with pytest.raises(ValueError, match="observation has width 4"):
        q(torch.randn(2, 4), torch.randn(2, 2))
    with pytest.raises(ValueError, match="action has width 1"):
        q(torch.randn(2, 3), torch.randn(2, 1))
    with pytest.raises(ValueError, match="index"):
        q.member(4)


def test_split_input_linear_matches_dense_and_initialisation_bound():
    torch.manual_seed(0)
    layer = SplitInputLinear((30, 2), 64)
    dense = layer.as_dense_linear()
    a, b = torch.randn(4, 1, 30), torch.randn(4, 5, 2)
    torch.testing.assert_close(layer(a, b), dense(torch.cat([a.expand(4, 5, 30), b], -1)))
    bound = 1 / 32**0.5
    for w in layer.weights:
        assert float(w.abs().max()) <= bound
    # uniform on +-bound: the spread nearly fills the interval
    assert float(layer.weights[0].abs().max()) > 0.9 * bound
    with pytest.raises(ValueError, match="expected 2 inputs"):
        layer(a)
    with pytest.raises(ValueError, match="input 1 has width 3"):
        layer(a, torch.randn(4, 5, 3))
    with pytest.raises(ValueError, match="in_features"):
        SplitInputLinear((3, 0), 4)


def test_reduced_precision_linear():
    x, w, b = torch.randn(7, 5), torch.randn(3, 5), torch.randn(3)
    torch.testing.assert_close(reduced_precision_linear(x, w, b), x @ w.T + b)
    y = reduced_precision_linear(x, w, b, torch.bfloat16)
    assert y.dtype == torch.bfloat16
    torch.testing.assert_close(y.float(), x @ w.T + b, rtol=0.05, atol=0.05)


@pytest.mark.parametrize("needs", [(True, True), (True, False), (False, True)])
def test_value_head_gradients_match_autograd_of_the_plain_product(needs):
    from torchrl_cpf.modules.q_value_ensemble import _ValueHead

    g = torch.Generator().manual_seed(0)
    hidden = torch.randn(3, 7, 5, generator=g, dtype=torch.float64, requires_grad=needs[0])
    weight = torch.randn(3, 5, 1, generator=g, dtype=torch.float64, requires_grad=needs[1])
    upstream = torch.randn(3, 7, 1, generator=g, dtype=torch.float64)
    inputs = [x for x in (hidden, weight) if x.requires_grad]
    ours = torch.autograd.grad((_ValueHead.apply(hidden, weight) * upstream).sum(), inputs)
    plain = torch.autograd.grad((torch.bmm(hidden, weight) * upstream).sum(), inputs)
    for a, b in zip(ours, plain):
        assert a.is_contiguous() or a.shape[-1] == 1
        torch.testing.assert_close(a, b)
    torch.autograd.gradcheck(_ValueHead.apply, (hidden, weight))


def test_forward_with_grad_gives_the_values_of_the_no_grad_forward():
    torch.manual_seed(0)
    q = QValueEnsemble(6, 2, num_nets=4, hidden_sizes=(16, 16))
    obs, act = torch.randn(9, 6), torch.randn(9, 2, requires_grad=True)
    with torch.no_grad():
        reference = q(obs, act)
    values = q(obs, act)  # the output layer's other product (_ValueHead)
    torch.testing.assert_close(values, reference, rtol=1e-6, atol=1e-6)
    values.sum().backward()
    assert act.grad is not None and torch.isfinite(act.grad).all()
