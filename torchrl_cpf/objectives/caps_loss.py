r"""CAPS (Constraint-Adaptive Policy Switching, Chemingui et al., AAAI 2025) as a LossModule.

CAPS learns, from one offline dataset, a reward critic ``Q_r``, a cost critic ``Q_c`` and ``K``
policy heads on a shared body (:class:`~torchrl_cpf.modules.caps_actor.MultiHeadActor`), head
``k`` trading reward against cost with its own weights ``(w_r^k, w_c^k)``; at deployment
:class:`~torchrl_cpf.modules.caps_actor.CAPSPolicy` switches between the heads per state
(``loss.make_policy(threshold)``). Pessimistic values throughout: ``Q_r = min_j Q_r^j``,
``Q_c = max_j Q_c^j`` over each ensemble.

**Head weights.** By default those of the CAPS authors' code: for ``K >= 2``, head
``k < K - 1`` maximises ``Q_r - lambda_k Q_c`` with ``lambda_k = 2k / (K - 1)`` (so ``[0, 2)``;
head 0 is the pure-reward head), and the last head minimises ``Q_c`` alone
(``w = (0, 1)``). ``K = 2``, the paper's default CAPS(SAC), is one reward head and one cost head.
``K = 1`` (not in CAPS) is a single reward head. ``reward_weights`` / ``cost_weights`` give any
other schedule (``w >= 0``, not both zero for a head).

**variant="sac"** (CAPS(SAC), the paper's runs; SAC+BC heads, TD3+BC normalisation):

* critics: ``y_r = s_r r + gamma (1 - term) mean_k [Q'_r(s', a'_k) - alpha log pi_k(a'_k|s')]``,
  ``y_c = s_c c + gamma (1 - term) mean_k Q'_c(s', a'_k)``, ``a'_k ~ pi_k(.|s')`` from the current
  heads, ``Q'`` the target ensembles (soft-updated by ``torchrl.objectives.SoftUpdate``);
  ``loss_qvalue`` / ``loss_cost_qvalue`` sum over the ensemble of the mean squared TD error.
  The CAPS code regresses ``Q`` on every head's backup and averages the K squared errors; that
  has the same gradient as regressing on the mean backup used here.
* actor: ``a_k ~ pi_k(.|s)`` (reparameterised), ``m_k = w_r^k Q_r(s, a_k) - w_c^k Q_c(s, a_k)``
  with frozen critics, and the sum over heads of
  ``mean(alpha log pi_k(a_k|s)) - (q_normalizer / mean|m_k|) mean(m_k)
  + bc_weight * mean((a_k - a)^2)`` (``mean|m_k|`` detached; ``q_normalizer = 2.5`` and
  ``bc_weight = 1`` are TD3+BC's and CAPS's).
* ``loss_alpha = -mean(log_alpha (log pi_k + target_entropy))`` over heads and batch (TorchRL's
  ``SACLoss`` form; one temperature shared by the heads, ``target_entropy = -A``, starting at
  ``init_temperature = 0.1`` as CAPS), absent with ``learnable_temperature=False``.

Departures from the CAPS code, on purpose: the cost target carries no entropy term (CAPS
backs up ``-c`` with the same ``- alpha log pi`` as the reward; here ``Q_c`` stays a pure
discounted cost so that it is comparable with the cost threshold); the temperature loss is on
``log_alpha`` (TorchRL) instead of ``alpha``.

**variant="iql"** (CAPS(IQL)): value nets ``V_r``, ``V_c`` (``value_network``,
``cost_value_network``) fitted by expectile regression (``IQLLoss.loss_value_diff``) to the target
critics at the dataset action, ``V_c`` on the lower side of ``Q_c`` (IQL on ``-c``, as CAPS);
``y_r = s_r r + gamma (1 - term) V_r(s')``, ``y_c = s_c c + gamma (1 - term) V_c(s')``; head
``k`` minimises ``mean(omega_k * -log N(a; tanh(loc_k), scale_k))`` with
``omega_k = w_r^k min(exp(beta A_r), M) + w_c^k min(exp(beta_c A_c), M)``,
``A_r = Q'_r(s, a) - V_r(s)``, ``A_c = V_c(s) - Q'_c(s, a)``, ``M = 100`` (CAPS's weighting;
the Gaussian around ``tanh(loc)`` is CAPS's/CORL's IQL policy, and keeps the likelihood of
dataset actions at the box edge finite); ``loss_actor`` averages the heads. Outputs
``loss_value`` and ``loss_cost_value`` besides the critic and actor losses.

Every ``loss_*`` term sends gradients only into its own network (or ``log_alpha``), so the
terms can be summed under one optimiser or given one optimiser each. No optimiser inside.

Keys (``set_keys``): ``observation``, ``action``, ``reward``, ``terminated``, ``cost``; reward,
terminated, cost and the next observation are read under ``"next"``.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.objectives import SoftUpdate
    >>> loss = CAPSLoss.make(observation_dim=3, action_dim=2, num_heads=3, hidden_sizes=(16, 16))
    >>> updater = SoftUpdate(loss, tau=0.005)
    >>> n = 8
    >>> data = TensorDict({
    ...     "observation": torch.randn(n, 3), "action": torch.rand(n, 2) * 2 - 1,
    ...     ("next", "observation"): torch.randn(n, 3), ("next", "reward"): torch.randn(n, 1),
    ...     ("next", "cost"): torch.ones(n, 1),
    ...     ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, [n])
    >>> out = loss(data)
    >>> loss.out_keys
    ['loss_actor', 'loss_qvalue', 'loss_cost_qvalue', 'loss_alpha']
    >>> sum(out[k] for k in loss.out_keys).backward()
    >>> updater.step()
    >>> loss.cost_weights.tolist()   # head 0: reward only, head 1: lambda = 1, head 2: cost only
    [0.0, 1.0, 1.0]
    >>> policy = loss.make_policy(cost_threshold=2.0)
    >>> policy(data.select("observation"))["caps", "head"].shape
    torch.Size([8, 1])
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.modules import MLP
from torchrl.objectives import IQLLoss, LossModule

from torchrl_cpf.modules.caps_actor import CAPSPolicy, MultiHeadActor
from torchrl_cpf.modules.io_widths import check_io_widths, register_io_widths
from torchrl_cpf.modules.q_value_ensemble import QValueEnsemble
from torchrl_cpf.objectives.transition_entries import read_transition_entries
from torchrl_cpf.utils.argument_checks import check_positive_int

VARIANTS = ("sac", "iql")


def caps_head_weights(num_heads: int) -> tuple[list[float], list[float]]:
    """The CAPS code's ``(reward_weights, cost_weights)`` for ``num_heads`` heads.

    Examples:
        >>> caps_head_weights(2)
        ([1.0, 0.0], [0.0, 1.0])
        >>> caps_head_weights(5)[1]
        [0.0, 0.5, 1.0, 1.5, 1.0]
        >>> caps_head_weights(1)
        ([1.0], [0.0])
    """
    check_positive_int("num_heads", num_heads)
    if num_heads == 1:
        return [1.0], [0.0]
    reward = [1.0] * (num_heads - 1) + [0.0]
    cost = [2.0 * k / (num_heads - 1) for k in range(num_heads - 1)] + [1.0]
    return reward, cost


def _check_number(name: str, value: Any, low: float, high: float = math.inf,
                  low_open: bool = False, high_open: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name} must be a number, got {value!r}")
    value = float(value)
    ok_low = value > low if low_open else value >= low
    ok_high = value < high if high_open else value <= high
    if math.isnan(value) or not (ok_low and ok_high):
        lo = "(" if low_open else "["
        hi = ")" if high_open else "]"
        raise ValueError(f"{name} must be in {lo}{low}, {high}{hi}, got {value!r}")
    return value


def _check_head_weights(
    num_heads: int, reward_weights: Sequence[float] | None, cost_weights: Sequence[float] | None
) -> tuple[Tensor, Tensor]:
    default_r, default_c = caps_head_weights(num_heads)
    reward = list(default_r if reward_weights is None else reward_weights)
    cost = list(default_c if cost_weights is None else cost_weights)
    for name, weights in (("reward_weights", reward), ("cost_weights", cost)):
        if len(weights) != num_heads:
            raise ValueError(
                f"{name} must have one entry per head ({num_heads}), got {len(weights)}: {weights}"
            )
        for w in weights:
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not 0 <= w < math.inf:
                raise ValueError(f"{name} must be finite numbers >= 0, got {weights}")
    for k, (w_r, w_c) in enumerate(zip(reward, cost)):
        if w_r == 0 and w_c == 0:
            raise ValueError(f"head {k} has reward and cost weights both 0")
    return torch.tensor(reward, dtype=torch.float32), torch.tensor(cost, dtype=torch.float32)


class CAPSLoss(LossModule):
    """CAPS(SAC) (default) or CAPS(IQL): critics, value nets (IQL) and the K heads' losses.

    See the module docstring for the exact objectives.

    Args:
        actor_network: the :class:`~torchrl_cpf.modules.caps_actor.MultiHeadActor`.
        qvalue_network: the reward critic ensemble.
        cost_qvalue_network: the cost critic ensemble (a different network).
        variant: ``"sac"`` or ``"iql"``.
        value_network, cost_value_network: ``s -> [..., 1]`` modules (IQL only).
        reward_weights, cost_weights: per-head ``(w_r^k)``, ``(w_c^k)``; ``None``: CAPS's.
        gamma: discount in (0, 1].
        reward_scale, cost_scale: multipliers of the reward and cost signals (CAPS(SAC) uses a
            reward scale of 0.1; a cost scale other than 1 rescales the cost threshold too).
        bc_weight: weight of the behaviour-cloning MSE (SAC).
        q_normalizer: TD3+BC's alpha, the actor's value term is scaled to this size (SAC).
        init_temperature: starting ``alpha`` (SAC).
        learnable_temperature: fit ``alpha`` with ``loss_alpha`` (SAC).
        target_entropy: the entropy target; ``None``: ``-action_dim``.
        expectile, cost_expectile: IQL's expectile tau for ``V_r`` and (on ``-Q_c``) ``V_c``.
        beta, cost_beta: inverse temperatures of the advantage weights (IQL).
        max_exp_advantage: the clamp ``M`` of the exponentiated advantages (IQL).

    Examples:
        >>> loss = CAPSLoss.make(4, 2, num_heads=2, hidden_sizes=(8,), variant="iql")
        >>> loss.out_keys
        ['loss_actor', 'loss_qvalue', 'loss_cost_qvalue', 'loss_value', 'loss_cost_value']
        >>> loss.set_keys(cost="unsafe")
        >>> loss.in_keys[-1]
        ('next', 'unsafe')
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads (set them with ``set_keys``).

        Attributes:
            observation: the observation, also read as ``("next", observation)``.
            action: the dataset action.
            reward: read as ``("next", reward)``.
            terminated: read as ``("next", terminated)``; truncation still bootstraps.
            cost: read as ``("next", cost)``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"
        cost: NestedKey = "cost"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    actor_network: MultiHeadActor
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    qvalue_network: QValueEnsemble
    qvalue_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams
    cost_qvalue_network: QValueEnsemble
    cost_qvalue_network_params: TensorDictParams
    target_cost_qvalue_network_params: TensorDictParams
    value_network: nn.Module
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams
    cost_value_network: nn.Module
    cost_value_network_params: TensorDictParams
    target_cost_value_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: MultiHeadActor,
        qvalue_network: QValueEnsemble,
        cost_qvalue_network: QValueEnsemble,
        *,
        variant: str = "sac",
        value_network: nn.Module | None = None,
        cost_value_network: nn.Module | None = None,
        reward_weights: Sequence[float] | None = None,
        cost_weights: Sequence[float] | None = None,
        gamma: float = 0.99,
        reward_scale: float = 1.0,
        cost_scale: float = 1.0,
        bc_weight: float = 1.0,
        q_normalizer: float = 2.5,
        init_temperature: float = 0.1,
        learnable_temperature: bool = True,
        target_entropy: float | None = None,
        expectile: float = 0.9,
        cost_expectile: float = 0.9,
        beta: float = 3.0,
        cost_beta: float = 3.0,
        max_exp_advantage: float = 100.0,
    ) -> None:
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        if not isinstance(actor_network, MultiHeadActor):
            raise TypeError(
                f"actor_network must be a MultiHeadActor, got {type(actor_network).__name__}"
            )
        widths = (actor_network.observation_dim, actor_network.action_dim)
        for name, critic in (("qvalue_network", qvalue_network),
                             ("cost_qvalue_network", cost_qvalue_network)):
            if not isinstance(critic, QValueEnsemble):
                raise TypeError(f"{name} must be a QValueEnsemble, got {type(critic).__name__}")
            if (critic.observation_dim, critic.action_dim) != widths:
                raise ValueError(
                    f"{name} has observation/action widths ({critic.observation_dim}, "
                    f"{critic.action_dim}) but the actor has {widths}"
                )
        if cost_qvalue_network is qvalue_network:
            raise ValueError("cost_qvalue_network must be a different network from qvalue_network")
        if variant == "iql":
            for name, net in (("value_network", value_network),
                              ("cost_value_network", cost_value_network)):
                if not isinstance(net, nn.Module):
                    raise TypeError(
                        f"variant='iql' needs {name} (an nn.Module s -> [..., 1]; CAPSLoss.make "
                        f"builds one), got {type(net).__name__}"
                    )
            if value_network is cost_value_network:
                raise ValueError(
                    "cost_value_network must be a different network from value_network"
                )
        elif value_network is not None or cost_value_network is not None:
            raise ValueError("value networks are only used by variant='iql', got variant='sac'")
        if not isinstance(learnable_temperature, bool):
            raise TypeError(f"learnable_temperature must be a bool, got {learnable_temperature!r}")
        self.variant = variant
        self.observation_dim, self.action_dim = widths
        self.num_heads = actor_network.num_heads
        self.gamma = _check_number("gamma", gamma, 0.0, 1.0, low_open=True, high_open=False)
        self.reward_scale = _check_number("reward_scale", reward_scale, 0.0, low_open=True)
        self.cost_scale = _check_number("cost_scale", cost_scale, 0.0, low_open=True)
        self.bc_weight = _check_number("bc_weight", bc_weight, 0.0)
        self.q_normalizer = _check_number("q_normalizer", q_normalizer, 0.0)
        init_temperature = _check_number("init_temperature", init_temperature, 0.0, low_open=True)
        self.learnable_temperature = learnable_temperature
        if target_entropy is None:
            target_entropy = -float(self.action_dim)
        self.target_entropy = _check_number("target_entropy", target_entropy, -math.inf)
        self.expectile = _check_number("expectile", expectile, 0.0, 1.0, low_open=True)
        self.cost_expectile = _check_number("cost_expectile", cost_expectile, 0.0, 1.0,
                                            low_open=True)
        self.beta = _check_number("beta", beta, 0.0)
        self.cost_beta = _check_number("cost_beta", cost_beta, 0.0)
        self.max_exp_advantage = _check_number("max_exp_advantage", max_exp_advantage, 0.0,
                                               low_open=True)
        reward_w, cost_w = _check_head_weights(self.num_heads, reward_weights, cost_weights)
        self.register_buffer("reward_weights", reward_w)
        self.register_buffer("cost_weights", cost_w)
        log_alpha = torch.tensor(math.log(init_temperature))
        if learnable_temperature and variant == "sac":
            self.log_alpha = nn.Parameter(log_alpha)
        else:
            self.register_buffer("log_alpha", log_alpha)
        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(qvalue_network, "qvalue_network", create_target_params=True)
        self.convert_to_functional(
            cost_qvalue_network, "cost_qvalue_network", create_target_params=True
        )
        if variant == "iql":
            self.convert_to_functional(value_network, "value_network")
            self.convert_to_functional(cost_value_network, "cost_value_network")
        register_io_widths(self, *widths)
        self._in_keys = None

    @classmethod
    def make(
        cls,
        observation_dim: int,
        action_dim: int,
        *,
        num_heads: int = 2,
        hidden_sizes: Sequence[int] = (256, 256),
        num_qvalue_nets: int = 2,
        variant: str = "sac",
        **loss_kwargs: Any,
    ) -> CAPSLoss:
        """Builds the actor, the two critic ensembles (and the IQL value MLPs) and the loss."""
        actor = MultiHeadActor(observation_dim, action_dim, num_heads, hidden_sizes)
        critics = [
            QValueEnsemble(observation_dim, action_dim, num_qvalue_nets, hidden_sizes)
            for _ in range(2)
        ]
        if variant == "iql":
            loss_kwargs.update(
                {
                    name: MLP(in_features=observation_dim, out_features=1,
                              num_cells=list(hidden_sizes), activation_class=nn.ReLU)
                    for name in ("value_network", "cost_value_network")
                }
            )
        return cls(actor, critics[0], critics[1], variant=variant, **loss_kwargs)

    # ------------------------------------------------------------------ modules
    @property
    def actor(self) -> MultiHeadActor:
        """The multi-head actor (its parameters are the loss's ``actor_network_params``)."""
        return self.actor_network

    def make_policy(self, cost_threshold: float, **kwargs: Any) -> CAPSPolicy:
        """The deployed switching policy on this loss's (live) actor and critics."""
        return CAPSPolicy(self.actor_network, self.qvalue_network, self.cost_qvalue_network,
                          cost_threshold, **kwargs)

    def check_compatible(self, observation_dim: int, action_dim: int) -> None:
        """Raises ``ValueError`` if an env's widths differ from the networks'."""
        check_io_widths((self.observation_dim, self.action_dim), observation_dim, action_dim,
                        "CAPSLoss")

    # ------------------------------------------------------------------ keys
    def _set_in_keys(self) -> None:
        keys = self.tensor_keys
        self._in_keys = [
            keys.observation,
            keys.action,
            ("next", keys.observation),
            ("next", keys.reward),
            ("next", keys.terminated),
            ("next", keys.cost),
        ]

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
        keys = ["loss_actor", "loss_qvalue", "loss_cost_qvalue"]
        if self.variant == "iql":
            keys += ["loss_value", "loss_cost_value"]
        elif self.learnable_temperature:
            keys.append("loss_alpha")
        return keys

    @out_keys.setter
    def out_keys(self, values: list[str]) -> None:
        raise AttributeError("the out_keys of this loss follow from its configuration")

    def _forward_value_estimator_keys(self, **kwargs: Any) -> None:
        self._set_in_keys()

    def _read_batch(self, tensordict: TensorDictBase) -> dict[str, Tensor]:
        keys = self.tensor_keys
        entries = {
            "observation": (keys.observation, self.observation_dim),
            "action": (keys.action, self.action_dim),
            "next_observation": (("next", keys.observation), self.observation_dim),
            "reward": (("next", keys.reward), 1),
            "terminated": (("next", keys.terminated), 1),
            "cost": (("next", keys.cost), 1),
        }
        out = read_transition_entries(tensordict, entries, type(self).__name__)
        dtype = out["observation"].dtype
        out["not_terminated"] = 1.0 - out.pop("terminated").to(dtype)
        out["reward"] = out["reward"].to(dtype) * self.reward_scale
        out["cost"] = out["cost"].to(dtype) * self.cost_scale
        return out

    # ------------------------------------------------------------------ pieces
    def _values(self, name: str, observation: Tensor, action: Tensor, params: str) -> Tensor:
        """Pessimistic values (min for reward, max for cost) under ``"target"`` or
        ``"detached"`` parameters, ``[*batch]``."""
        network = getattr(self, name)
        if params == "target":
            weights = getattr(self, f"target_{name}_params")
        else:  # the online parameters, detached: gradients reach the action only
            weights = getattr(self, f"{name}_params").detach()
        with weights.to_module(network):
            q = network(observation, action)
        return (q.amax(0) if name == "cost_qvalue_network" else q.amin(0)).squeeze(-1)

    @staticmethod
    def _ensemble_td_loss(q: Tensor, target: Tensor) -> Tensor:
        """Sum over the ensemble of the mean squared TD error."""
        return (q - target).square().mean(dim=(1, 2)).sum()

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = self._read_batch(tensordict)
        out = self._sac(batch) if self.variant == "sac" else self._iql(batch)
        return TensorDict(out, batch_size=[])

    def _critic_losses(self, batch: dict[str, Tensor], target_r: Tensor, target_c: Tensor
                       ) -> dict[str, Tensor]:
        obs, act = batch["observation"], batch["action"]
        q = self.qvalue_network(obs, act)
        qc = self.cost_qvalue_network(obs, act)
        return {
            "loss_qvalue": self._ensemble_td_loss(q, target_r),
            "loss_cost_qvalue": self._ensemble_td_loss(qc, target_c),
            "q_value": q.detach().mean(),
            "cost_q_value": qc.detach().mean(),
            "target_value": target_r.mean(),
            "cost_target_value": target_c.mean(),
        }

    def _sac(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        obs, act, next_obs = batch["observation"], batch["action"], batch["next_observation"]
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            next_dist = self.actor_network.distribution(next_obs)
            next_actions = next_dist.sample()  # [N, K, A]
            next_log_prob = next_dist.log_prob(next_actions)  # [N, K]
            s2 = next_obs.unsqueeze(-2)
            q_next = self._values("qvalue_network", s2, next_actions, "target")
            qc_next = self._values("cost_qvalue_network", s2, next_actions, "target")
            v_next = (q_next - alpha * next_log_prob).mean(-1, keepdim=True)
            vc_next = qc_next.mean(-1, keepdim=True)
            not_term = batch["not_terminated"]
            target_r = batch["reward"] + self.gamma * not_term * v_next
            target_c = batch["cost"] + self.gamma * not_term * vc_next
        out = self._critic_losses(batch, target_r, target_c)
        dist = self.actor_network.distribution(obs)
        actions = dist.rsample()  # [N, K, A]
        log_prob = dist.log_prob(actions)  # [N, K]
        s = obs.unsqueeze(-2)
        q_pi = self._values("qvalue_network", s, actions, "detached")
        qc_pi = self._values("cost_qvalue_network", s, actions, "detached")
        mixed = self.reward_weights * q_pi - self.cost_weights * qc_pi  # [N, K]
        scale = self.q_normalizer / mixed.detach().abs().mean(0).clamp_min(1e-8)
        bc = (actions - act.unsqueeze(-2)).square().mean(dim=(0, 2))  # [K]
        head_losses = (alpha * log_prob).mean(0) - scale * mixed.mean(0) + self.bc_weight * bc
        out.update(
            loss_actor=head_losses.sum(),
            head_losses=head_losses.detach(),
            head_bc_mse=bc.detach(),
            actor_q_value=q_pi.detach().mean(),
            actor_cost_value=qc_pi.detach().mean(),
            entropy=-log_prob.detach().mean(),
            alpha=alpha,
        )
        if self.learnable_temperature:
            out["loss_alpha"] = -(
                self.log_alpha * (log_prob.detach() + self.target_entropy)
            ).mean()
        return out

    def _iql(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        obs, act, next_obs = batch["observation"], batch["action"], batch["next_observation"]
        with torch.no_grad():
            q_data = self._values("qvalue_network", obs, act, "target").unsqueeze(-1)
            qc_data = self._values("cost_qvalue_network", obs, act, "target").unsqueeze(-1)
            not_term = batch["not_terminated"]
            target_r = batch["reward"] + self.gamma * not_term * self.value_network(next_obs)
            target_c = batch["cost"] + self.gamma * not_term * self.cost_value_network(next_obs)
        out = self._critic_losses(batch, target_r, target_c)
        v = self.value_network(obs)
        vc = self.cost_value_network(obs)
        advantage = q_data - v
        cost_advantage = vc - qc_data  # IQL on -c: a lower Q_c is an advantage
        out["loss_value"] = IQLLoss.loss_value_diff(advantage, self.expectile).mean()
        out["loss_cost_value"] = IQLLoss.loss_value_diff(cost_advantage, self.cost_expectile).mean()
        m = self.max_exp_advantage
        exp_r = torch.exp(self.beta * advantage.detach()).clamp(max=m)
        exp_c = torch.exp(self.cost_beta * cost_advantage.detach()).clamp(max=m)
        weights = self.reward_weights * exp_r + self.cost_weights * exp_c  # [N, K]
        loc, scale = self.actor_network(obs)
        nll = -torch.distributions.Normal(loc.tanh(), scale).log_prob(act.unsqueeze(-2)).sum(-1)
        head_losses = (weights * nll).mean(0)
        out.update(
            loss_actor=head_losses.mean(),
            head_losses=head_losses.detach(),
            value=v.detach().mean(),
            cost_value=vc.detach().mean(),
            advantage=advantage.detach().mean(),
            cost_advantage=cost_advantage.detach().mean(),
        )
        return out
