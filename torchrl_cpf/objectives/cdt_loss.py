"""``CDTLoss``: OSRL's training objective of the Constrained Decision Transformer.

The loss reads a batch of trajectory segments (batch ``[B, K]``, as
:func:`~torchrl_cpf.data.trajectory_segments.trajectory_segment_buffer` samples them), runs the
:class:`~torchrl_cpf.modules.constrained_decision_transformer.ConstrainedDecisionTransformer`
on them with its functional parameters, and returns, averaged over the real (``"mask"``) steps:

* ``loss_action``: for the Gaussian head (OSRL's ``stochastic=True``)
  ``-(log_likelihood + alpha * entropy)`` with ``alpha = exp(log_temperature)`` held fixed,
  the log-likelihood and entropy of the dataset action averaged over steps and action
  dimensions (as OSRL); for the deterministic head the mean squared error.
* ``loss_temperature`` (Gaussian head, unless ``entropy_regularisation=False``):
  ``alpha * (entropy - target_entropy)`` with the entropy held fixed, which moves
  ``log_temperature`` alone (OSRL's temperature update; ``target_entropy = -action_dim``).
* ``loss_cost`` (when ``cost_loss_weight > 0``): ``cost_loss_weight`` times the negative
  log-likelihood of the step's binary cost under the cost head (OSRL's auxiliary
  classification, weight 0.02).

So ``loss_action + loss_cost`` is OSRL's model loss. ``loss_action`` sends no gradient to the
cost head nor to ``log_temperature``, ``loss_cost`` none to the action head, and
``loss_temperature`` reaches ``log_temperature`` only. The optimiser (OSRL: AdamW, lr 1e-4,
weight decay 1e-4, gradient clip 0.25, linear warm-up; Adam lr 1e-4 for the temperature) lives
in the training loop. Diagnostics (no gradient): ``log_likelihood``, ``entropy``,
``temperature``, ``action_mse``, ``cost_nll``, ``cost_accuracy``.

Where OSRL divides masked sums by all ``B K`` positions (padding included) this loss averages
over the real steps only; the two differ only by the fraction of padding per batch.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cpf.objectives.cdt_loss import CDTLoss
    >>> loss = CDTLoss.make(3, 2, context_length=4, max_timestep=20, embedding_dim=16,
    ...                     num_layers=1, num_heads=2)
    >>> b, k = 5, 4
    >>> batch = TensorDict({"observation": torch.randn(b, k, 3),
    ...     "action": torch.rand(b, k, 2) * 2 - 1, "reward_to_go": torch.randn(b, k, 1),
    ...     "cost_to_go": torch.randn(b, k, 1), "timestep": torch.randint(0, 20, (b, k, 1)),
    ...     "mask": torch.ones(b, k, 1, dtype=torch.bool),
    ...     ("next", "cost"): torch.randint(0, 2, (b, k, 1)).float()}, [b, k])
    >>> out = loss(batch)
    >>> sorted(key for key in out.keys() if key.startswith("loss_"))
    ['loss_action', 'loss_cost', 'loss_temperature']
    >>> loss.set_keys(cost="unsafe")
    >>> ("next", "unsafe") in loss.in_keys
    True
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torch.nn import functional as F
from torchrl.objectives import LossModule

from torchrl_cpf.modules.cdt_actor import CDTActor
from torchrl_cpf.modules.constrained_decision_transformer import ConstrainedDecisionTransformer
from torchrl_cpf.utils.argument_checks import check_positive_finite

__all__ = ["CDTLoss"]


class CDTLoss(LossModule):
    """OSRL's CDT objective as a TorchRL ``LossModule`` (see the module docstring).

    Args:
        actor_network: the :class:`ConstrainedDecisionTransformer`.

    Keyword Args:
        cost_loss_weight: weight of the cost-prediction term (OSRL 0.02; 0 leaves it out).
        entropy_regularisation: add ``alpha * entropy`` to the Gaussian action loss and learn
            ``alpha`` (OSRL's default; ``False`` is OSRL's ``no_entropy``).
        init_temperature: initial ``alpha`` (OSRL 0.1).
        target_entropy: ``"auto"`` (``-action_dim``, OSRL) or a number.

    Raises:
        TypeError: ``actor_network`` of the wrong type.
        ValueError: a negative or non-finite ``cost_loss_weight``, ``init_temperature <= 0``,
            a bad ``target_entropy``; at forward, a missing entry or wrong shapes.

    Examples:
        >>> from torchrl_cpf.objectives.cdt_loss import CDTLoss
        >>> loss = CDTLoss.make(3, 2, context_length=2, max_timestep=5, embedding_dim=8,
        ...                     num_layers=1, num_heads=2, action_head="deterministic",
        ...                     cost_loss_weight=0.0)
        >>> loss.out_keys
        ['loss_action']
        >>> type(loss.actor).__name__
        'CDTActor'
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads (set them with ``set_keys``).

        Attributes:
            observation: ``[B, K, obs]`` observations.
            action: ``[B, K, act]`` dataset actions (inputs and targets).
            reward_to_go: ``[B, K, 1]`` reward-to-go.
            cost_to_go: ``[B, K, 1]`` cost-to-go.
            timestep: ``[B, K, 1]`` step index in the episode (integer).
            mask: ``[B, K, 1]`` real (not padded) steps.
            cost: read as ``("next", cost)``, the step's binary cost (cost term only).
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward_to_go: NestedKey = "reward_to_go"
        cost_to_go: NestedKey = "cost_to_go"
        timestep: NestedKey = "timestep"
        mask: NestedKey = "mask"
        cost: NestedKey = "cost"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    actor_network: ConstrainedDecisionTransformer
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: ConstrainedDecisionTransformer,
        *,
        cost_loss_weight: float = 0.02,
        entropy_regularisation: bool = True,
        init_temperature: float = 0.1,
        target_entropy: float | str = "auto",
    ) -> None:
        if not isinstance(actor_network, ConstrainedDecisionTransformer):
            raise TypeError(
                "actor_network must be a ConstrainedDecisionTransformer, got "
                f"{type(actor_network).__name__}"
            )
        if (isinstance(cost_loss_weight, bool) or not isinstance(cost_loss_weight, (int, float))
                or not math.isfinite(cost_loss_weight) or cost_loss_weight < 0):
            raise ValueError(f"cost_loss_weight must be a finite number >= 0, got {cost_loss_weight!r}")
        if not isinstance(entropy_regularisation, bool):
            raise TypeError(f"entropy_regularisation must be a bool, got {entropy_regularisation!r}")
        check_positive_finite("init_temperature", init_temperature)
        if target_entropy == "auto":
            target_entropy = -float(actor_network.action_dim)
        elif (isinstance(target_entropy, bool) or not isinstance(target_entropy, (int, float))
              or not math.isfinite(target_entropy)):
            raise ValueError(f"target_entropy must be 'auto' or a finite number, got {target_entropy!r}")
        super().__init__()
        self.cost_loss_weight = float(cost_loss_weight)
        self.target_entropy = float(target_entropy)
        self.learn_temperature = actor_network.stochastic and entropy_regularisation
        self.convert_to_functional(actor_network, "actor_network")
        self.log_temperature = nn.Parameter(
            torch.tensor(math.log(init_temperature), dtype=torch.float32),
            requires_grad=self.learn_temperature,
        )
        # The acting wrapper shares the network; kept out of the submodules so that its
        # parameters are listed once (under actor_network_params).
        self.__dict__["actor"] = CDTActor(actor_network)
        self._in_keys = None

    @classmethod
    def make(
        cls,
        observation_dim: int,
        action_dim: int,
        *,
        cost_loss_weight: float = 0.02,
        entropy_regularisation: bool = True,
        init_temperature: float = 0.1,
        target_entropy: float | str = "auto",
        **model_kwargs: Any,
    ) -> CDTLoss:
        """The loss with a fresh :class:`ConstrainedDecisionTransformer` (``model_kwargs``)."""
        model = ConstrainedDecisionTransformer(observation_dim, action_dim, **model_kwargs)
        return cls(model, cost_loss_weight=cost_loss_weight,
                   entropy_regularisation=entropy_regularisation,
                   init_temperature=init_temperature, target_entropy=target_entropy)

    # ------------------------------------------------------------------ keys
    def _set_in_keys(self) -> None:
        keys = self.tensor_keys
        in_keys = [keys.observation, keys.action, keys.reward_to_go, keys.cost_to_go,
                   keys.timestep, keys.mask]
        if self.cost_loss_weight > 0:
            in_keys.append(("next", keys.cost))
        self._in_keys = in_keys

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:
        self._in_keys = values

    @property
    def out_keys(self) -> list[str]:
        keys = ["loss_action"]
        if self.learn_temperature:
            keys.append("loss_temperature")
        if self.cost_loss_weight > 0:
            keys.append("loss_cost")
        return keys

    @out_keys.setter
    def out_keys(self, values: list[str]) -> None:
        raise AttributeError("the out_keys of this loss follow from its configuration")

    def _forward_value_estimator_keys(self, **kwargs: Any) -> None:
        self._set_in_keys()

    @property
    def temperature(self) -> Tensor:
        """``alpha = exp(log_temperature)``."""
        return self.log_temperature.exp()

    def _read(self, tensordict: TensorDictBase, key: NestedKey, name: str) -> Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise ValueError(
                f"CDTLoss needs the entry {key!r} ({name}); the batch has "
                f"{sorted(map(str, tensordict.keys(True, True)))}"
            )
        return value

    # ------------------------------------------------------------------ forward
    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        observation = self._read(tensordict, keys.observation, "observation")
        action = self._read(tensordict, keys.action, "action")
        reward_to_go = self._read(tensordict, keys.reward_to_go, "reward_to_go")
        cost_to_go = self._read(tensordict, keys.cost_to_go, "cost_to_go")
        timestep = self._read(tensordict, keys.timestep, "timestep")
        mask = self._read(tensordict, keys.mask, "mask")
        if observation.ndim != 3:
            raise ValueError(
                f"{keys.observation!r} must have shape [batch, context, width] (segments), got "
                f"{tuple(observation.shape)}"
            )
        batch_steps = tuple(observation.shape[:2])
        if tuple(mask.shape) not in (batch_steps, batch_steps + (1,)):
            raise ValueError(f"{keys.mask!r} has shape {tuple(mask.shape)}, expected {batch_steps + (1,)}")
        weight = mask.reshape(batch_steps).to(observation.dtype)
        count = weight.sum().clamp(min=1.0)
        network = self.actor_network
        with self.actor_network_params.to_module(network):
            outputs = network(observation, action, reward_to_go, cost_to_go, timestep)
        cost_logits = outputs[-1]
        out: dict[str, Tensor] = {}
        squared = (outputs[0] - action).square().mean(-1)
        out["action_mse"] = ((squared * weight).sum() / count).detach()
        if network.stochastic:
            dist = torch.distributions.Normal(outputs[0], outputs[1])
            log_likelihood = (dist.log_prob(action).mean(-1) * weight).sum() / count
            entropy = (dist.entropy().mean(-1) * weight).sum() / count
            alpha = self.temperature
            bonus = alpha.detach() * entropy if self.learn_temperature else 0.0
            out["loss_action"] = -(log_likelihood + bonus)
            if self.learn_temperature:
                out["loss_temperature"] = alpha * (entropy.detach() - self.target_entropy)
            out["log_likelihood"] = log_likelihood.detach()
            out["entropy"] = entropy.detach()
            out["temperature"] = alpha.detach()
        else:
            out["loss_action"] = (squared * weight).sum() / count
        if self.cost_loss_weight > 0:
            cost = self._read(tensordict, ("next", keys.cost), "cost")
            if cost.numel() != weight.numel():
                raise ValueError(
                    f"('next', {keys.cost!r}) has shape {tuple(cost.shape)}, expected "
                    f"{batch_steps + (1,)}"
                )
            labels = (cost.reshape(batch_steps) > 0).long()
            nll = F.cross_entropy(cost_logits.reshape(-1, 2), labels.reshape(-1), reduction="none")
            cost_nll = (nll * weight.reshape(-1)).sum() / count
            out["loss_cost"] = self.cost_loss_weight * cost_nll
            out["cost_nll"] = cost_nll.detach()
            correct = (cost_logits.argmax(-1) == labels).to(weight.dtype)
            out["cost_accuracy"] = ((correct * weight).sum() / count).detach()
        return TensorDict(out, batch_size=[])
