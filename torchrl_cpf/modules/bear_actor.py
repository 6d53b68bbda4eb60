"""BEAR's tanh-Gaussian actor as a TensorDictModule."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type
from tensordict.utils import NestedKey

from torchrl_cpf.modules.gaussian_policy_net import GaussianPolicyNet
from torchrl_cpf.modules.io_widths import check_io_widths, register_io_widths


class BEARActor(TensorDictModuleBase):
    """Reads ``"observation"``, writes ``"loc"``, ``"scale"`` and ``"action"``.

    ``loc`` and ``scale`` are the pre-squash Gaussian's parameters ``[..., action_dim]``; the
    action is ``tanh(loc + scale * eps)`` under ``ExplorationType.RANDOM`` and ``tanh(loc)``
    under every other exploration type (``DETERMINISTIC``, ``MODE``, ``MEAN``, and when none is
    set, following tensordict's default of ``DETERMINISTIC``).

    Args:
        policy_net: the :class:`~torchrl_cpf.modules.gaussian_policy_net.GaussianPolicyNet`.
        observation_key, loc_key, scale_key, action_key: tensordict keys.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> actor = BEARActor(GaussianPolicyNet(observation_dim=3, action_dim=2, hidden_sizes=(8,)))
        >>> td = TensorDict({"observation": torch.randn(4, 3)}, [4])
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     out = actor(td.clone())
        >>> sorted(out.keys())
        ['action', 'loc', 'observation', 'scale']
        >>> bool(torch.allclose(out["action"], out["loc"].tanh()))
        True
        >>> actor.check_compatible(observation_dim=3, action_dim=2)
    """

    def __init__(
        self,
        policy_net: GaussianPolicyNet,
        *,
        observation_key: NestedKey = "observation",
        loc_key: NestedKey = "loc",
        scale_key: NestedKey = "scale",
        action_key: NestedKey = "action",
    ) -> None:
        super().__init__()
        if not isinstance(policy_net, GaussianPolicyNet):
            raise TypeError(
                f"policy_net must be a GaussianPolicyNet, got {type(policy_net).__name__}"
            )
        self.policy_net = policy_net
        self.observation_key = observation_key
        self.loc_key, self.scale_key, self.action_key = loc_key, scale_key, action_key
        self.in_keys = [observation_key]
        self.out_keys = [loc_key, scale_key, action_key]
        self.observation_dim = policy_net.observation_dim
        self.action_dim = policy_net.action_dim
        register_io_widths(self, self.observation_dim, self.action_dim)

    def check_compatible(self, observation_dim: int, action_dim: int) -> None:
        """Raises ``ValueError`` if the env's widths differ from the actor's."""
        check_io_widths(
            (self.observation_dim, self.action_dim), observation_dim, action_dim, "BEARActor"
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get(self.observation_key)
        loc, scale = self.policy_net(observation)
        if interaction_type() == InteractionType.RANDOM:
            action = torch.tanh(loc + scale * torch.randn_like(loc))
        else:
            action = torch.tanh(loc)
        tensordict.set(self.loc_key, loc)
        tensordict.set(self.scale_key, scale)
        tensordict.set(self.action_key, action)
        return tensordict
