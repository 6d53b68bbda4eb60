"""PosteriorCalibrator: dataset pass, recalibration without the network, the smoothed penalty."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ListStorage, ReplayBuffer
from torchrl.data import TensorDictReplayBuffer

from torchrl_cpf.calibration.calibrate_bias import calibrate_bias
from torchrl_cpf.calibration.reject_all_warning import RejectAllWarning
from torchrl_cpf.objectives.posterior_calibrator import PosteriorCalibrator

OBS_DIM, ACT_DIM = 4, 2


class CountingLinearMargin(torch.nn.Module):
    """Stand-in margin network d = w . [obs, act] + c that counts its forward calls."""

    def __init__(self) -> None:
        super().__init__()
        self.linear = torch.nn.Linear(OBS_DIM + ACT_DIM, 1)
        with torch.no_grad():
            self.linear.weight.normal_(0.0, 0.05)
            self.linear.weight[0, 0] = 1.0
            self.linear.bias.fill_(-1.0)
        self.calls = 0

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return self.linear(torch.cat([observation, action], -1))


def make_estimator() -> TensorDictModule:
    torch.manual_seed(0)
    estimator = TensorDictModule(CountingLinearMargin(), in_keys=["observation", "action"],
                                 out_keys=["unsafe_logit"])
    estimator.register_buffer("calibration_bias", torch.tensor(0.0))
    return estimator


def make_data(n: int, seed: int = 1) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS_DIM, generator=gen)
    action = torch.rand(n, ACT_DIM, generator=gen) * 2 - 1
    cost = (obs[:, :1] + 0.4 * torch.randn(n, 1, generator=gen) > 1.0).float()
    return TensorDict({"observation": obs, "action": action, ("next", "cost"): cost}, [n])


def make_buffer(data: TensorDict, storage=None) -> TensorDictReplayBuffer:
    storage = LazyTensorStorage(data.shape[0]) if storage is None else storage
    buffer = TensorDictReplayBuffer(storage=storage, batch_size=256)
    buffer.extend(data)
    return buffer


def direct_margins(estimator: TensorDictModule, data: TensorDict) -> torch.Tensor:
    with torch.no_grad():
        return estimator(data.select("observation", "action").clone())["unsafe_logit"].reshape(-1)


# --------------------------------------------------------------------------- dataset pass
def test_chunked_margins_equal_unchunked_and_memmap_equals_memory(tmp_path):
    data = make_data(1000)
    estimator = make_estimator()
    whole = direct_margins(estimator, data)
    certs = []
    for storage, chunk in [(None, 7), (None, 100_000), (LazyMemmapStorage(1000, scratch_dir=tmp_path), 64)]:
        calibrator = PosteriorCalibrator(estimator, make_buffer(data, storage), epsilon=0.0,
                                         w_bar=1.0, chunk_size=chunk)
        torch.testing.assert_close(calibrator.margins, whole, rtol=0, atol=1e-6)
        torch.testing.assert_close(calibrator.costs, data["next", "cost"].reshape(-1))
        certs.append(calibrator.calibrate(0.05))
    assert all(c.n_accept == certs[0].n_accept for c in certs)
    assert all(c.n_plus_unsafe == certs[0].n_plus_unsafe for c in certs)


def test_calibration_equals_calibrate_bias_on_the_margins_and_writes_the_bias():
    data = make_data(2000)
    estimator = make_estimator()
    calibrator = PosteriorCalibrator(estimator, make_buffer(data), epsilon=0.018,
                                     w_bar_numerator=0.10, xi=0.1, chunk_size=300)
    p_unsafe = int(data["next", "cost"].sum()) / 2000
    assert calibrator.w_bar == pytest.approx(0.10 / p_unsafe)
    margins = direct_margins(estimator, data)
    for delta in (0.02, 0.04, 0.08):
        cert = calibrator.calibrate(delta)
        expected = calibrate_bias(margins, data["next", "cost"].reshape(-1), delta=delta,
                                  epsilon=0.018, w_bar=0.10 / p_unsafe, xi=0.1)
        assert cert == expected
        assert estimator.calibration_bias.dtype == torch.float32
        assert estimator.calibration_bias.item() == cert.bias  # float32-exact
        # the deployed decision (d + bias > 0 in float32) accepts exactly n_accept transitions
        accepted = ~(direct_margins(estimator, data) + estimator.calibration_bias > 0)
        assert int(accepted.sum()) == cert.n_accept
        assert calibrator.certificate is cert and calibrator.delta == delta


def test_recalibration_does_not_call_the_network():
    data = make_data(1000)
    estimator = make_estimator()
    network = estimator.module
    calibrator = PosteriorCalibrator(estimator, make_buffer(data), epsilon=0.0, w_bar=2.0,
                                     chunk_size=128)
    assert network.calls == 0  # construction is lazy
    first = calibrator.calibrate(0.02)
    assert network.calls == math.ceil(1000 / 128)
    certs = [calibrator.calibrate(delta) for delta in (0.04, 0.08, 0.03)]
    assert network.calls == math.ceil(1000 / 128)
    assert certs[0].n_accept >= first.n_accept
    assert estimator.calibration_bias.item() == certs[-1].bias
    # refresh_margins is the explicit invalidation: one more pass, new weights taken into account
    with torch.no_grad():
        network.linear.bias.add_(0.5)
    calibrator.refresh_margins()
    assert network.calls == 2 * math.ceil(1000 / 128)
    torch.testing.assert_close(calibrator.margins, direct_margins(estimator, data))


def test_reject_all_writes_inf_and_warns():
    data = make_data(500)
    data["next", "cost"] = (data["observation"][:, :1] < -1.0).float()  # estimator inverted
    estimator = make_estimator()
    calibrator = PosteriorCalibrator(estimator, make_buffer(data), epsilon=0.0, w_bar=50.0)
    with pytest.warns(RejectAllWarning, match="EVERY action"):
        cert = calibrator.calibrate(0.02)
    assert cert.bias == math.inf and estimator.calibration_bias.item() == math.inf
    with pytest.raises(ValueError, match="calibration_bias is inf"):
        calibrator(data[:256])


def test_set_keys_reads_renamed_cost():
    data = make_data(600)
    data["next", "unsafe"] = data["next", "cost"]
    del data["next", "cost"]
    estimator = make_estimator()
    calibrator = PosteriorCalibrator(estimator, make_buffer(data), epsilon=0.0, w_bar=1.0)
    with pytest.raises(ValueError, match=r"lacks the key\(s\) \[\('next', 'cost'\)\]"):
        calibrator.calibrate(0.1)
    calibrator.set_keys(cost=("next", "unsafe"))
    assert ("next", "unsafe") in calibrator.in_keys
    cert = calibrator.calibrate(0.1)
    assert cert.n_unsafe == int(data["next", "unsafe"].sum())


# --------------------------------------------------------------------------- the loss
def soft_penalty_by_hand(margins, costs, bias, xi, temperature, prior, delta, eps, w_bar, beta):
    r = math.sqrt(2) * xi
    unsafe = costs == 1
    acc = torch.sigmoid(-(margins + bias) / temperature).mean()
    plus_unsafe = torch.sigmoid(-(margins + bias - r) / temperature)[unsafe].mean()
    minus = torch.sigmoid(-(margins + bias + r) / temperature)
    posterior = plus_unsafe * prior[1] / (minus[~unsafe].mean() * prior[0]
                                          + minus[unsafe].mean() * prior[1])
    delta_prime = (delta - eps) / (w_bar * acc)
    return beta * torch.relu(posterior - delta_prime), posterior, acc, delta_prime


def test_loss_matches_the_smoothed_penalty_and_has_gradients():
    data = make_data(3000)
    estimator = make_estimator()
    buffer = make_buffer(data)
    calibrator = PosteriorCalibrator(estimator, buffer, epsilon=0.018, w_bar=3.0, xi=0.1,
                                     beta=7.0, temperature=0.2)
    calibrator.calibrate(0.04)
    with torch.no_grad():  # a permissive bias, so that the penalty is active
        estimator.calibration_bias.fill_(-1.5)
    batch = data[:512]
    out = calibrator(batch)
    assert set(out.keys()) == {"loss_posterior", "posterior_soft", "p_accept_soft", "delta_prime"}
    assert out.batch_size == torch.Size([])
    with torch.no_grad():
        margins = direct_margins(estimator, batch)
    expected, posterior, acc, delta_prime = soft_penalty_by_hand(
        margins.double(), batch["next", "cost"].reshape(-1).double(), -1.5, 0.1, 0.2,
        calibrator.prior, 0.04, 0.018, 3.0, 7.0)
    assert expected.item() > 0
    torch.testing.assert_close(out["loss_posterior"].double(), expected, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(out["posterior_soft"].double(), posterior, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(out["p_accept_soft"].double(), acc, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(out["delta_prime"].double(), delta_prime, rtol=1e-4, atol=1e-7)
    assert not out["posterior_soft"].requires_grad
    out["loss_posterior"].backward()
    grad = estimator.module.linear.weight.grad
    assert grad is not None and bool(torch.isfinite(grad).all()) and grad.abs().sum() > 0
    # the penalty is zero (and so is its gradient) when the posterior is far below delta'
    with torch.no_grad():
        estimator.calibration_bias.fill_(calibrator.calibrate(0.5).bias + 3.0)
    assert calibrator(batch)["loss_posterior"].item() == 0.0


def test_loss_errors():
    data = make_data(1000)
    estimator = make_estimator()
    calibrator = PosteriorCalibrator(estimator, make_buffer(data), epsilon=0.0, w_bar=1.0)
    with pytest.raises(ValueError, match="no delta for the posterior penalty"):
        calibrator(data[:256])
    calibrator.calibrate(0.1)
    safe_only = data[data["next", "cost"].reshape(-1) == 0][:100]
    with pytest.raises(ValueError, match="batch holds 0 unsafe and 100 safe"):
        calibrator(safe_only)
    bad = data[:256].clone()
    bad["observation"][17, 2] = float("nan")
    with pytest.raises(ValueError, match=r"'observation' of batch row 17 contains a non-finite"):
        calibrator(bad)


# --------------------------------------------------------------------------- bad input
def test_exactly_one_of_w_bar_arguments():
    buffer = make_buffer(make_data(100))
    with pytest.raises(ValueError, match="exactly one of w_bar.*w_bar=None, w_bar_numerator=None"):
        PosteriorCalibrator(make_estimator(), buffer, epsilon=0.0)
    with pytest.raises(ValueError, match="exactly one of w_bar.*w_bar=2.0, w_bar_numerator=0.1"):
        PosteriorCalibrator(make_estimator(), buffer, epsilon=0.0, w_bar=2.0, w_bar_numerator=0.1)
    with pytest.raises(ValueError, match="w_bar_numerator must be <= 1.0, got 1.5"):
        PosteriorCalibrator(make_estimator(), buffer, epsilon=0.0, w_bar_numerator=1.5)
    with pytest.raises(ValueError, match="w_bar must be > 0.0, got -1.0"):
        PosteriorCalibrator(make_estimator(), buffer, epsilon=0.0, w_bar=-1.0)


def test_empty_buffer_and_nan_observations(tmp_path):
    empty = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
    calibrator = PosteriorCalibrator(make_estimator(), empty, epsilon=0.0, w_bar=1.0)
    with pytest.raises(ValueError, match="the replay buffer is empty"):
        calibrator.calibrate(0.05)
    data = make_data(300)
    data["observation"][123, 1] = float("nan")
    calibrator = PosteriorCalibrator(
        make_estimator(), make_buffer(data, LazyMemmapStorage(300, scratch_dir=tmp_path)),
        epsilon=0.0, w_bar=1.0, chunk_size=50)
    with pytest.raises(ValueError, match=r"'observation' of storage index 123 contains a non-fin"):
        calibrator.calibrate(0.05)
    data = make_data(300)
    data["action"][5, 0] = float("inf")
    calibrator = PosteriorCalibrator(make_estimator(), make_buffer(data), epsilon=0.0, w_bar=1.0)
    with pytest.raises(ValueError, match=r"'action' of storage index 5 contains a non-finite "
                                         r"value \(inf\)"):
        calibrator.refresh_margins()


def test_single_class_buffer_and_bad_delta():
    data = make_data(200)
    data["next", "cost"].zero_()
    calibrator = PosteriorCalibrator(make_estimator(), make_buffer(data), epsilon=0.0,
                                     w_bar_numerator=0.1)
    with pytest.raises(ValueError, match="holds 0 unsafe and 200 safe"):
        calibrator.w_bar
    with pytest.raises(ValueError, match=r"no c=1 \(unsafe\) sample"):
        calibrator.calibrate(0.05)
    calibrator = PosteriorCalibrator(make_estimator(), make_buffer(make_data(200)),
                                     epsilon=0.018, w_bar=1.0)
    with pytest.raises(ValueError, match="delta=0.01 <= epsilon=0.018"):
        calibrator.calibrate(0.01)
    with pytest.raises(ValueError, match="delta=0.01 <= epsilon=0.018"):
        PosteriorCalibrator(make_estimator(), make_buffer(make_data(200)), epsilon=0.018,
                            w_bar=1.0, delta=0.01)


def test_bad_constructor_arguments():
    buffer = make_buffer(make_data(100))
    with pytest.raises(TypeError, match="estimator must be a tensordict.nn.TensorDictModule"):
        PosteriorCalibrator(torch.nn.Linear(6, 1), buffer, epsilon=0.0, w_bar=1.0)
    no_bias = TensorDictModule(torch.nn.Linear(6, 1), ["observation"], ["unsafe_logit"])
    with pytest.raises(TypeError, match="scalar tensor buffer `calibration_bias`"):
        PosteriorCalibrator(no_bias, buffer, epsilon=0.0, w_bar=1.0)
    with pytest.raises(TypeError, match="LazyTensorStorage or LazyMemmapStorage.*ListStorage"):
        PosteriorCalibrator(make_estimator(), ReplayBuffer(storage=ListStorage(10)),
                            epsilon=0.0, w_bar=1.0)
    with pytest.raises(ValueError, match="chunk_size must be a positive int, got 0"):
        PosteriorCalibrator(make_estimator(), buffer, epsilon=0.0, w_bar=1.0, chunk_size=0)
    with pytest.raises(ValueError, match="temperature must be > 0.0, got 0.0"):
        PosteriorCalibrator(make_estimator(), buffer, epsilon=0.0, w_bar=1.0, temperature=0.0)
    with pytest.raises(ValueError, match="epsilon must be >= 0.0, got -0.5"):
        PosteriorCalibrator(make_estimator(), buffer, epsilon=-0.5, w_bar=1.0)
    with pytest.raises(ValueError, match="xi must be >= 0.0, got -1.0"):
        PosteriorCalibrator(make_estimator(), buffer, epsilon=0.0, w_bar=1.0, xi=-1.0)
    with pytest.raises(ValueError, match=r"prior must be < 1.0, got 1.0"):
        PosteriorCalibrator(make_estimator(), buffer, epsilon=0.0, w_bar=1.0, prior=1.0)
