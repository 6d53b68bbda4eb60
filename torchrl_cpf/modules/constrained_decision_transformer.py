"""The Constrained Decision Transformer (CDT, Liu et al. 2023) (its acting wrapper is
:class:`~torchrl_cpf.modules.cdt_actor.CDTActor`).

:class:`ConstrainedDecisionTransformer` is the sequence model of OSRL's CDT: every timestep of
a context of ``K`` steps becomes four tokens, in the order

    (reward-to-go, cost-to-go, observation, action),

each embedded linearly to ``embedding_dim`` and summed with a learned embedding of the step's
index in the episode; the ``4K`` tokens go through a LayerNorm, dropout, ``num_layers``
pre-LayerNorm GPT blocks under a causal mask, and a final LayerNorm. The action of step ``t``
is predicted from the output at the *observation* token of step ``t`` (it has seen the targets
and the observation of ``t`` and everything before, never the action of ``t``); OSRL's
auxiliary cost prediction (is the cost of step ``t`` 1?) is read at the *action* token.

The transformer is written here with :mod:`torch.nn` (``nn.TransformerEncoder`` with
``norm_first=True`` and GELU): TorchRL's ``DecisionTransformer`` wraps HuggingFace's GPT-2,
which is not a dependency of this project.

Inputs are fed in the environment's units; the model scales them inside as OSRL does: the
reward token sees ``reward_scale * R`` (OSRL: 0.1) and the cost token
``cost_scale * (cost_offset - C)`` (OSRL's ``cost_transform``: ``50 - C``; ``cost_offset=None``
feeds ``cost_scale * C``).

Action heads (``action_head=``):

* ``"gaussian"`` (OSRL's default, ``stochastic=True``): a diagonal Gaussian (not
  tanh-squashed) with ``loc`` and ``scale = exp(log_std)``; acting uses its mean (clipped to the
  action box) as OSRL does, or a clipped sample under ``ExplorationType.RANDOM``. Unlike OSRL,
  ``log_std`` is clamped to ``log_std_bounds`` (OSRL declares ``[-5, 2]`` but never applies it).
* ``"deterministic"``: a linear head trained by MSE.

Examples:
    >>> import torch
    >>> from torchrl_cpf.modules.constrained_decision_transformer import (
    ...     ConstrainedDecisionTransformer)
    >>> model = ConstrainedDecisionTransformer(5, 2, context_length=4, max_timestep=100,
    ...                                        embedding_dim=16, num_layers=1, num_heads=2)
    >>> obs, act = torch.randn(3, 4, 5), torch.rand(3, 4, 2) * 2 - 1
    >>> rtg, ctg = torch.full((3, 4, 1), 30.0), torch.full((3, 4, 1), 20.0)
    >>> t = torch.arange(4).expand(3, 4).unsqueeze(-1)
    >>> loc, scale, cost_logits = model(obs, act, rtg, ctg, t)
    >>> loc.shape, scale.shape, cost_logits.shape
    (torch.Size([3, 4, 2]), torch.Size([3, 4, 2]), torch.Size([3, 4, 2]))
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from torchrl_cpf.utils.argument_checks import check_ordered_bounds, check_positive_int

__all__ = ["ConstrainedDecisionTransformer", "ACTION_HEADS"]

#: The action heads :class:`ConstrainedDecisionTransformer` offers.
ACTION_HEADS = ("gaussian", "deterministic")

_TOKENS_PER_STEP = 4  # reward-to-go, cost-to-go, observation, action


def _check_probability(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value < 1.0:
        raise ValueError(f"{name} must be a float in [0, 1), got {value!r}")
    return float(value)


def _check_finite(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


class ConstrainedDecisionTransformer(nn.Module):
    """OSRL's CDT: a causal transformer over (reward-to-go, cost-to-go, observation, action).

    Args:
        observation_dim: width of an observation.
        action_dim: width of an action.

    Keyword Args:
        context_length: ``K``, the number of timesteps the model sees (OSRL 10, the paper 40).
        max_timestep: size of the timestep embedding; timesteps must lie in
            ``[0, max_timestep)`` (the episode length, 1000 for the Goal tasks).
        embedding_dim: token width (OSRL 128).
        num_layers: transformer blocks (OSRL 3).
        num_heads: attention heads (OSRL 8); must divide ``embedding_dim``.
        dropout: dropout of the embeddings, attention and residual branches (OSRL 0.1).
        action_head: ``"gaussian"`` (OSRL) or ``"deterministic"``.
        log_std_bounds: clamp of the Gaussian head's log standard deviation.
        reward_scale: factor on the reward-to-go token's input (OSRL 0.1).
        cost_scale: factor on the cost-to-go token's input (OSRL 1).
        cost_offset: the cost token sees ``cost_scale * (cost_offset - C)`` (OSRL 50);
            ``None`` feeds ``cost_scale * C``.
        time_embedding: add the timestep embedding to every token (OSRL True).

    Forward:
        ``(observation [B, T, obs], action [B, T, act], reward_to_go [B, T, 1],
        cost_to_go [B, T, 1], timestep [B, T, 1] or [B, T] int)`` with ``1 <= T <=
        context_length`` -> ``(loc [B, T, act], scale [B, T, act], cost_logits [B, T, 2])``
        for the Gaussian head, ``(action [B, T, act], cost_logits [B, T, 2])`` for the
        deterministic head. Output ``t`` depends on inputs ``0..t`` only (and not on
        ``action[t]``).

    Raises:
        ValueError: a non-positive size, ``num_heads`` not dividing ``embedding_dim``, a
            dropout outside ``[0, 1)``, an unknown ``action_head``; at forward, wrong widths,
            mismatched shapes, a sequence longer than ``context_length``, timesteps out of
            range.
        TypeError: a floating-point ``timestep``.

    Examples:
        >>> import torch
        >>> from torchrl_cpf.modules.constrained_decision_transformer import (
        ...     ConstrainedDecisionTransformer)
        >>> model = ConstrainedDecisionTransformer(3, 2, context_length=2, max_timestep=10,
        ...     embedding_dim=8, num_layers=1, num_heads=2, action_head="deterministic")
        >>> out = model(torch.zeros(1, 2, 3), torch.zeros(1, 2, 2), torch.zeros(1, 2, 1),
        ...             torch.zeros(1, 2, 1), torch.tensor([[[0], [1]]]))
        >>> len(out), out[0].shape
        (2, torch.Size([1, 2, 2]))
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        *,
        context_length: int = 10,
        max_timestep: int = 1000,
        embedding_dim: int = 128,
        num_layers: int = 3,
        num_heads: int = 8,
        dropout: float = 0.1,
        action_head: str = "gaussian",
        log_std_bounds: tuple[float, float] = (-5.0, 2.0),
        reward_scale: float = 0.1,
        cost_scale: float = 1.0,
        cost_offset: float | None = 50.0,
        time_embedding: bool = True,
    ) -> None:
        super().__init__()
        self.observation_dim = check_positive_int("observation_dim", observation_dim)
        self.action_dim = check_positive_int("action_dim", action_dim)
        self.context_length = check_positive_int("context_length", context_length)
        self.max_timestep = check_positive_int("max_timestep", max_timestep)
        self.embedding_dim = check_positive_int("embedding_dim", embedding_dim)
        check_positive_int("num_layers", num_layers)
        check_positive_int("num_heads", num_heads)
        if embedding_dim % num_heads:
            raise ValueError(
                f"num_heads={num_heads} must divide embedding_dim={embedding_dim}"
            )
        dropout = _check_probability("dropout", dropout)
        if action_head not in ACTION_HEADS:
            raise ValueError(f"action_head must be one of {ACTION_HEADS}, got {action_head!r}")
        self.action_head_kind = action_head
        self.log_std_bounds = check_ordered_bounds("log_std_bounds", tuple(log_std_bounds))
        self.reward_scale = _check_finite("reward_scale", reward_scale)
        self.cost_scale = _check_finite("cost_scale", cost_scale)
        self.cost_offset = None if cost_offset is None else _check_finite("cost_offset", cost_offset)
        if not isinstance(time_embedding, bool):
            raise TypeError(f"time_embedding must be a bool, got {time_embedding!r}")

        self.reward_embedding = nn.Linear(1, embedding_dim)
        self.cost_embedding = nn.Linear(1, embedding_dim)
        self.observation_embedding = nn.Linear(observation_dim, embedding_dim)
        self.action_embedding = nn.Linear(action_dim, embedding_dim)
        self.timestep_embedding = (
            nn.Embedding(max_timestep, embedding_dim) if time_embedding else None
        )
        self.embedding_norm = nn.LayerNorm(embedding_dim)
        self.embedding_dropout = nn.Dropout(dropout)
        block = nn.TransformerEncoderLayer(
            embedding_dim, num_heads, dim_feedforward=4 * embedding_dim, dropout=dropout,
            activation="gelu", batch_first=True, norm_first=True,
        )
        self.blocks = nn.TransformerEncoder(block, num_layers, enable_nested_tensor=False)
        self.output_norm = nn.LayerNorm(embedding_dim)
        head_width = 2 * action_dim if action_head == "gaussian" else action_dim
        self.action_head = nn.Linear(embedding_dim, head_width)
        self.cost_head = nn.Linear(embedding_dim, 2)
        tokens = _TOKENS_PER_STEP * context_length
        causal = torch.triu(torch.ones(tokens, tokens, dtype=torch.bool), diagonal=1)
        self.register_buffer("causal_mask", causal, persistent=False)
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        """GPT-style initialisation: N(0, 0.02) weights, zero biases, unit LayerNorms."""
        if isinstance(module, (nn.Linear, nn.Embedding)):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            if isinstance(module, nn.Linear) and module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)

    @property
    def stochastic(self) -> bool:
        """True for the Gaussian head."""
        return self.action_head_kind == "gaussian"

    def _check_inputs(
        self, observation: Tensor, action: Tensor, reward_to_go: Tensor, cost_to_go: Tensor,
        timestep: Tensor,
    ) -> Tensor:
        if observation.ndim != 3:
            raise ValueError(
                f"observation must have shape [batch, time, {self.observation_dim}], got "
                f"{tuple(observation.shape)}"
            )
        batch, steps, width = observation.shape
        if width != self.observation_dim:
            raise ValueError(
                f"observation width {width} does not match observation_dim="
                f"{self.observation_dim}"
            )
        if not 1 <= steps <= self.context_length:
            raise ValueError(
                f"the sequence has {steps} timesteps; expected 1 to context_length="
                f"{self.context_length}"
            )
        for name, value, trailing in (
            ("action", action, self.action_dim),
            ("reward_to_go", reward_to_go, 1),
            ("cost_to_go", cost_to_go, 1),
        ):
            if tuple(value.shape) != (batch, steps, trailing):
                raise ValueError(
                    f"{name} has shape {tuple(value.shape)}, expected {(batch, steps, trailing)}"
                )
        if timestep.dtype.is_floating_point or timestep.dtype == torch.bool:
            raise TypeError(f"timestep must be an integer tensor, got dtype {timestep.dtype}")
        if timestep.ndim == 3 and timestep.shape[-1] == 1:
            timestep = timestep.squeeze(-1)
        if tuple(timestep.shape) != (batch, steps):
            raise ValueError(
                f"timestep has shape {tuple(timestep.shape)}, expected {(batch, steps)} or "
                f"{(batch, steps, 1)}"
            )
        if timestep.numel() and (int(timestep.min()) < 0 or int(timestep.max()) >= self.max_timestep):
            raise ValueError(
                f"timesteps must lie in [0, max_timestep={self.max_timestep}), got the range "
                f"[{int(timestep.min())}, {int(timestep.max())}]"
            )
        return timestep.long()

    def forward(
        self,
        observation: Tensor,
        action: Tensor,
        reward_to_go: Tensor,
        cost_to_go: Tensor,
        timestep: Tensor,
    ) -> tuple[Tensor, ...]:
        timestep = self._check_inputs(observation, action, reward_to_go, cost_to_go, timestep)
        batch, steps, _ = observation.shape
        cost_input = cost_to_go if self.cost_offset is None else self.cost_offset - cost_to_go
        tokens = torch.stack(
            [
                self.reward_embedding(self.reward_scale * reward_to_go),
                self.cost_embedding(self.cost_scale * cost_input),
                self.observation_embedding(observation),
                self.action_embedding(action),
            ],
            dim=2,
        )  # [B, T, 4, D]
        if self.timestep_embedding is not None:
            tokens = tokens + self.timestep_embedding(timestep).unsqueeze(2)
        sequence = tokens.reshape(batch, _TOKENS_PER_STEP * steps, self.embedding_dim)
        sequence = self.embedding_dropout(self.embedding_norm(sequence))
        length = sequence.shape[1]
        hidden = self.blocks(sequence, mask=self.causal_mask[:length, :length], is_causal=True)
        hidden = self.output_norm(hidden).reshape(batch, steps, _TOKENS_PER_STEP, -1)
        observation_features, action_features = hidden[:, :, 2], hidden[:, :, 3]
        cost_logits = self.cost_head(action_features)
        head = self.action_head(observation_features)
        if not self.stochastic:
            return head, cost_logits
        loc, log_std = head.chunk(2, dim=-1)
        low, high = self.log_std_bounds
        return loc, log_std.clamp(low, high).exp(), cost_logits
