"""BCQ (Fujimoto et al. 2019) and BCQ-Lagrangian (BCQL, OSRL) as a TorchRL LossModule."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictParams
from torch import Tensor

from torchrl_cpf.modules.bcq_actor import BCQActor
from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
from torchrl_cpf.modules.q_value_ensemble import QValueEnsemble
from torchrl_cpf.objectives.behaviour_regularised_loss import BehaviourRegularisedLoss
from torchrl_cpf.objectives.pid_lagrangian import PIDLagrangian


class BCQLoss(BehaviourRegularisedLoss):
    """Batch-Constrained deep Q-learning, with an optional PID Lagrangian (BCQL).

    Outputs ``loss_vae`` (VAE behaviour model), ``loss_qvalue`` (reward critic ensemble),
    ``loss_actor`` (perturbation network: ``-min_k Q_k(s, xi(s, a~vae))``, plus
    ``mean(lambda * (Qc - threshold))`` with ``lagrangian=True``) and, with
    ``lagrangian=True``, ``loss_cost_qvalue``; each gradient reaches only its own network.
    The critic targets use ``num_target_samples`` (10) VAE-decoded latent codes from the
    clipped prior per next state, perturbed by the *target* perturbation network, scored by the
    target critics and reduced by BCQ's lambda-mixed clipped double-Q (``lmbda = 0.75``), as
    OSRL does. The reward and the cost critics share those next actions. The loss has no
    optimiser and no side effects; the training loop does
    ``SoftUpdate(loss, tau=0.005).step()`` and, for BCQL,
    ``loss.update_lagrangian(out["cost_value_estimate"])`` after each gradient step.

    Defaults are OSRL's (``BCQLTrainConfig``): 4 critics per ensemble (``num_q = 2`` double
    critics), gamma 0.99, lambda 0.75, KL weight beta 0.5, PID gains (0.1, 0.003, 0.001),
    cost limit 10 per episode, and episode length 1000 (OSRL's Goal-task setting); OSRL's
    ``lr = 1e-3``, ``batch_size = 512`` and ``tau = 0.005`` belong to the training loop. Not
    OSRL's: ``reward_scale`` defaults to 1 (unconstrained BCQ); OSRL's BCQL trains at 0.1, which
    ``recipes/config/base/bcql.yaml`` sets.

    Args:
        actor_network: the :class:`~torchrl_cpf.modules.bcq_actor.BCQActor`; its ``vae``,
            ``perturbation`` and (if set) ``qvalue_network`` / ``cost_qvalue_network`` /
            ``pid_lagrangian`` are the networks trained here.
        qvalue_network: the reward critic ensemble, if the actor holds none (or the same).
        lagrangian: BCQL when True.
        cost_qvalue_network: the cost critic ensemble (BCQL), if the actor holds none.
        pid_lagrangian: the PID Lagrangian (BCQL); built from ``cost_limit``,
            ``episode_length``, ``gamma`` and ``pid_gains`` when neither it nor the actor has
            one.
        cost_limit: per-episode cost limit (default 10), turned into the per-step threshold
            :func:`~torchrl_cpf.objectives.per_step_cost_threshold.per_step_cost_threshold`.
        episode_length, pid_gains, gamma, lmbda, beta, num_target_samples: see above.
        reward_scale: factor on the dataset reward in the TD target (OSRL's BCQL: 0.1).
        cost_ensemble: how the cost critic's target, the actor's penalty and the PID estimate
            reduce the cost ensemble: ``"min"`` (OSRL), ``"mean"`` or ``"max"`` (see
            :class:`~torchrl_cpf.objectives.behaviour_regularised_loss.BehaviourRegularisedLoss`);
            the actor must score candidates the same way (``BCQActor(cost_ensemble=)``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> loss = BCQLoss.make(observation_dim=3, action_dim=2, lagrangian=True, cost_limit=20,
        ...                     hidden_sizes=(16, 16), vae_hidden_size=16)
        >>> updater = SoftUpdate(loss, tau=0.005)
        >>> n = 8
        >>> data = TensorDict({
        ...     "observation": torch.randn(n, 3), "action": torch.rand(n, 2) * 2 - 1,
        ...     ("next", "observation"): torch.randn(n, 3), ("next", "reward"): torch.randn(n, 1),
        ...     ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        ...     ("next", "cost"): torch.ones(n, 1)}, [n])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_cost_qvalue', 'loss_qvalue', 'loss_vae']
        >>> sum(out[k] for k in loss.out_keys).backward()
        >>> updater.step()
        >>> multiplier = loss.update_lagrangian(out["cost_value_estimate"])
        >>> loss.actor(data.select("observation"))["action"].shape
        torch.Size([8, 2])
    """

    perturbation_network: BCQPerturbation
    perturbation_network_params: TensorDictParams
    target_perturbation_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: BCQActor,
        qvalue_network: QValueEnsemble | None = None,
        *,
        lagrangian: bool = False,
        cost_qvalue_network: QValueEnsemble | None = None,
        pid_lagrangian: PIDLagrangian | None = None,
        cost_limit: float | None = None,
        episode_length: int = 1000,
        pid_gains: Sequence[float] = (0.1, 0.003, 0.001),
        gamma: float = 0.99,
        lmbda: float = 0.75,
        beta: float = 0.5,
        num_target_samples: int = 10,
        target_chunk_rows: int = 2048,
        reward_scale: float = 1.0,
        cost_ensemble: str = "min",
    ) -> None:
        super().__init__()
        if not isinstance(actor_network, BCQActor):
            raise TypeError(
                f"actor_network must be a BCQActor, got {type(actor_network).__name__}"
            )
        qvalue_network = _same_or_given(
            actor_network.qvalue_network, qvalue_network, "qvalue_network"
        )
        if qvalue_network is None:
            raise ValueError("BCQLoss needs a qvalue_network (given or held by the actor)")
        cost_qvalue_network = _same_or_given(
            actor_network.cost_qvalue_network, cost_qvalue_network, "cost_qvalue_network"
        )
        pid_lagrangian = _same_or_given(
            actor_network.pid_lagrangian, pid_lagrangian, "pid_lagrangian"
        )
        selects_by_reward = actor_network.num_samples > 1
        if lagrangian and selects_by_reward and actor_network.cost_qvalue_network is None:
            raise ValueError(
                f"BCQL with an actor that picks the best of num_samples="
                f"{actor_network.num_samples} candidates by the reward critic alone would ignore "
                "the cost at deployment: build the BCQActor with cost_qvalue_network= and "
                "pid_lagrangian= (BCQLoss.make does), or with num_samples=1"
            )
        if cost_qvalue_network is not None and actor_network.cost_ensemble != cost_ensemble:
            raise ValueError(
                f"the BCQActor scores the cost with cost_ensemble={actor_network.cost_ensemble!r} "
                f"but the loss has cost_ensemble={cost_ensemble!r}: build both the same way "
                "(BCQLoss.make does)"
            )
        self._init_shared(
            vae=actor_network.vae,
            qvalue_network=qvalue_network,
            cost_qvalue_network=cost_qvalue_network,
            lagrangian=lagrangian,
            pid_lagrangian=pid_lagrangian,
            cost_limit=cost_limit,
            episode_length=episode_length,
            pid_gains=tuple(pid_gains),
            gamma=gamma,
            lmbda=lmbda,
            beta=beta,
            num_target_samples=num_target_samples,
            target_chunk_rows=target_chunk_rows,
            reward_scale=reward_scale,
            cost_ensemble=cost_ensemble,
        )
        self.convert_to_functional(
            actor_network.perturbation, "perturbation_network", create_target_params=True
        )
        # Not a submodule: its parameters are registered above, piece by piece.
        self.__dict__["actor"] = actor_network

    @classmethod
    def make(
        cls,
        observation_dim: int,
        action_dim: int,
        *,
        lagrangian: bool = False,
        cost_limit: float = 10.0,
        episode_length: int = 1000,
        pid_gains: Sequence[float] = (0.1, 0.003, 0.001),
        gamma: float = 0.99,
        hidden_sizes: Sequence[int] = (256, 256),
        vae_hidden_size: int = 400,
        num_qvalue_nets: int = 4,
        phi: float = 0.05,
        num_samples: int = 10,
        cost_ensemble: str = "min",
        matmul_dtype: torch.dtype | None = None,
        **loss_kwargs,
    ) -> BCQLoss:
        """Builds OSRL's default networks, the actor (``loss.actor``) and the loss."""
        vae = cls._default_vae(observation_dim, action_dim, vae_hidden_size, matmul_dtype)
        perturbation = BCQPerturbation(
            observation_dim, action_dim, hidden_sizes, phi=phi, matmul_dtype=matmul_dtype
        )
        critic_args = (observation_dim, action_dim, num_qvalue_nets, hidden_sizes, matmul_dtype)
        qvalue = cls._default_critic(*critic_args)
        cost_qvalue = pid = None
        if lagrangian:
            cost_qvalue = cls._default_critic(*critic_args)
            pid = cls._default_pid_lagrangian(cost_limit, gamma, episode_length, pid_gains)
        actor = BCQActor(
            vae,
            perturbation,
            qvalue,
            num_samples=num_samples,
            cost_qvalue_network=cost_qvalue,
            pid_lagrangian=pid,
            cost_ensemble=cost_ensemble,
        )
        return cls(
            actor, lagrangian=lagrangian, gamma=gamma, cost_ensemble=cost_ensemble,
            **loss_kwargs,
        )

    def _next_actions(self, next_observation: Tensor) -> Tensor:
        obs = next_observation.unsqueeze(-2)  # [N, 1, D]
        vae = self.vae_network
        z = vae.sample_latent((next_observation.shape[0], self.num_target_samples))
        decoded = vae.decode(obs, z)
        with self.target_perturbation_network_params.to_module(self.perturbation_network):
            return self.perturbation_network(obs, decoded)

    def _actor_losses(self, observation: Tensor) -> dict[str, Tensor]:
        with torch.no_grad():
            vae = self.vae_network
            decoded = vae.decode(observation, vae.sample_latent((observation.shape[0],)))
        action = self.perturbation_network(observation, decoded)
        q = self._frozen_values("qvalue_network", observation, action)
        loss_actor = -q.mean()
        out = {"actor_q_value": q.detach().mean()}
        return self._finish_actor_losses(out, loss_actor, observation, action)


def _same_or_given(held, given, name: str):
    if held is not None and given is not None and held is not given:
        raise ValueError(
            f"the actor already holds a {name}; pass the same object or leave {name}=None"
        )
    return given if given is not None else held
