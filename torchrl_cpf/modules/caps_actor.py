r"""CAPS (Chemingui et al., AAAI 2025): the multi-head actor and the switching policy.

Constraint-Adaptive Policy Switching trains ``K`` policies that share one body and differ in the
reward-cost trade-off they optimise (:class:`~torchrl_cpf.objectives.caps_loss.CAPSLoss`), and
deploys them behind a per-state switch. At state ``s`` every head ``k`` proposes an action
``a_k`` (its mean ``tanh(loc_k)`` under ``ExplorationType.DETERMINISTIC``, a sample under
``RANDOM``); with the pessimistic values ``Q_r(s, a) = min_j Q_r^j(s, a)`` (reward ensemble) and
``Q_c(s, a) = max_j Q_c^j(s, a)`` (cost ensemble) and the per-step threshold ``kappa``:

* the heads with ``max(Q_c(s, a_k), 0) < kappa`` are *feasible*; if there is one, the policy
  takes the feasible head of highest ``Q_r(s, a_k)``;
* otherwise it takes the head of lowest ``Q_c(s, a_k)``.

Ties go to the lowest head index. This is the rule of the CAPS authors' ``select_head``
(including the ``max(., 0)`` and the strict ``<``, so ``kappa = 0`` always falls back to the
lowest-cost head). ``kappa`` is a buffer of :class:`CAPSPolicy` (``set_cost_threshold`` /
``set_cost_limit``): a new cost limit at deployment needs no retraining. With ``threshold_key``
set, a per-row threshold read from the input tensordict replaces the buffer (e.g. a threshold
that follows the remaining episode budget, as the CAPS authors' evaluation does).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cpf.modules.q_value_ensemble import QValueEnsemble
    >>> actor = MultiHeadActor(observation_dim=3, action_dim=2, num_heads=4, hidden_sizes=(8,))
    >>> loc, scale = actor(torch.randn(5, 3))
    >>> loc.shape
    torch.Size([5, 4, 2])
    >>> q_r = QValueEnsemble(3, 2, num_nets=2, hidden_sizes=(8,))
    >>> q_c = QValueEnsemble(3, 2, num_nets=2, hidden_sizes=(8,))
    >>> policy = CAPSPolicy(actor, q_r, q_c, cost_threshold=2.0)
    >>> out = policy(TensorDict({"observation": torch.randn(5, 3)}, [5]))
    >>> out["action"].shape, out["caps", "head"].shape, out["caps", "feasible"].dtype
    (torch.Size([5, 2]), torch.Size([5, 1]), torch.bool)
    >>> policy.set_cost_limit(20.0, gamma=0.99, episode_length=1000)   # a new limit, no retraining
    >>> round(float(policy.cost_threshold), 4)
    1.9999
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.modules import MLP, TanhNormal

from torchrl_cpf.modules.io_widths import check_input_width, check_io_widths, register_io_widths
from torchrl_cpf.modules.q_value_ensemble import QValueEnsemble
from torchrl_cpf.utils.argument_checks import (
    check_ordered_bounds,
    check_positive_int,
    check_positive_ints,
)

HEAD_KEY = ("caps", "head")
FEASIBLE_KEY = ("caps", "feasible")
REWARD_VALUE_KEY = ("caps", "reward_value")
COST_VALUE_KEY = ("caps", "cost_value")


class MultiHeadActor(nn.Module):
    """``K`` tanh-Gaussian policies on one shared body: ``s -> (loc, scale)``, each ``[..., K, A]``.

    The body is a ReLU :class:`torchrl.modules.MLP` ``D -> hidden_sizes`` (its last layer
    activated, as the CAPS authors' ``NBHSquashedGaussianMLPActor``); every head is a linear map
    of the body's features to its pre-squash ``loc`` and ``log_scale`` (all heads in one
    ``nn.Linear``), ``log_scale`` clamped to ``log_std_bounds``. Head ``k``'s action is
    ``tanh(loc_k + scale_k * eps)``; :meth:`distribution` gives the
    :class:`torchrl.modules.TanhNormal` of all heads.

    Args:
        observation_dim: D.
        action_dim: A.
        num_heads: K >= 1.
        hidden_sizes: widths of the shared body.
        log_std_bounds: clamp of the log standard deviation ((-20, 2), OSRL's).

    Examples:
        >>> actor = MultiHeadActor(observation_dim=3, action_dim=2, num_heads=2, hidden_sizes=(8,))
        >>> dist = actor.distribution(torch.randn(4, 3))
        >>> dist.rsample().shape, dist.log_prob(dist.rsample()).shape
        (torch.Size([4, 2, 2]), torch.Size([4, 2]))
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        num_heads: int,
        hidden_sizes: Sequence[int] = (256, 256),
        log_std_bounds: tuple[float, float] = (-20.0, 2.0),
    ) -> None:
        super().__init__()
        check_positive_int("observation_dim", observation_dim)
        check_positive_int("action_dim", action_dim)
        check_positive_int("num_heads", num_heads)
        hidden_sizes = check_positive_ints("hidden_sizes", hidden_sizes)
        self.log_std_bounds = check_ordered_bounds("log_std_bounds", log_std_bounds)
        self.observation_dim, self.action_dim = observation_dim, action_dim
        self.num_heads = num_heads
        self.hidden_sizes = hidden_sizes
        self.body = MLP(
            in_features=observation_dim,
            out_features=hidden_sizes[-1],
            num_cells=list(hidden_sizes[:-1]),
            activation_class=nn.ReLU,
            activate_last_layer=True,
        )
        self.heads = nn.Linear(hidden_sizes[-1], num_heads * 2 * action_dim)
        register_io_widths(self, observation_dim, action_dim)

    def forward(self, observation: Tensor) -> tuple[Tensor, Tensor]:
        """Pre-squash ``(loc, scale)``, each ``[..., K, A]``."""
        check_input_width(observation, self.observation_dim, "observation", "multi-head actor")
        out = self.heads(self.body(observation))
        out = out.unflatten(-1, (self.num_heads, 2 * self.action_dim))
        loc, log_scale = out.split(self.action_dim, dim=-1)
        return loc, log_scale.clamp(*self.log_std_bounds).exp()

    def distribution(self, observation: Tensor) -> TanhNormal:
        """The heads' tanh-Gaussians (batch ``[..., K]``, event ``[A]``)."""
        loc, scale = self(observation)
        return TanhNormal(loc, scale)

    def check_compatible(self, observation_dim: int, action_dim: int) -> None:
        """Raises ``ValueError`` if an env's widths differ from the actor's."""
        check_io_widths(
            (self.observation_dim, self.action_dim), observation_dim, action_dim, "MultiHeadActor"
        )


def _check_threshold(value: float | Tensor) -> float:
    if isinstance(value, Tensor):
        if value.numel() != 1:
            raise ValueError(
                f"cost_threshold must be a scalar, got a tensor of shape {tuple(value.shape)}"
            )
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"cost_threshold must be a number, got {value!r}")
    if math.isnan(value) or value < 0:
        raise ValueError(f"cost_threshold must be >= 0 (inf allowed), got {value!r}")
    return float(value)


def switch_heads(
    reward_values: Tensor, cost_values: Tensor, cost_threshold: Tensor | float
) -> tuple[Tensor, Tensor]:
    """CAPS's rule on per-head values ``[..., K]``: ``(head [...] int64, feasible [...] bool)``.

    ``cost_threshold`` is a number or a tensor broadcastable to ``[...]``.

    Examples:
        >>> qr = torch.tensor([[1.0, 3.0, 2.0], [1.0, 3.0, 2.0]])
        >>> qc = torch.tensor([[0.5, 4.0, 1.0], [5.0, 4.0, 6.0]])
        >>> switch_heads(qr, qc, 2.0)     # row 0: heads 0, 2 feasible; row 1: none -> lowest Q_c
        (tensor([2, 1]), tensor([ True, False]))
    """
    threshold = torch.as_tensor(cost_threshold, dtype=cost_values.dtype, device=cost_values.device)
    under = cost_values.clamp_min(0) < threshold.unsqueeze(-1)
    feasible = under.any(-1)
    best_reward = reward_values.masked_fill(~under, -math.inf).argmax(-1)
    least_cost = cost_values.argmin(-1)
    return torch.where(feasible, best_reward, least_cost), feasible


class CAPSPolicy(TensorDictModuleBase):
    """Reads ``"observation"``; writes ``"action"``, ``("caps", "head")``, ``("caps", "feasible")``.

    Also writes ``("caps", "reward_value")`` and ``("caps", "cost_value")``, the chosen action's
    ``Q_r`` and ``Q_c``; the head index is int64 ``[..., 1]``, ``feasible`` bool ``[..., 1]``
    (whether any head was under the threshold). See the module docstring for the rule.

    Args:
        actor: the :class:`MultiHeadActor`.
        qvalue_network: the reward critic ensemble (pessimistic value: its minimum).
        cost_qvalue_network: the cost critic ensemble (pessimistic value: its maximum).
        cost_threshold: the per-step threshold ``kappa`` on the discounted cost value (>= 0;
            :func:`~torchrl_cpf.objectives.per_step_cost_threshold.per_step_cost_threshold`
            converts an episode cost limit, or use :meth:`set_cost_limit`).
        observation_key, action_key: tensordict keys.
        threshold_key: optional key of a per-row threshold ``[..., 1]`` that, when present in
            the input, replaces the buffer.

    Examples:
        >>> from tensordict import TensorDict
        >>> actor = MultiHeadActor(3, 2, num_heads=3, hidden_sizes=(8,))
        >>> q_r, q_c = QValueEnsemble(3, 2, 2, (8,)), QValueEnsemble(3, 2, 2, (8,))
        >>> policy = CAPSPolicy(actor, q_r, q_c, cost_threshold=0.0)
        >>> td = policy(TensorDict({"observation": torch.randn(6, 3)}, [6]))
        >>> bool(td["caps", "feasible"].any())     # kappa = 0: never feasible, lowest Q_c taken
        False
    """

    def __init__(
        self,
        actor: MultiHeadActor,
        qvalue_network: QValueEnsemble,
        cost_qvalue_network: QValueEnsemble,
        cost_threshold: float,
        *,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        threshold_key: NestedKey | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(actor, MultiHeadActor):
            raise TypeError(f"actor must be a MultiHeadActor, got {type(actor).__name__}")
        widths = (actor.observation_dim, actor.action_dim)
        for name, critic in (("qvalue_network", qvalue_network),
                             ("cost_qvalue_network", cost_qvalue_network)):
            if not isinstance(critic, QValueEnsemble):
                raise TypeError(f"{name} must be a QValueEnsemble, got {type(critic).__name__}")
            if (critic.observation_dim, critic.action_dim) != widths:
                raise ValueError(
                    f"{name} has observation/action widths ({critic.observation_dim}, "
                    f"{critic.action_dim}) but the actor has {widths}"
                )
        self.actor = actor
        self.qvalue_network = qvalue_network
        self.cost_qvalue_network = cost_qvalue_network
        self.register_buffer(
            "cost_threshold", torch.tensor(_check_threshold(cost_threshold), dtype=torch.float32)
        )
        self.observation_key, self.action_key = observation_key, action_key
        self.threshold_key = threshold_key
        self.in_keys = [observation_key] + ([threshold_key] if threshold_key is not None else [])
        self.out_keys = [action_key, HEAD_KEY, FEASIBLE_KEY, REWARD_VALUE_KEY, COST_VALUE_KEY]
        self.observation_dim, self.action_dim = widths
        self.num_heads = actor.num_heads

    def set_cost_threshold(self, cost_threshold: float) -> None:
        """Sets the per-step threshold ``kappa`` (>= 0) in place."""
        self.cost_threshold.fill_(_check_threshold(cost_threshold))

    def set_cost_limit(self, cost_limit: float, gamma: float, episode_length: int) -> None:
        """Sets ``kappa`` from an episode cost limit (per_step_cost_threshold)."""
        # (imported here: torchrl_cpf.objectives imports modules)
        from torchrl_cpf.objectives.per_step_cost_threshold import per_step_cost_threshold

        self.set_cost_threshold(per_step_cost_threshold(cost_limit, gamma, episode_length))

    def check_compatible(self, observation_dim: int, action_dim: int) -> None:
        """Raises ``ValueError`` if an env's widths differ from the policy's."""
        check_io_widths(
            (self.observation_dim, self.action_dim), observation_dim, action_dim, "CAPSPolicy"
        )

    def head_values(self, observation: Tensor, actions: Tensor) -> tuple[Tensor, Tensor]:
        """Pessimistic ``(Q_r, Q_c)`` ``[..., K]`` of the heads' actions ``[..., K, A]``."""
        obs = observation.unsqueeze(-2)
        reward_values = self.qvalue_network(obs, actions).amin(0).squeeze(-1)
        cost_values = self.cost_qvalue_network(obs, actions).amax(0).squeeze(-1)
        return reward_values, cost_values

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get(self.observation_key)
        loc, scale = self.actor(observation)
        if interaction_type() == InteractionType.RANDOM:
            actions = torch.tanh(loc + scale * torch.randn_like(loc))
        else:
            actions = torch.tanh(loc)
        reward_values, cost_values = self.head_values(observation, actions)
        threshold = self.cost_threshold
        if self.threshold_key is not None:
            row_threshold = tensordict.get(self.threshold_key, None)
            if row_threshold is not None:
                if row_threshold.shape[-1:] != (1,):
                    raise ValueError(
                        f"{self.threshold_key!r} must have a trailing width of 1, got shape "
                        f"{tuple(row_threshold.shape)}"
                    )
                threshold = row_threshold.squeeze(-1).to(cost_values.dtype)
        head, feasible = switch_heads(reward_values, cost_values, threshold)
        index = head.unsqueeze(-1)
        action = actions.gather(-2, index.unsqueeze(-1).expand(*index.shape, self.action_dim))
        tensordict.set(self.action_key, action.squeeze(-2))
        tensordict.set(HEAD_KEY, index)
        tensordict.set(FEASIBLE_KEY, feasible.unsqueeze(-1))
        tensordict.set(REWARD_VALUE_KEY, reward_values.gather(-1, index))
        tensordict.set(COST_VALUE_KEY, cost_values.gather(-1, index))
        return tensordict
