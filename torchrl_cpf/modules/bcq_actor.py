"""BCQ's actor (VAE behaviour model + perturbation network) as a TensorDictModule."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type
from tensordict.utils import NestedKey
from torch import Tensor

from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
from torchrl_cpf.modules.conditional_vae import ConditionalVAE
from torchrl_cpf.modules.io_widths import check_io_widths, register_io_widths
from torchrl_cpf.modules.q_value_ensemble import (
    QValueEnsemble,
    check_cost_ensemble,
    reduce_ensemble,
)
from torchrl_cpf.utils.argument_checks import check_positive_int


class BCQActor(TensorDictModuleBase):
    """Reads ``"observation"``, writes ``"action"``: BCQ's action selection.

    ``num_samples`` latent codes ``z`` are decoded by the VAE at the state, each decoded action
    is perturbed, and the candidate with the highest score is returned, where the score is
    ``min_k Q_k(s, a)`` over the reward critic ensemble and, when a cost critic and a PID
    Lagrangian are given (BCQL), ``min_k Q_k(s, a) - lambda * min_k Qc_k(s, a)``: the objective
    the Lagrangian actor loss maximises. Decision (the paper and OSRL leave it open):

    * ``ExplorationType.RANDOM``: the codes are fresh draws from the clipped latent prior.
    * every other exploration type (``DETERMINISTIC``, ``MODE``, ``MEAN``, none set): the codes
      are the fixed buffer ``selection_latents`` (row 0 is the prior's mode ``z = 0``, the other
      rows are clipped-prior draws made once, from ``seed``), so the action is a deterministic
      function of the observation.
    * ``num_samples = 1`` is OSRL's ``BCQL.act`` (one decoded, perturbed latent, no critic):
      ``z ~`` clipped prior under RANDOM and ``z = 0`` otherwise.

    The attributes the CPF filter builds latent-grid candidates from are ``vae``
    (:class:`~torchrl_cpf.modules.conditional_vae.ConditionalVAE`: ``decode``,
    ``latent_dim``, ``latent_clip``) and ``perturbation``
    (:class:`~torchrl_cpf.modules.bcq_perturbation.BCQPerturbation`).

    Args:
        vae: the behaviour model.
        perturbation: the perturbation network.
        qvalue_network: the reward critic ensemble scoring candidates (needed when
            ``num_samples > 1``).
        num_samples: candidates per state (10).
        cost_qvalue_network: optional cost critic ensemble (BCQL).
        pid_lagrangian: the :class:`~torchrl_cpf.objectives.pid_lagrangian.PIDLagrangian`
            whose ``multiplier`` weighs the cost critic (given with ``cost_qvalue_network``).
        cost_ensemble: how the cost critic ensemble is reduced when scoring (``"min"``, OSRL's;
            ``"mean"``; ``"max"``); the loss's ``cost_ensemble``.
        seed: seed of the fixed ``selection_latents``.
        observation_key, action_key: tensordict keys.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> vae = ConditionalVAE(3, 2, hidden_size=16)
        >>> actor = BCQActor(vae, BCQPerturbation(3, 2, hidden_sizes=(8,)),
        ...                  QValueEnsemble(3, 2, num_nets=2, hidden_sizes=(8,)))
        >>> td = TensorDict({"observation": torch.randn(4, 3)}, [4])
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     a1, a2 = actor(td.clone())["action"], actor(td.clone())["action"]
        >>> a1.shape, torch.equal(a1, a2), bool(a1.abs().max() <= 1)
        (torch.Size([4, 2]), True, True)
        >>> actor.vae.latent_dim, actor.vae.latent_clip
        (4, 0.5)
    """

    def __init__(
        self,
        vae: ConditionalVAE,
        perturbation: BCQPerturbation,
        qvalue_network: QValueEnsemble | None = None,
        *,
        num_samples: int = 10,
        cost_qvalue_network: QValueEnsemble | None = None,
        pid_lagrangian: torch.nn.Module | None = None,
        cost_ensemble: str = "min",
        seed: int = 0,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
    ) -> None:
        super().__init__()
        if not isinstance(vae, ConditionalVAE):
            raise TypeError(f"vae must be a ConditionalVAE, got {type(vae).__name__}")
        if not isinstance(perturbation, BCQPerturbation):
            raise TypeError(
                f"perturbation must be a BCQPerturbation, got {type(perturbation).__name__}"
            )
        check_positive_int("num_samples", num_samples)
        if num_samples > 1 and qvalue_network is None:
            raise ValueError(
                f"num_samples={num_samples} needs a qvalue_network to pick the best candidate "
                "(or use num_samples=1)"
            )
        if (cost_qvalue_network is None) != (pid_lagrangian is None):
            raise ValueError(
                "cost_qvalue_network and pid_lagrangian go together (BCQL), got "
                f"cost_qvalue_network={type(cost_qvalue_network).__name__}, "
                f"pid_lagrangian={type(pid_lagrangian).__name__}"
            )
        check_cost_ensemble(cost_ensemble)
        obs_dim, act_dim = vae.observation_dim, vae.action_dim
        parts = {"perturbation": perturbation}
        if qvalue_network is not None:
            parts["qvalue_network"] = qvalue_network
        if cost_qvalue_network is not None:
            parts["cost_qvalue_network"] = cost_qvalue_network
        for name, part in parts.items():
            if (part.observation_dim, part.action_dim) != (obs_dim, act_dim):
                raise ValueError(
                    f"{name} has observation/action widths ({part.observation_dim}, "
                    f"{part.action_dim}) but the vae has ({obs_dim}, {act_dim})"
                )
        self.vae = vae
        self.perturbation = perturbation
        self.qvalue_network = qvalue_network
        self.cost_qvalue_network = cost_qvalue_network
        self.pid_lagrangian = pid_lagrangian
        self.cost_ensemble = cost_ensemble
        self.num_samples = num_samples
        self.observation_key, self.action_key = observation_key, action_key
        self.in_keys = [observation_key]
        self.out_keys = [action_key]
        self.observation_dim, self.action_dim = obs_dim, act_dim
        generator = torch.Generator().manual_seed(seed)
        latents = vae.sample_latent((num_samples,), device="cpu", generator=generator)
        latents[0] = 0.0
        self.register_buffer("selection_latents", latents.to(vae.decoder_head.weight.device))
        register_io_widths(self, obs_dim, act_dim)

    def check_compatible(self, observation_dim: int, action_dim: int) -> None:
        """Raises ``ValueError`` if the env's widths differ from the actor's."""
        check_io_widths(
            (self.observation_dim, self.action_dim), observation_dim, action_dim, "BCQActor"
        )

    def score(self, observation: Tensor, action: Tensor) -> Tensor:
        """The selection score ``min_k Q_k (- lambda * min_k Qc_k)``, shape ``[*batch, 1]``
        (the cost ensemble reduced by ``cost_ensemble``)."""
        if self.qvalue_network is None:
            raise RuntimeError("BCQActor.score needs a qvalue_network")
        value = self.qvalue_network(observation, action).amin(0)
        if self.cost_qvalue_network is not None:
            costs = self.cost_qvalue_network(observation, action)
            cost = reduce_ensemble(costs, self.cost_ensemble)
            value = value - self.pid_lagrangian.multiplier * cost
        return value

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get(self.observation_key)
        if observation.shape[-1] != self.observation_dim:
            raise ValueError(
                f"{self.observation_key!r} has width {observation.shape[-1]}, this BCQActor "
                f"expects {self.observation_dim}"
            )
        batch = observation.shape[:-1]
        n = self.num_samples
        if interaction_type() == InteractionType.RANDOM:
            z = self.vae.sample_latent((*batch, n), device=observation.device)
        else:
            latents = self.selection_latents.to(observation.device, observation.dtype)
            z = latents.expand(*batch, n, -1)
        obs = observation.unsqueeze(-2)
        candidates = self.perturbation(obs, self.vae.decode(obs, z))  # [*batch, n, A]
        if n == 1:
            action = candidates.squeeze(-2)
        else:
            best = self.score(obs, candidates).argmax(dim=-2, keepdim=True)  # [*batch, 1, 1]
            index = best.expand(*batch, 1, self.action_dim)
            action = candidates.gather(-2, index).squeeze(-2)
        tensordict.set(self.action_key, action)
        return tensordict
