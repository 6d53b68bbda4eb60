"""What BCQLoss and BEARLoss share: VAE behaviour model, critic ensembles, PID Lagrangian."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

from torchrl_cpf.modules.conditional_vae import ConditionalVAE
from torchrl_cpf.modules.io_widths import check_io_widths, register_io_widths
from torchrl_cpf.modules.q_value_ensemble import (
    QValueEnsemble,
    check_cost_ensemble,
    reduce_ensemble,
)
from torchrl_cpf.objectives.per_step_cost_threshold import per_step_cost_threshold
from torchrl_cpf.objectives.pid_lagrangian import PIDLagrangian
from torchrl_cpf.objectives.transition_entries import read_transition_entries
from torchrl_cpf.utils.argument_checks import check_positive_finite, check_positive_int


class BehaviourRegularisedLoss(LossModule):
    """Base of :class:`BCQLoss` and :class:`BEARLoss` (not used on its own).

    It holds the parts both algorithms share, in TorchRL's functional style
    (``convert_to_functional``; target copies updated by ``torchrl.objectives.SoftUpdate``
    outside the loss):

    * ``loss_vae``: the VAE behaviour model's ``MSE(recon, a) + beta * KL`` (KL averaged over
      latent dimensions, as OSRL and BCQ do).
    * ``loss_qvalue``: sum over the ensemble of the mean squared TD error against the
      lambda-mixed clipped double-Q target ``r + gamma (1 - terminated) max_j [lmbda min(q1,
      q2) + (1 - lmbda) max(q1, q2)](s', a'_j)``, where ``q1``/``q2`` are the minima over the
      first/second half of the target ensemble and ``a'_j`` are ``num_target_samples`` next
      actions of the algorithm's target policy. The reward ``r`` is the dataset's times
      ``reward_scale`` (1; OSRL trains BCQL and BEARL on rewards scaled by 0.1).
    * with ``lagrangian=True``: ``loss_cost_qvalue`` (the same target with the cost, using the
      same next actions, with the ensemble reduced as ``cost_ensemble`` says: ``"min"``,
      OSRL's, the same clipping as the reward's; ``"max"``, its mirror image ``max_j [lmbda
      max(q1, q2) + (1 - lmbda) min(q1, q2)]`` with ``q1``/``q2`` the halves' maxima, the
      pessimistic side for a cost the policy minimises; ``"mean"``, ``max_j mean_k Qc_k``), and
      the actor penalty ``lambda * (Qc - threshold)`` with ``Qc`` the ensemble's ``min_k`` /
      ``max_k`` / ``mean_k`` at the actor's action and ``lambda`` from a
      :class:`~torchrl_cpf.objectives.pid_lagrangian.PIDLagrangian`; the forward
      outputs ``"cost_value_estimate"`` and the training loop advances the controller with
      :meth:`update_lagrangian` (forward has no side effects).

    Every ``loss_*`` term sends gradients only into its own network, so the terms can be summed
    and minimised with one optimiser, or with one optimiser each.

    Keys (``set_keys``): ``observation``, ``action``, ``reward``, ``terminated``, ``cost``; the
    reward, terminated and cost flags and the next observation are read under ``"next"``.

    Examples:
        >>> from torchrl_cpf.objectives.bcq_loss import BCQLoss
        >>> from torchrl_cpf.objectives.bear_loss import BEARLoss
        >>> issubclass(BCQLoss, BehaviourRegularisedLoss), issubclass(BEARLoss, BehaviourRegularisedLoss)
        (True, True)
        >>> loss = BEARLoss.make(3, 2, hidden_sizes=(8,), vae_hidden_size=8)
        >>> loss.set_keys(cost="unsafe")
        >>> loss.in_keys[:2], loss.lagrangian
        (['observation', 'action'], False)
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads (set them with ``set_keys``).

        Attributes:
            observation: the observation, also read as ``("next", observation)``.
            action: the dataset action.
            reward: read as ``("next", reward)``.
            terminated: read as ``("next", terminated)``; the target bootstraps unless it is
                set (truncation does not stop bootstrapping).
            cost: read as ``("next", cost)``; only with ``lagrangian=True``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"
        cost: NestedKey = "cost"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    vae_network: ConditionalVAE
    vae_network_params: TensorDictParams
    target_vae_network_params: TensorDictParams
    qvalue_network: QValueEnsemble
    qvalue_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams
    cost_qvalue_network: QValueEnsemble
    cost_qvalue_network_params: TensorDictParams
    target_cost_qvalue_network_params: TensorDictParams

    def _init_shared(
        self,
        *,
        vae: ConditionalVAE,
        qvalue_network: QValueEnsemble,
        cost_qvalue_network: QValueEnsemble | None,
        lagrangian: bool,
        pid_lagrangian: PIDLagrangian | None,
        cost_limit: float | None,
        episode_length: int,
        pid_gains: tuple[float, float, float],
        gamma: float,
        lmbda: float,
        beta: float,
        num_target_samples: int,
        target_chunk_rows: int = 2048,
        reward_scale: float = 1.0,
        cost_ensemble: str = "min",
    ) -> None:
        if not isinstance(lagrangian, bool):
            raise TypeError(f"lagrangian must be a bool, got {lagrangian!r}")
        check_cost_ensemble(cost_ensemble)
        if not isinstance(vae, ConditionalVAE):
            raise TypeError(f"the vae must be a ConditionalVAE, got {type(vae).__name__}")
        if not isinstance(qvalue_network, QValueEnsemble):
            raise TypeError(
                f"qvalue_network must be a QValueEnsemble, got {type(qvalue_network).__name__}"
            )
        if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not 0 < gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {gamma!r}")
        if isinstance(lmbda, bool) or not isinstance(lmbda, (int, float)) or not 0 <= lmbda <= 1:
            raise ValueError(f"lmbda must be in [0, 1], got {lmbda!r}")
        if isinstance(beta, bool) or not isinstance(beta, (int, float)) or not beta >= 0:
            raise ValueError(f"beta must be >= 0, got {beta!r}")
        check_positive_finite("reward_scale", reward_scale)
        check_positive_int("num_target_samples", num_target_samples)
        self.observation_dim, self.action_dim = vae.observation_dim, vae.action_dim
        critics = {"qvalue_network": qvalue_network}
        if lagrangian:
            if cost_qvalue_network is None:
                raise ValueError("lagrangian=True needs a cost_qvalue_network")
            if not isinstance(cost_qvalue_network, QValueEnsemble):
                raise TypeError(
                    "cost_qvalue_network must be a QValueEnsemble, got "
                    f"{type(cost_qvalue_network).__name__}"
                )
            if cost_qvalue_network is qvalue_network:
                raise ValueError(
                    "cost_qvalue_network must be a different network from qvalue_network"
                )
            critics["cost_qvalue_network"] = cost_qvalue_network
        elif cost_qvalue_network is not None or pid_lagrangian is not None:
            raise ValueError(
                "a cost_qvalue_network / pid_lagrangian was given but lagrangian=False; "
                "pass lagrangian=True for BCQL/BEARL"
            )
        for name, critic in critics.items():
            if critic.num_nets % 2:
                raise ValueError(
                    f"{name} has num_nets={critic.num_nets}; the lambda-mixed target splits the "
                    "ensemble into two halves, so num_nets must be even"
                )
            if (critic.observation_dim, critic.action_dim) != (
                self.observation_dim,
                self.action_dim,
            ):
                raise ValueError(
                    f"{name} has observation/action widths ({critic.observation_dim}, "
                    f"{critic.action_dim}) but the vae has ({self.observation_dim}, "
                    f"{self.action_dim})"
                )
        self.lagrangian = lagrangian
        self.gamma = float(gamma)
        self.lmbda = float(lmbda)
        self.beta = float(beta)
        self.reward_scale = float(reward_scale)
        self.cost_ensemble = cost_ensemble
        check_positive_int("target_chunk_rows", target_chunk_rows)
        self.num_target_samples = num_target_samples
        self.target_chunk_rows = target_chunk_rows
        self.convert_to_functional(vae, "vae_network")
        self.convert_to_functional(qvalue_network, "qvalue_network", create_target_params=True)
        if lagrangian:
            self.convert_to_functional(
                cost_qvalue_network, "cost_qvalue_network", create_target_params=True
            )
            if pid_lagrangian is None:
                pid_lagrangian = self._default_pid_lagrangian(
                    10.0 if cost_limit is None else cost_limit, self.gamma, episode_length,
                    pid_gains,
                )
            elif cost_limit is not None:
                raise ValueError(
                    f"give either cost_limit ({cost_limit!r}) or a pid_lagrangian (whose "
                    "threshold already encodes the limit), not both"
                )
            if not isinstance(pid_lagrangian, PIDLagrangian):
                raise TypeError(
                    f"pid_lagrangian must be a PIDLagrangian, got {type(pid_lagrangian).__name__}"
                )
            self.pid_lagrangian = pid_lagrangian
        else:
            self.pid_lagrangian = None
        register_io_widths(self, self.observation_dim, self.action_dim)
        self._in_keys = None

    # ------------------------------------------------------------------ default networks
    @staticmethod
    def _default_vae(
        observation_dim: int,
        action_dim: int,
        hidden_size: int,
        matmul_dtype: torch.dtype | None,
    ) -> ConditionalVAE:
        """The behaviour VAE that ``make`` builds (OSRL's defaults but the width)."""
        return ConditionalVAE(
            observation_dim, action_dim, hidden_size=hidden_size, matmul_dtype=matmul_dtype
        )

    @staticmethod
    def _default_critic(
        observation_dim: int,
        action_dim: int,
        num_nets: int,
        hidden_sizes: Sequence[int],
        matmul_dtype: torch.dtype | None,
    ) -> QValueEnsemble:
        """A (reward or cost) critic ensemble as ``make`` builds it."""
        return QValueEnsemble(
            observation_dim, action_dim, num_nets, hidden_sizes, matmul_dtype=matmul_dtype
        )

    @staticmethod
    def _default_pid_lagrangian(
        cost_limit: float, gamma: float, episode_length: int, pid_gains: Sequence[float]
    ) -> PIDLagrangian:
        """The PID Lagrangian for a per-episode ``cost_limit`` (per-step threshold)."""
        return PIDLagrangian(per_step_cost_threshold(cost_limit, gamma, episode_length), pid_gains)

    # ------------------------------------------------------------------ keys
    def _set_in_keys(self) -> None:
        keys = self.tensor_keys
        in_keys = [
            keys.observation,
            keys.action,
            ("next", keys.observation),
            ("next", keys.reward),
            ("next", keys.terminated),
        ]
        if self.lagrangian:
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
        keys = ["loss_actor", "loss_qvalue", "loss_vae"]
        keys += self._extra_loss_keys()
        if self.lagrangian:
            keys.append("loss_cost_qvalue")
        return keys

    @out_keys.setter
    def out_keys(self, values: list[str]) -> None:
        raise AttributeError("the out_keys of this loss follow from its configuration")

    def _extra_loss_keys(self) -> list[str]:
        return []

    def _forward_value_estimator_keys(self, **kwargs: Any) -> None:
        self._set_in_keys()

    # ------------------------------------------------------------------ checks
    def check_compatible(self, observation_dim: int, action_dim: int) -> None:
        """Raises ``ValueError`` if an env's widths differ from the networks'."""
        check_io_widths(
            (self.observation_dim, self.action_dim),
            observation_dim,
            action_dim,
            type(self).__name__,
        )

    def _read_batch(self, tensordict: TensorDictBase) -> dict[str, Tensor]:
        keys = self.tensor_keys
        entries = {
            "observation": (keys.observation, self.observation_dim),
            "action": (keys.action, self.action_dim),
            "next_observation": (("next", keys.observation), self.observation_dim),
            "reward": (("next", keys.reward), 1),
            "terminated": (("next", keys.terminated), 1),
        }
        if self.lagrangian:
            entries["cost"] = (("next", keys.cost), 1)
        out = read_transition_entries(tensordict, entries, type(self).__name__)
        out["not_terminated"] = 1.0 - out.pop("terminated").to(out["observation"].dtype)
        if self.reward_scale != 1.0:
            out["reward"] = out["reward"] * self.reward_scale
        return out

    # ------------------------------------------------------------------ pieces
    def _vae_loss(self, observation: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        recon, mean, std = self.vae_network(observation, action)
        recon_loss = (recon - action).square().mean()
        kl = -0.5 * (1.0 + 2.0 * std.log() - mean.square() - std.square()).mean()
        return recon_loss + self.beta * kl, recon_loss.detach(), kl.detach()

    def _mixed_target_value(self, q_next: Tensor, reduction: str = "min") -> Tensor:
        """``[K, N, n, 1]`` target-critic values -> ``[N, 1]`` soft clipped max over n.

        ``"max"`` mirrors the clipping (halves' maxima, ``lmbda`` on the larger): the upper side
        of the ensemble, for a cost the policy minimises; ``"mean"`` averages the ensemble."""
        if reduction == "mean":
            return q_next.mean(0).amax(dim=-2)
        half = q_next.shape[0] // 2
        if reduction == "max":
            q1, q2 = q_next[:half].amax(0), q_next[half:].amax(0)
            clipped, other = torch.maximum(q1, q2), torch.minimum(q1, q2)
        else:
            q1, q2 = q_next[:half].amin(0), q_next[half:].amin(0)
            clipped, other = torch.minimum(q1, q2), torch.maximum(q1, q2)
        mixed = self.lmbda * clipped + (1.0 - self.lmbda) * other
        return mixed.amax(dim=-2)

    def _td_target(
        self,
        name: str,
        next_observation: Tensor,
        next_actions: Tensor,
        signal: Tensor,
        not_terminated: Tensor,
    ) -> Tensor:
        network = getattr(self, name)
        with getattr(self, f"target_{name}_params").to_module(network):
            q_next = network(
                next_observation.unsqueeze(-2), next_actions, full_precision_output=False
            )
        reduction = self._ensemble_reduction(name)
        return signal + self.gamma * not_terminated * self._mixed_target_value(q_next, reduction)

    def _ensemble_reduction(self, name: str) -> str:
        """``cost_ensemble`` for the cost critic, ``"min"`` (clipped double Q) for the reward's."""
        return self.cost_ensemble if name == "cost_qvalue_network" else "min"

    @staticmethod
    def _ensemble_td_loss(q: Tensor, target: Tensor) -> Tensor:
        """Sum over the ensemble of the mean squared error (OSRL's critic loss)."""
        return (q - target).square().mean(dim=(1, 2)).sum()

    def _frozen_values(self, name: str, observation: Tensor, action: Tensor) -> Tensor:
        """``min_k Q_k(s, a)`` with the critic's parameters detached (gradient to ``a`` only);
        the cost critic's reduction is ``cost_ensemble``'s."""
        network = getattr(self, name)
        with self._detached_params(name).to_module(network):
            values = network(observation, action)
        return reduce_ensemble(values, self._ensemble_reduction(name))

    def _detached_params(self, name: str) -> TensorDictBase:
        """Detached views of a network's parameters, cached (``_apply`` clears the cache)."""
        cache = self.__dict__.setdefault("_cache", {})
        key = f"detached_{name}_params"
        if key not in cache:
            cache[key] = getattr(self, f"{name}_params").data
        return cache[key]

    def _cost_penalty(
        self, observation: Tensor, action: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The actor's ``mean(lambda * (Qc - threshold))``, the Qc estimate and lambda."""
        qc = self._frozen_values("cost_qvalue_network", observation, action)
        estimate = qc.detach().mean()
        multiplier = self.pid_lagrangian.propose(estimate)
        penalty = (multiplier * (qc - self.pid_lagrangian.threshold)).mean()
        return penalty, estimate, multiplier

    def _finish_actor_losses(
        self, out: dict[str, Tensor], loss_actor: Tensor, observation: Tensor, action: Tensor
    ) -> dict[str, Tensor]:
        """Adds the cost penalty (``lagrangian=True``) and stores ``out["loss_actor"]``."""
        if self.lagrangian:
            penalty, estimate, multiplier = self._cost_penalty(observation, action)
            loss_actor = loss_actor + penalty
            out.update(
                cost_penalty=penalty.detach(),
                cost_value_estimate=estimate,
                lagrange_multiplier=multiplier,
            )
        out["loss_actor"] = loss_actor
        return out

    # ------------------------------------------------------------------ training-loop API
    @torch.no_grad()
    def update_lagrangian(self, cost_estimate: Tensor | float) -> Tensor:
        """Advances the PID Lagrangian with the forward's ``"cost_value_estimate"``.

        Call it once per gradient step, after the forward; the multiplier the forward used is
        exactly the one this sets (OSRL's timing).
        """
        if self.pid_lagrangian is None:
            raise RuntimeError(f"{type(self).__name__} was built with lagrangian=False")
        return self.pid_lagrangian.step(cost_estimate)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = self._read_batch(tensordict)
        out = self._compute(batch)
        return TensorDict(out, batch_size=[])

    def _compute(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        obs, act = batch["observation"], batch["action"]
        loss_vae, recon, kl = self._vae_loss(obs, act)
        with torch.no_grad():
            target, cost_target = self._td_targets(batch)
        q = self.qvalue_network(obs, act)
        out = {
            "loss_vae": loss_vae,
            "loss_qvalue": self._ensemble_td_loss(q, target),
            "vae_reconstruction": recon,
            "vae_kl": kl,
            "q_value": q.detach().mean(),
            "target_value": target.mean(),
        }
        if self.lagrangian:
            qc = self.cost_qvalue_network(obs, act)
            out["loss_cost_qvalue"] = self._ensemble_td_loss(qc, cost_target)
            out["cost_target_value"] = cost_target.mean()
        out.update(self._actor_losses(obs))
        return out

    def _td_targets(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor | None]:
        """Reward (and cost) TD targets ``[N, 1]``, computed in chunks of next states.

        Chunks of about ``target_chunk_rows`` (state, sample) rows run the whole pipeline
        (next actions, target critics, mixing) while its activations are still in cache.
        """
        next_obs, not_term = batch["next_observation"], batch["not_terminated"]
        step = max(1, self.target_chunk_rows // self.num_target_samples)
        targets, cost_targets = [], []
        for i in range(0, next_obs.shape[0], step):
            part = slice(i, i + step)
            next_actions = self._next_actions(next_obs[part])
            targets.append(
                self._td_target(
                    "qvalue_network", next_obs[part], next_actions, batch["reward"][part],
                    not_term[part],
                )
            )
            if self.lagrangian:
                cost_targets.append(
                    self._td_target(
                        "cost_qvalue_network", next_obs[part], next_actions,
                        batch["cost"][part], not_term[part],
                    )
                )
        target = torch.cat(targets) if len(targets) > 1 else targets[0]
        if not self.lagrangian:
            return target, None
        cost_target = torch.cat(cost_targets) if len(cost_targets) > 1 else cost_targets[0]
        return target, cost_target

    def _next_actions(self, next_observation: Tensor) -> Tensor:
        """``[N, num_target_samples, A]`` actions of the target policy at the next states."""
        raise NotImplementedError

    def _actor_losses(self, observation: Tensor) -> dict[str, Tensor]:
        raise NotImplementedError
