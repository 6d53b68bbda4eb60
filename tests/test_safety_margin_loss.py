from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
from torchrl_cpf.objectives.safety_margin_loss import SafetyMarginLoss

OBS, ACT = 6, 2
HEADS = [3, 4, 5]


def make_estimator() -> SafetyMarginEstimator:
    torch.manual_seed(0)
    return SafetyMarginEstimator(OBS, ACT, safety_indices=HEADS, margins=0.6, hidden_sizes=[32])


def make_batch(n: int = 64, with_cost: bool = True, seed: int = 1) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    data = {
        "observation": torch.rand(n, OBS, generator=g),
        "action": torch.rand(n, ACT, generator=g) * 2 - 1,
        ("next", "observation"): torch.rand(n, OBS, generator=g),
    }
    if with_cost:
        data[("next", "cost")] = torch.randint(0, 2, (n, 1), generator=g).float()
    return TensorDict(data, [n])


def manual_terms(estimator, td):
    margins = estimator.predict_margins(td["observation"], td["action"]).detach()
    target = td["next", "observation"][:, HEADS] - 0.6
    reg = ((margins - target) ** 2).sum(-1).mean()
    label = (target > 0).float()
    # BCE with logits written out: -[y log sigmoid(x) + (1 - y) log(1 - sigmoid(x))]
    bce = -(label * torch.log(torch.sigmoid(margins)) + (1 - label) * torch.log(1 - torch.sigmoid(margins)))
    return margins, target, reg, bce.sum(-1).mean()


def test_loss_values_match_the_paper_formula():
    estimator = make_estimator()
    loss = SafetyMarginLoss(estimator, alpha_bce=0.3)
    td = make_batch()
    out = loss(td)
    _, _, reg, bce = manual_terms(estimator, td)
    torch.testing.assert_close(out["loss_regression"].detach(), reg, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss_bce"].detach(), 0.3 * bce, rtol=1e-5, atol=1e-6)
    assert td["safety_margins"].shape == (64, 3) and td["unsafe_logit"].shape == (64, 1)


def test_recall_precision_against_brute_force_counts():
    estimator = make_estimator()
    loss = SafetyMarginLoss(estimator)
    td = make_batch(256)
    out = loss(td)
    margins, target, _, _ = manual_terms(estimator, td)
    predicted = [bool(m.max() > 0) for m in margins]
    margin_positive = [bool(t.max() > 0) for t in target]
    cost_positive = [bool(c > 0) for c in td["next", "cost"][:, 0]]

    def rates(actual):
        tp = sum(p and a for p, a in zip(predicted, actual))
        recall = tp / sum(actual) if sum(actual) else math.nan
        precision = tp / sum(predicted) if sum(predicted) else math.nan
        return recall, precision

    for name, actual in (("margin", margin_positive), ("cost", cost_positive)):
        recall, precision = rates(actual)
        assert out[f"recall_{name}"].item() == pytest.approx(recall, nan_ok=True)
        assert out[f"precision_{name}"].item() == pytest.approx(precision, nan_ok=True)


def test_cost_metrics_nan_without_cost_and_without_positives():
    estimator = make_estimator()
    loss = SafetyMarginLoss(estimator)
    out = loss(make_batch(with_cost=False))
    assert math.isnan(out["recall_cost"].item()) and math.isnan(out["precision_cost"].item())
    td = make_batch()
    td["next", "cost"].zero_()
    assert math.isnan(loss(td)["recall_cost"].item())


def test_gradients_reach_the_original_estimator_and_training_reduces_the_loss():
    estimator = make_estimator()
    loss = SafetyMarginLoss(estimator, alpha_bce=0.1)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    before = estimator.module.first_layer.weights[0].detach().clone()
    # Learnable task: the next lidar components are a fixed function of (s, a).
    td = make_batch(512)
    td["next", "observation"][:, HEADS] = (
        0.5 + 0.4 * torch.tanh(td["observation"][:, :3] + td["action"][:, :1])
    )
    first = None
    for _ in range(150):
        out = loss(td.clone())
        total = out["loss_regression"] + out["loss_bce"]
        if first is None:
            first = total.item()
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
    assert total.item() < 0.7 * first
    assert not torch.equal(before, estimator.module.first_layer.weights[0].detach())
    # The trained original estimator (the one the filter uses) is what the loss evaluates.
    _, _, reg, _ = manual_terms(estimator, td)
    torch.testing.assert_close(loss(td.clone())["loss_regression"].detach(), reg, rtol=1e-5, atol=1e-6)
    assert estimator.calibration_bias.item() == 0.0


def test_reduction_none_and_sum():
    estimator = make_estimator()
    td = make_batch(32)
    mean = SafetyMarginLoss(estimator)(td.clone())
    per_sample = SafetyMarginLoss(estimator, reduction="none")(td.clone())
    summed = SafetyMarginLoss(estimator, reduction="sum")(td.clone())
    assert per_sample["loss_regression"].shape == (32,)
    torch.testing.assert_close(per_sample["loss_regression"].mean(), mean["loss_regression"])
    torch.testing.assert_close(summed["loss_bce"], per_sample["loss_bce"].sum())


def test_set_keys():
    estimator = make_estimator()
    loss = SafetyMarginLoss(estimator)
    td = make_batch()
    renamed = TensorDict(
        {
            "obs": td["observation"],
            "act": td["action"],
            ("next", "obs"): td["next", "observation"],
            ("next", "unsafe"): td["next", "cost"],
        },
        td.batch_size,
    )
    loss.set_keys(observation="obs", action="act", next_observation=("next", "obs"), cost=("next", "unsafe"))
    assert set(loss.in_keys) == {"obs", "act", ("next", "obs"), ("next", "unsafe")}
    out = loss(renamed)
    reference = SafetyMarginLoss(estimator)(td)
    torch.testing.assert_close(out["loss_regression"], reference["loss_regression"])
    torch.testing.assert_close(out["recall_cost"], reference["recall_cost"], equal_nan=True)
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(reward="r")


@pytest.mark.parametrize("alpha", [-0.1, float("nan"), float("inf"), True])
def test_error_bad_alpha(alpha):
    with pytest.raises(ValueError, match="alpha_bce must be a finite number >= 0"):
        SafetyMarginLoss(make_estimator(), alpha_bce=alpha)


def test_error_bad_estimator_and_reduction():
    with pytest.raises(TypeError, match="needs a SafetyMarginEstimator, got Linear"):
        SafetyMarginLoss(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="reduction must be"):
        SafetyMarginLoss(make_estimator(), reduction="max")


def test_error_nan_next_observation():
    td = make_batch()
    td["next", "observation"][3, 4] = float("nan")
    with pytest.raises(ValueError, match="next_observation contains non-finite"):
        SafetyMarginLoss(make_estimator())(td)
