"""``CDTActor``: a Constrained Decision Transformer acting in a TorchRL environment.

The actor reads, at every step, the observation, the reward-to-go and cost-to-go still to be
"spent", and the step's index in its episode, and writes the action. The targets are kept by
the environment, with TorchRL's own :class:`~torchrl.envs.transforms.TargetReturn` (mode
``"reduce"``): it sets ``"reward_to_go"`` (``"cost_to_go"``) to the target at every reset and
subtracts ``("next", "reward")`` (``("next", "cost")``) after every step, exactly OSRL's
``returns[t + 1] = returns[t] - r_t``; :class:`~torchrl.envs.transforms.StepCounter` gives the
step index. :meth:`CDTActor.target_transforms` builds the three, and :meth:`CDTActor.set_targets`
changes the targets of an env that has them: **a new cost threshold at deployment is a new
initial cost-to-go, no retraining**. Keeping the targets in the env (not in the actor) is what
makes them survive :func:`~torchrl.envs.utils.step_mdp`, which drops the reward, and partial
resets of batched envs, which ``TargetReturn`` handles per row.

What the actor keeps itself is the rolling context of the last ``K = model.context_length``
steps of every env row (observations, its own actions, the two targets, the step indices):
a row's context is emptied when its ``step_count`` is 0 (a new episode). Before the context is
full the model sees the ``n < K`` steps so far; with the causal mask this equals OSRL's
evaluation (which feeds the unpadded prefix) and its training on right-padded segments. The
action slot of the current step is a zero placeholder the prediction never sees.

Under ``ExplorationType.RANDOM`` the Gaussian head's action is a sample; otherwise (and always
for the deterministic head) it is the mean, as OSRL evaluates. Either is clipped to
``[-max_action, max_action]``. Call ``actor.eval()`` to switch dropout off for evaluation.

Examples:
    >>> import torch
    >>> from torchrl.envs import TransformedEnv
    >>> from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
    >>> from torchrl_cpf.modules.cdt_actor import CDTActor
    >>> from torchrl_cpf.modules.constrained_decision_transformer import (
    ...     ConstrainedDecisionTransformer)
    >>> base = ToyNavigationEnv(num_envs=2, horizon=6, seed=0)
    >>> env = TransformedEnv(base, CDTActor.target_transforms(reward=5.0, cost=2.0))
    >>> model = ConstrainedDecisionTransformer(
    ...     base.observation_spec["observation"].shape[-1], 2, context_length=3, max_timestep=6,
    ...     embedding_dim=16, num_layers=1, num_heads=2)
    >>> actor = CDTActor(model).eval()
    >>> td = env.rollout(4, actor)
    >>> td["action"].shape, actor.context_size.tolist()
    (torch.Size([2, 4, 2]), [3, 3])
    >>> torch.equal(td["cost_to_go"][:, 1:], td["cost_to_go"][:, :-1] - td["next", "cost"][:, :-1])
    True
    >>> CDTActor.set_targets(env, cost=40.0)
    >>> float(env.reset()["cost_to_go"][0])
    40.0
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.envs import Compose, EnvBase, StepCounter, TargetReturn, TransformedEnv
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_cpf.modules.constrained_decision_transformer import ConstrainedDecisionTransformer

__all__ = ["CDTActor", "REWARD_TO_GO_KEY", "COST_TO_GO_KEY", "STEP_COUNT_KEY"]

REWARD_TO_GO_KEY = "reward_to_go"
COST_TO_GO_KEY = "cost_to_go"
STEP_COUNT_KEY = "step_count"


class CDTActor(TensorDictModuleBase):
    """Acts with a :class:`ConstrainedDecisionTransformer` over a rolling context.

    Args:
        model: the trained sequence model.

    Keyword Args:
        observation_key, reward_to_go_key, cost_to_go_key, step_count_key: entries read.
        action_key: the entry written.
        max_action: actions are clipped to ``[-max_action, max_action]``.

    Raises:
        TypeError: ``model`` is not a ``ConstrainedDecisionTransformer``.
        ValueError: ``max_action <= 0``; at forward, an observation of the wrong width, a
            missing entry, or a step count beyond the model's timestep embedding.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_cpf.modules.cdt_actor import CDTActor
        >>> from torchrl_cpf.modules.constrained_decision_transformer import (
        ...     ConstrainedDecisionTransformer)
        >>> model = ConstrainedDecisionTransformer(3, 2, context_length=2, max_timestep=10,
        ...     embedding_dim=8, num_layers=1, num_heads=2, action_head="deterministic")
        >>> actor = CDTActor(model)
        >>> td = TensorDict({"observation": torch.zeros(4, 3), "reward_to_go": torch.ones(4, 1),
        ...     "cost_to_go": torch.ones(4, 1),
        ...     "step_count": torch.zeros(4, 1, dtype=torch.long)}, [4])
        >>> actor(td)["action"].shape, actor.context_size.tolist()
        (torch.Size([4, 2]), [1, 1, 1, 1])
    """

    def __init__(
        self,
        model: ConstrainedDecisionTransformer,
        *,
        observation_key: NestedKey = "observation",
        reward_to_go_key: NestedKey = REWARD_TO_GO_KEY,
        cost_to_go_key: NestedKey = COST_TO_GO_KEY,
        step_count_key: NestedKey = STEP_COUNT_KEY,
        action_key: NestedKey = "action",
        max_action: float = 1.0,
    ) -> None:
        super().__init__()
        if not isinstance(model, ConstrainedDecisionTransformer):
            raise TypeError(
                f"model must be a ConstrainedDecisionTransformer, got {type(model).__name__}"
            )
        if isinstance(max_action, bool) or not isinstance(max_action, (int, float)) or not max_action > 0:
            raise ValueError(f"max_action must be a number > 0, got {max_action!r}")
        self.model = model
        self.max_action = float(max_action)
        self.in_keys = [observation_key, reward_to_go_key, cost_to_go_key, step_count_key]
        self.out_keys = [action_key]
        self._context: dict[str, Tensor] | None = None
        self._batch_shape: torch.Size | None = None

    # ------------------------------------------------------------------ env side
    @staticmethod
    def target_transforms(
        reward: float,
        cost: float,
        *,
        reward_key: NestedKey = "reward",
        cost_key: NestedKey = "cost",
        reward_to_go_key: NestedKey = REWARD_TO_GO_KEY,
        cost_to_go_key: NestedKey = COST_TO_GO_KEY,
    ) -> Compose:
        """The env transforms the actor reads: two ``TargetReturn`` and a ``StepCounter``.

        Examples:
            >>> from torchrl_cpf.modules.cdt_actor import CDTActor
            >>> [type(t).__name__ for t in CDTActor.target_transforms(30.0, 20.0)]
            ['TargetReturn', 'TargetReturn', 'StepCounter']
        """
        for name, value in (("reward", reward), ("cost", cost)):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TypeError(f"the {name} target must be a number, got {value!r}")
        return Compose(
            TargetReturn(float(reward), mode="reduce", in_keys=[reward_key],
                         out_keys=[reward_to_go_key]),
            TargetReturn(float(cost), mode="reduce", in_keys=[cost_key],
                         out_keys=[cost_to_go_key]),
            StepCounter(),
        )

    @staticmethod
    def set_targets(
        env: EnvBase,
        *,
        reward: float | None = None,
        cost: float | None = None,
        reward_to_go_key: NestedKey = REWARD_TO_GO_KEY,
        cost_to_go_key: NestedKey = COST_TO_GO_KEY,
    ) -> None:
        """Set the initial reward-to-go and/or cost-to-go of ``env``'s targets (next reset on).

        Raises:
            ValueError: ``env`` has no ``TargetReturn`` writing the key of a given target.
        """
        found: dict[NestedKey, list[TargetReturn]] = {reward_to_go_key: [], cost_to_go_key: []}
        current = env
        while isinstance(current, TransformedEnv):
            for transform in current.transform.modules() if isinstance(
                current.transform, Compose
            ) else [current.transform]:
                if isinstance(transform, TargetReturn):
                    for key in transform.out_keys:
                        if key in found:
                            found[key].append(transform)
            current = current.base_env
        for key, value in ((reward_to_go_key, reward), (cost_to_go_key, cost)):
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TypeError(f"the target for {key!r} must be a number, got {value!r}")
            if not found[key]:
                raise ValueError(
                    f"the env has no TargetReturn writing {key!r}; build it with "
                    "CDTActor.target_transforms"
                )
            for transform in found[key]:
                transform.target_return = float(value)

    # ------------------------------------------------------------------ context
    @property
    def context_size(self) -> Tensor:
        """Steps currently held per env row (flattened batch), ``[0, K]``."""
        if self._context is None:
            return torch.zeros(0, dtype=torch.long)
        return self._context["size"].clone()

    def reset_context(self) -> None:
        """Forget every row's context (the next call starts fresh)."""
        self._context = None
        self._batch_shape = None

    def _allocate(self, rows: int, like: Tensor) -> dict[str, Tensor]:
        k, m = self.model.context_length, self.model
        zeros = dict(device=like.device, dtype=like.dtype)
        return {
            "observation": torch.zeros(rows, k, m.observation_dim, **zeros),
            "action": torch.zeros(rows, k, m.action_dim, **zeros),
            "reward_to_go": torch.zeros(rows, k, 1, **zeros),
            "cost_to_go": torch.zeros(rows, k, 1, **zeros),
            "timestep": torch.zeros(rows, k, 1, device=like.device, dtype=torch.long),
            "size": torch.zeros(rows, device=like.device, dtype=torch.long),
        }

    def _read(self, tensordict: TensorDictBase, key: NestedKey, width: int) -> Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise ValueError(f"CDTActor needs the entry {key!r}; the tensordict has "
                           f"{sorted(map(str, tensordict.keys(True, True)))}")
        if value.shape[-1] != width:
            raise ValueError(
                f"{key!r} has shape {tuple(value.shape)}; CDTActor expects a trailing width of "
                f"{width}"
            )
        return value.reshape(-1, width)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs_key, rtg_key, ctg_key, step_key = self.in_keys
        model = self.model
        observation = self._read(tensordict, obs_key, model.observation_dim)
        rows = observation.shape[0]
        reward_to_go = self._read(tensordict, rtg_key, 1).to(observation.dtype)
        cost_to_go = self._read(tensordict, ctg_key, 1).to(observation.dtype)
        step = self._read(tensordict, step_key, 1).long()
        for name, value in (("reward_to_go", reward_to_go), ("cost_to_go", cost_to_go),
                            ("step_count", step)):
            if value.shape[0] != rows:
                raise ValueError(
                    f"{name} has {value.shape[0]} rows but the observation has {rows}"
                )
        batch_shape = tensordict.get(obs_key).shape[:-1]
        if self._context is None or self._batch_shape != batch_shape:
            self._context = self._allocate(rows, observation)
            self._batch_shape = batch_shape
        ctx = self._context
        k = model.context_length
        with torch.no_grad():
            new_episode = step.squeeze(-1) == 0
            if bool(new_episode.any()):
                for name, value in ctx.items():
                    value[new_episode] = 0
            full = ctx["size"] >= k
            if bool(full.any()):
                for name, value in ctx.items():
                    if name != "size":
                        value[full] = value[full].roll(-1, dims=1)
            position = ctx["size"].clamp(max=k - 1)
            row = torch.arange(rows, device=observation.device)
            ctx["observation"][row, position] = observation
            ctx["action"][row, position] = 0.0
            ctx["reward_to_go"][row, position] = reward_to_go
            ctx["cost_to_go"][row, position] = cost_to_go
            ctx["timestep"][row, position] = step
            ctx["size"] = (ctx["size"] + 1).clamp(max=k)
            used = int(ctx["size"].max())  # later slots are causally invisible to the outputs
            outputs = model(ctx["observation"][:, :used], ctx["action"][:, :used],
                            ctx["reward_to_go"][:, :used], ctx["cost_to_go"][:, :used],
                            ctx["timestep"][:, :used])
            loc = outputs[0][row, position]
            if model.stochastic and exploration_type() == ExplorationType.RANDOM:
                loc = torch.normal(loc, outputs[1][row, position])
            action = loc.clamp(-self.max_action, self.max_action)
            ctx["action"][row, position] = action
        tensordict.set(self.out_keys[0], action.reshape(*batch_shape, model.action_dim))
        return tensordict
