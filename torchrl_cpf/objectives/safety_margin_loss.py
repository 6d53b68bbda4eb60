"""Training loss of the safety-margin estimator (paper Section IV-A b): ``L_reg + alpha_L L_bce``.

For a batch of transitions ``(s, a, s')`` with targets ``z = o(s') - m`` (from
:meth:`~torchrl_cpf.modules.safety_margin_estimator.SafetyMarginEstimator.target_margins`) and
predictions ``z_phi(s, a)``:

* ``L_reg = || z_phi - z ||_2^2`` (summed over the ``n_h`` heads, averaged over the batch);
* ``L_bce = sum_h BCEWithLogits(z_phi^h, 1[z^h > 0])`` (averaged over the batch).

TorchRL convention: the trainer sums every ``loss_*`` entry, so the output holds
``loss_regression = L_reg`` and ``loss_bce = alpha_L * L_bce``. Detached diagnostics of the raw
decision ``{d > 0}`` (``d`` = the estimator's ``unsafe_logit``, no calibration bias) are logged
next to them: ``recall_margin`` / ``precision_margin`` against ``{max_h z^h > 0}`` and, when
``("next", "cost")`` is present, ``recall_cost`` / ``precision_cost`` against ``c = 1`` (NaN
when undefined, e.g. a batch without positives).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
    >>> from torchrl_cpf.objectives.safety_margin_loss import SafetyMarginLoss
    >>> _ = torch.manual_seed(0)
    >>> estimator = SafetyMarginEstimator(5, 2, [3, 4], margins=0.5, hidden_sizes=[16])
    >>> loss = SafetyMarginLoss(estimator, alpha_bce=0.1)
    >>> td = TensorDict({
    ...     "observation": torch.rand(32, 5), "action": torch.rand(32, 2),
    ...     ("next", "observation"): torch.rand(32, 5),
    ...     ("next", "cost"): torch.randint(0, 2, (32, 1)).float()}, [32])
    >>> out = loss(td)
    >>> sorted(k for k in out.keys() if k.startswith("loss_"))
    ['loss_bce', 'loss_regression']
    >>> (out["loss_regression"] + out["loss_bce"]).backward()
    >>> bool(torch.isfinite(out["recall_cost"]) | torch.isnan(out["recall_cost"]))
    True
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator


def _recall_precision(
    predicted: torch.Tensor, actual: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    true_positive = (predicted & actual).sum().to(torch.float32)
    positives = actual.sum().to(torch.float32)
    predicted_positives = predicted.sum().to(torch.float32)
    nan = torch.tensor(float("nan"), device=predicted.device)
    recall = torch.where(positives > 0, true_positive / positives.clamp_min(1), nan)
    precision = torch.where(
        predicted_positives > 0, true_positive / predicted_positives.clamp_min(1), nan
    )
    return recall, precision


class SafetyMarginLoss(LossModule):
    """``L = L_reg + alpha_L * L_bce`` for a :class:`SafetyMarginEstimator` (see module docstring).

    Args:
        estimator: the estimator to train (its parameters are made functional).

    Keyword Args:
        alpha_bce: ``alpha_L >= 0`` (default 1.0).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` over the batch.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (``set_keys``).

        Attributes:
            observation: the state ``s``. Defaults to ``"observation"``.
            action: the action ``a``. Defaults to ``"action"``.
            next_observation: ``s'``, source of the targets.
                Defaults to ``("next", "observation")``.
            cost: the binary cost (diagnostics only). Defaults to ``("next", "cost")``.
            safety_margins: where the predicted margins are written.
                Defaults to ``"safety_margins"``.
            unsafe_logit: where ``d`` is written. Defaults to ``"unsafe_logit"``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        next_observation: NestedKey = ("next", "observation")
        cost: NestedKey = ("next", "cost")
        safety_margins: NestedKey = "safety_margins"
        unsafe_logit: NestedKey = "unsafe_logit"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = [
        "loss_regression",
        "loss_bce",
        "recall_margin",
        "precision_margin",
        "recall_cost",
        "precision_cost",
    ]

    estimator_network: SafetyMarginEstimator
    estimator_network_params: TensorDictParams
    target_estimator_network_params: TensorDictParams

    def __init__(
        self,
        estimator: SafetyMarginEstimator,
        *,
        alpha_bce: float = 1.0,
        reduction: str | None = None,
    ) -> None:
        if not isinstance(estimator, SafetyMarginEstimator):
            raise TypeError(
                f"SafetyMarginLoss needs a SafetyMarginEstimator, got {type(estimator).__name__}"
            )
        if (
            isinstance(alpha_bce, bool)
            or not isinstance(alpha_bce, (int, float))
            or not math.isfinite(alpha_bce)
            or alpha_bce < 0
        ):
            raise ValueError(f"alpha_bce must be a finite number >= 0, got {alpha_bce!r}")
        if reduction is None:
            reduction = "mean"
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        self._in_keys = None
        super().__init__()
        self.convert_to_functional(estimator, "estimator_network", create_target_params=False)
        self.alpha_bce = float(alpha_bce)
        self.reduction = reduction

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._in_keys = None  # no value estimator; in_keys follow the tensor keys

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            keys = self.tensor_keys
            self._in_keys = [keys.observation, keys.action, keys.next_observation, keys.cost]
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:
        self._in_keys = values

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Compute ``loss_regression``, ``loss_bce`` and the recall/precision diagnostics."""
        keys = self.tensor_keys
        observation = tensordict.get(keys.observation)
        action = tensordict.get(keys.action)
        next_observation = tensordict.get(keys.next_observation)
        with self.estimator_network_params.to_module(self.estimator_network):
            target = self.estimator_network.target_margins(next_observation)
            margins = self.estimator_network.predict_margins(observation, action)
            logit = self.estimator_network.reduce_margins(margins)
        target = target.to(margins.dtype)
        loss_regression = (margins - target).pow(2).sum(-1)
        loss_bce = F.binary_cross_entropy_with_logits(
            margins, (target > 0).to(margins.dtype), reduction="none"
        ).sum(-1)
        loss_regression = self._reduce_loss(loss_regression, tensordict)
        loss_bce = self.alpha_bce * self._reduce_loss(loss_bce, tensordict)

        tensordict.set(keys.safety_margins, margins.detach())
        tensordict.set(keys.unsafe_logit, logit.detach().unsqueeze(-1))
        predicted = logit.detach() > 0
        recall_margin, precision_margin = _recall_precision(predicted, target.max(-1).values > 0)
        cost = tensordict.get(keys.cost, None)
        if cost is not None:
            recall_cost, precision_cost = _recall_precision(
                predicted, cost.reshape(predicted.shape) > 0
            )
        else:
            recall_cost = precision_cost = torch.tensor(float("nan"), device=predicted.device)
        out = {
            "loss_regression": loss_regression,
            "loss_bce": loss_bce,
            "recall_margin": recall_margin,
            "precision_margin": precision_margin,
            "recall_cost": recall_cost,
            "precision_cost": precision_cost,
        }
        batch_size = tensordict.batch_size if self.reduction == "none" else []
        if self.reduction == "none":
            out = {k: v for k, v in out.items() if k.startswith("loss_")}
        td_out = TensorDict(out, batch_size=batch_size)
        self._clear_weakrefs(tensordict, td_out, "estimator_network_params")
        return td_out
