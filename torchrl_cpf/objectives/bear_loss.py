"""BEAR (Kumar et al. 2019) and BEAR-Lagrangian (BEARL, OSRL) as a TorchRL LossModule."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictParams
from torch import Tensor, nn

from torchrl_cpf.modules.bear_actor import BEARActor
from torchrl_cpf.modules.conditional_vae import ConditionalVAE
from torchrl_cpf.modules.gaussian_policy_net import GaussianPolicyNet
from torchrl_cpf.modules.q_value_ensemble import QValueEnsemble
from torchrl_cpf.objectives.behaviour_regularised_loss import BehaviourRegularisedLoss
from torchrl_cpf.objectives.maximum_mean_discrepancy import KERNELS, maximum_mean_discrepancy
from torchrl_cpf.objectives.pid_lagrangian import PIDLagrangian
from torchrl_cpf.utils.argument_checks import (
    check_ordered_bounds,
    check_positive_finite,
    check_positive_int,
)


class BEARLoss(BehaviourRegularisedLoss):
    """Bootstrapping Error Accumulation Reduction, with an optional PID Lagrangian (BEARL).

    Outputs ``loss_vae``, ``loss_qvalue``, ``loss_actor``, ``loss_alpha`` and, with
    ``lagrangian=True``, ``loss_cost_qvalue``; each gradient reaches only its own network or
    parameter. The actor loss is OSRL's::

        mean(-min_k Q_k(s, a_0) + alpha * (MMD(a_vae, a_pi) - mmd_threshold))
            [+ mean(lambda * (Qc(s, a_0) - threshold))]

    with ``num_mmd_samples`` (10) pre-tanh samples of the actor and of the VAE decoder per state,
    the MMD of :func:`~torchrl_cpf.objectives.maximum_mean_discrepancy.maximum_mean_discrepancy`
    (OSRL's default Gaussian kernel, ``sigma = 50``), ``a_0`` the first actor sample, and
    ``alpha = exp(log_alpha)`` held fixed in the actor loss. The dual variable ``log_alpha``
    (a parameter of this loss, starting at 0 and kept in ``[-5, 5]``) has its own loss::

        loss_alpha = -exp(log_alpha) * mean(MMD - mmd_threshold)

    whose gradient is OSRL's dual-ascent step (plain SGD with ``lr = 1e-3`` on it, and a clip of
    the parameter to the box after the step, reproduce OSRL's update exactly:
    ``recipes/train_base.py`` with ``base.alpha_lr=1e-3``; by default the recipe puts it in the
    networks' Adam, docs/decisions.md). The box is enforced without side effects: the value used is
    ``clamp(log_alpha, -5, 5)`` and the gradient is dropped when it would push ``log_alpha``
    further out of the box.

    The critic targets use ``num_target_samples`` (10) actions of the *target* actor per next
    state and the lambda-mixed clipped double-Q of
    :class:`~torchrl_cpf.objectives.behaviour_regularised_loss.BehaviourRegularisedLoss`. The
    actor network runs once per state and its samples are drawn from its Gaussian (OSRL runs it
    on 10 repeated copies of each state, which gives the same distribution).

    Defaults are OSRL's (``BEARLTrainConfig``): 4 critics per ensemble, gamma 0.99, lambda
    0.75, beta 0.5, Gaussian kernel, sigma 50, MMD threshold 0.05, 10 MMD samples, PID gains
    (0.1, 0.003, 0.001), cost limit 10, episode length 1000, no warm-up
    (``start_update_policy_step = 0``). Not OSRL's: ``reward_scale`` defaults to 1 (unconstrained
    BEAR); OSRL's BEARL trains at 0.1, which ``recipes/config/base/bearl.yaml`` sets.

    Args:
        actor_network: the :class:`~torchrl_cpf.modules.bear_actor.BEARActor`.
        qvalue_network: the reward critic ensemble.
        vae: the behaviour model.
        lagrangian: BEARL when True.
        cost_qvalue_network: the cost critic ensemble (BEARL).
        pid_lagrangian: the PID Lagrangian (BEARL); built from ``cost_limit``,
            ``episode_length``, ``gamma`` and ``pid_gains`` when not given.
        kernel, mmd_sigma, mmd_threshold, num_mmd_samples: the MMD constraint.
        log_alpha_bounds: the box of ``log_alpha`` ((-5, 5)).
        cost_limit, episode_length, pid_gains, gamma, lmbda, beta, num_target_samples,
            reward_scale, cost_ensemble: as in :class:`~torchrl_cpf.objectives.bcq_loss.BCQLoss`
            (OSRL's BEARL: ``reward_scale=0.1``, ``cost_ensemble="min"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> loss = BEARLoss.make(observation_dim=3, action_dim=2, hidden_sizes=(16, 16),
        ...                      vae_hidden_size=16)
        >>> updater = SoftUpdate(loss, tau=0.005)
        >>> n = 8
        >>> data = TensorDict({
        ...     "observation": torch.randn(n, 3), "action": torch.rand(n, 2) * 2 - 1,
        ...     ("next", "observation"): torch.randn(n, 3), ("next", "reward"): torch.randn(n, 1),
        ...     ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, [n])
        >>> out = loss(data)
        >>> loss.out_keys
        ['loss_actor', 'loss_qvalue', 'loss_vae', 'loss_alpha']
        >>> sum(out[k] for k in loss.out_keys).backward()
        >>> updater.step()
        >>> sorted(loss.actor(data.select("observation")).keys())
        ['action', 'loc', 'observation', 'scale']
    """

    policy_network: GaussianPolicyNet
    policy_network_params: TensorDictParams
    target_policy_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: BEARActor,
        qvalue_network: QValueEnsemble,
        vae: ConditionalVAE,
        *,
        lagrangian: bool = False,
        cost_qvalue_network: QValueEnsemble | None = None,
        pid_lagrangian: PIDLagrangian | None = None,
        cost_limit: float | None = None,
        episode_length: int = 1000,
        pid_gains: Sequence[float] = (0.1, 0.003, 0.001),
        kernel: str = "gaussian",
        mmd_sigma: float = 50.0,
        mmd_threshold: float = 0.05,
        num_mmd_samples: int = 10,
        log_alpha_bounds: tuple[float, float] = (-5.0, 5.0),
        gamma: float = 0.99,
        lmbda: float = 0.75,
        beta: float = 0.5,
        num_target_samples: int = 10,
        target_chunk_rows: int = 2048,
        reward_scale: float = 1.0,
        cost_ensemble: str = "min",
    ) -> None:
        super().__init__()
        if not isinstance(actor_network, BEARActor):
            raise TypeError(
                f"actor_network must be a BEARActor, got {type(actor_network).__name__}"
            )
        if kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
        check_positive_finite("mmd_sigma", mmd_sigma)
        if isinstance(mmd_threshold, bool) or not isinstance(mmd_threshold, (int, float)):
            raise ValueError(f"mmd_threshold must be a number, got {mmd_threshold!r}")
        check_positive_int("num_mmd_samples", num_mmd_samples)
        log_alpha_bounds = check_ordered_bounds("log_alpha_bounds", log_alpha_bounds)
        policy = actor_network.policy_net
        if (policy.observation_dim, policy.action_dim) != (vae.observation_dim, vae.action_dim):
            raise ValueError(
                f"actor_network has observation/action widths ({policy.observation_dim}, "
                f"{policy.action_dim}) but the vae has ({vae.observation_dim}, {vae.action_dim})"
            )
        self._init_shared(
            vae=vae,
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
        self.convert_to_functional(policy, "policy_network", create_target_params=True)
        self.kernel = kernel
        self.mmd_sigma = float(mmd_sigma)
        self.mmd_threshold = float(mmd_threshold)
        self.num_mmd_samples = num_mmd_samples
        self.log_alpha_bounds = log_alpha_bounds
        self.log_alpha = nn.Parameter(torch.zeros(()))
        self.__dict__["actor"] = actor_network

    @classmethod
    def make(
        cls,
        observation_dim: int,
        action_dim: int,
        *,
        lagrangian: bool = False,
        hidden_sizes: Sequence[int] = (256, 256),
        vae_hidden_size: int = 400,
        num_qvalue_nets: int = 4,
        matmul_dtype: torch.dtype | None = None,
        **loss_kwargs,
    ) -> BEARLoss:
        """Builds OSRL's default networks, the actor (``loss.actor``) and the loss."""
        actor = BEARActor(
            GaussianPolicyNet(observation_dim, action_dim, hidden_sizes, matmul_dtype=matmul_dtype)
        )
        critic_args = (observation_dim, action_dim, num_qvalue_nets, hidden_sizes, matmul_dtype)
        vae = cls._default_vae(observation_dim, action_dim, vae_hidden_size, matmul_dtype)
        # (the cost critic is built before the reward critic: the seeded initialisation of
        # existing runs depends on that order)
        cost_qvalue = cls._default_critic(*critic_args) if lagrangian else None
        return cls(
            actor,
            cls._default_critic(*critic_args),
            vae,
            lagrangian=lagrangian,
            cost_qvalue_network=cost_qvalue,
            **loss_kwargs,
        )

    def _extra_loss_keys(self) -> list[str]:
        return ["loss_alpha"]

    def _next_actions(self, next_observation: Tensor) -> Tensor:
        with self.target_policy_network_params.to_module(self.policy_network):
            loc, scale = self.policy_network(next_observation)
        n = next_observation.shape[0]
        shape = (n, self.num_target_samples, self.action_dim)
        noise = torch.randn(shape, dtype=loc.dtype, device=loc.device)
        return torch.tanh(loc.unsqueeze(-2) + scale.unsqueeze(-2) * noise)

    def _actor_losses(self, observation: Tensor) -> dict[str, Tensor]:
        n, m = observation.shape[0], self.num_mmd_samples
        loc, scale = self.policy_network(observation)
        noise = torch.randn(n, m, self.action_dim, dtype=loc.dtype, device=loc.device)
        raw_actions = loc.unsqueeze(-2) + scale.unsqueeze(-2) * noise  # [N, m, A], pre-tanh
        with torch.no_grad():  # the behaviour samples, in cache-sized chunks of states
            vae = self.vae_network
            step = max(1, self.target_chunk_rows // m)
            raw_behaviour = torch.cat(
                [
                    vae.decode_pre_tanh(part.unsqueeze(-2), vae.sample_latent((part.shape[0], m)))
                    for part in observation.split(step)
                ]
            )
        mmd = maximum_mean_discrepancy(raw_behaviour, raw_actions, self.kernel, self.mmd_sigma)
        action = torch.tanh(raw_actions[:, 0])
        q = self._frozen_values("qvalue_network", observation, action).squeeze(-1)
        lo, hi = self.log_alpha_bounds
        log_alpha = self.log_alpha
        clamped = log_alpha.clamp(lo, hi)
        alpha = clamped.detach().exp()
        loss_actor = (-q + alpha * (mmd - self.mmd_threshold)).mean()
        violation = (mmd.detach() - self.mmd_threshold).mean()
        # value of the clamp, gradient of the identity, unless the step would leave the box
        straight_through = log_alpha + (clamped - log_alpha).detach()
        outward = ((log_alpha >= hi) & (violation > 0)) | ((log_alpha <= lo) & (violation < 0))
        loss_alpha = -(straight_through.exp() * violation) * (~outward).to(violation.dtype)
        out = {
            "actor_q_value": q.detach().mean(),
            "mmd": mmd.detach().mean(),
            "alpha": alpha,
            "loss_alpha": loss_alpha,
        }
        return self._finish_actor_losses(out, loss_actor, observation, action)
