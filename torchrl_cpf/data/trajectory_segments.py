"""Fixed-length trajectory segments with reward-to-go and cost-to-go, as a replay buffer.

:func:`trajectory_segment_buffer` turns an offline dataset of transitions laid end to end (the
layout of :func:`~torchrl_cpf.data.dsrl_hdf5.read_dsrl_hdf5`) into a
:class:`~torchrl.data.TensorDictReplayBuffer` whose items are the segments a
:class:`~torchrl_cpf.modules.constrained_decision_transformer.ConstrainedDecisionTransformer`
trains on, one per transition: the segment starting at row ``i`` holds rows ``i .. i + K - 1`` of
``i``'s episode and is **right-padded** with zeros (``"mask"`` False) where the episode ends
first, as OSRL's ``SequenceDataset``. A sample of ``B`` segments is a TensorDict of batch shape
``[B, K]`` with

* ``"observation"``, ``"action"``, ``("next", "reward")``, ``("next", "cost")`` (float32);
* ``"reward_to_go"``, ``"cost_to_go"`` (float32 ``[B, K, 1]``): the undiscounted sums of the
  episode's rewards (costs) from that step to the episode's end, the step's own included
  (OSRL's ``discounted_cumsum(..., gamma=1)``), computed in float64;
* ``"timestep"`` (int64 ``[B, K, 1]``): the step's index in its episode (0 on padding);
* ``"mask"`` (bool ``[B, K, 1]``): real steps;
* ``"segment_start"`` (int64 ``[B, K]``): the segment's first row in ``data``.

Episodes end at ``("next", "done")`` (terminated or truncated) and at the last row.

The buffer stores only the segments' start rows; the segments are gathered from one copy of
the transitions when sampled (a buffer transform), so memory stays ``O(N)``, not ``O(N K)``.

Sampling is uniform over segments by default. ``cost_weighting=c`` is OSRL's ``cost_sample``
(linear variant, ``c = 70`` in its CDT script): an episode is drawn with probability
proportional to ``max(0, c - C_episode)``, then a start row uniformly within it.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cpf.data.trajectory_segments import trajectory_segment_buffer
    >>> n = 5   # two episodes: rows 0-2 and rows 3-4
    >>> data = TensorDict({"observation": torch.arange(n).float().unsqueeze(-1),
    ...     "action": torch.zeros(n, 2),
    ...     ("next", "reward"): torch.tensor([[1.], [2.], [3.], [4.], [5.]]),
    ...     ("next", "cost"): torch.tensor([[0.], [1.], [1.], [0.], [1.]]),
    ...     ("next", "done"): torch.tensor([[False], [False], [True], [False], [True]])}, [n])
    >>> rb = trajectory_segment_buffer(data, context_length=2, batch_size=3)
    >>> len(rb)
    5
    >>> seg = rb[torch.tensor([0, 2, 3])]
    >>> seg.batch_size, seg["reward_to_go"].squeeze(-1).tolist()
    (torch.Size([3, 2]), [[6.0, 5.0], [3.0, 0.0], [9.0, 5.0]])
    >>> seg["cost_to_go"].squeeze(-1).tolist(), seg["mask"].squeeze(-1).tolist()
    ([[2.0, 2.0], [1.0, 0.0], [1.0, 1.0]], [[True, True], [True, False], [True, True]])
    >>> seg["timestep"].squeeze(-1).tolist()
    [[0, 1], [2, 0], [0, 1]]
    >>> rb.sample().batch_size
    torch.Size([3, 2])
"""
from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler

from torchrl_cpf.utils.argument_checks import check_positive_int

__all__ = ["trajectory_segment_buffer", "episode_returns_to_go", "SEGMENT_KEYS"]

#: The entries of a sampled segment.
SEGMENT_KEYS = (
    "observation", "action", ("next", "reward"), ("next", "cost"), "reward_to_go", "cost_to_go",
    "timestep", "mask",
)
_REQUIRED = ("observation", "action", ("next", "reward"), ("next", "cost"), ("next", "done"))


def episode_returns_to_go(values: torch.Tensor, episode_end: torch.Tensor) -> torch.Tensor:
    """Undiscounted sums ``sum_{j=i}^{end(i)} values[j]`` (float64) for every row ``i``.

    Args:
        values: ``[N]`` per-step rewards or costs.
        episode_end: ``[N]`` int64, the last row of each row's episode.

    Examples:
        >>> import torch
        >>> from torchrl_cpf.data.trajectory_segments import episode_returns_to_go
        >>> episode_returns_to_go(torch.tensor([1., 2., 3., 4.]), torch.tensor([1, 1, 3, 3]))
        tensor([3., 2., 7., 4.], dtype=torch.float64)
    """
    values = values.to(torch.float64)
    prefix = torch.cumsum(values, 0)
    return prefix[episode_end] - prefix + values


class _GatherSegments:
    """Buffer transform: start rows ``[B]`` -> the segments ``[B, K]`` (see the module)."""

    def __init__(self, table: TensorDict, context_length: int) -> None:
        self.table = table
        self.context_length = context_length

    def __call__(self, items: TensorDictBase) -> TensorDictBase:
        start = items.get("segment_start").reshape(-1)
        offsets = torch.arange(self.context_length, device=start.device)
        rows = start.unsqueeze(-1) + offsets  # [B, K]
        end = self.table.get("episode_end")[start].unsqueeze(-1)
        mask = rows <= end
        rows = torch.where(mask, rows, start.unsqueeze(-1))
        segment = self.table.exclude("episode_end")[rows]  # [B, K]
        padded = ~mask
        if bool(padded.any()):
            segment = segment.apply(
                lambda v: v.masked_fill(padded.reshape(*padded.shape, *([1] * (v.ndim - 2))), 0)
            )
        segment.set("mask", mask.unsqueeze(-1))
        segment.set("segment_start", start.unsqueeze(-1).expand_as(rows).clone())
        return segment


class _FixedWeightSampler(Sampler):
    """Draws storage indices with replacement, with probabilities proportional to fixed weights.

    (TorchRL's ``PrioritizedSampler`` needs its C++ segment tree, absent from CPU-only wheels;
    the weights here never change, so an inverse-CDF draw on their cumulative sum suffices.)
    """

    def __init__(self, weights: torch.Tensor) -> None:
        super().__init__()
        cumulative = torch.cumsum(weights.to(torch.float64), 0)
        self._cumulative = cumulative / cumulative[-1]

    def sample(self, storage: Any, batch_size: int) -> tuple[torch.Tensor, dict]:
        if len(storage) != self._cumulative.shape[0]:
            raise RuntimeError(
                f"the storage holds {len(storage)} items but {self._cumulative.shape[0]} weights "
                "were given"
            )
        draws = torch.rand(batch_size, dtype=torch.float64)
        index = torch.searchsorted(self._cumulative, draws, right=True)
        return index.clamp(max=self._cumulative.shape[0] - 1), {}

    def _empty(self) -> None:
        pass

    def dumps(self, path: Any) -> None:  # the weights are rebuilt from the data
        pass

    def loads(self, path: Any) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        return


def _as_tensordict(data: Any) -> TensorDictBase:
    if isinstance(data, ReplayBuffer):
        data = data[:]
    if not isinstance(data, TensorDictBase):
        raise TypeError(
            f"data must be a TensorDict or a replay buffer of transitions, got {type(data).__name__}"
        )
    if data.batch_dims != 1:
        raise ValueError(
            f"data must have one batch dimension (transitions end to end), got batch size "
            f"{tuple(data.batch_size)}"
        )
    if data.batch_size[0] == 0:
        raise ValueError("data has no transitions (batch size 0)")
    return data


def trajectory_segment_buffer(
    data: TensorDictBase | ReplayBuffer,
    context_length: int,
    *,
    batch_size: int | None = None,
    cost_weighting: float | None = None,
) -> TensorDictReplayBuffer:
    """A replay buffer of the length-``context_length`` segments of ``data``.

    Args:
        data: transitions end to end (a TensorDict with batch ``[N]``, or a replay buffer such
            as :func:`~torchrl_cpf.data.dsrl_hdf5.read_dsrl_hdf5` returns) with
            ``"observation"``, ``"action"``, ``("next", "reward")``, ``("next", "cost")`` and
            ``("next", "done")``, each ``[N, width]``.
        context_length: ``K``, the segment length.

    Keyword Args:
        batch_size: segments per ``sample()`` (``None``: give it to ``sample``).
        cost_weighting: ``None`` (uniform over segments) or OSRL's ``cost_sample`` offset
            ``c``: episodes drawn with probability proportional to ``max(0, c - C_episode)``.

    Returns:
        a :class:`~torchrl.data.TensorDictReplayBuffer` of ``N`` segments (see the module).

    Raises:
        TypeError: ``data`` of the wrong type.
        ValueError: ``context_length < 1``, a missing entry, rows or widths that disagree,
            ``cost_weighting`` not a finite number or giving every episode weight 0.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_cpf.data.trajectory_segments import trajectory_segment_buffer
        >>> data = TensorDict({"observation": torch.zeros(4, 1), "action": torch.zeros(4, 1),
        ...     ("next", "reward"): torch.ones(4, 1),
        ...     ("next", "cost"): torch.tensor([[1.], [0.], [0.], [0.]]),
        ...     ("next", "done"): torch.tensor([[False], [True], [False], [True]])}, [4])
        >>> rb = trajectory_segment_buffer(data, 2, batch_size=1000, cost_weighting=1.0)
        >>> sorted(set(rb.sample()["segment_start"][:, 0].tolist()))   # episode 0 has C = 1
        [2, 3]
    """
    context_length = check_positive_int("context_length", context_length)
    if batch_size is not None:
        check_positive_int("batch_size", batch_size)
    data = _as_tensordict(data)
    n = data.batch_size[0]
    for key in _REQUIRED:
        value = data.get(key, None)
        if value is None:
            raise ValueError(f"data lacks the entry {key!r}; segments need {list(_REQUIRED)}")
        if value.ndim != 2:
            raise ValueError(f"{key!r} must have shape [N, width], got {tuple(value.shape)}")
    for key in (("next", "reward"), ("next", "cost"), ("next", "done")):
        if data.get(key).shape[-1] != 1:
            raise ValueError(f"{key!r} must have shape [N, 1], got {tuple(data.get(key).shape)}")

    done = data.get(("next", "done")).reshape(n).bool().clone()
    done[-1] = True  # the last episode ends with the data
    ends = torch.nonzero(done).squeeze(-1)
    episode = torch.cumsum(done.long(), 0) - done.long()  # episode index of each row
    episode_end = ends[episode]
    starts = torch.cat([ends.new_zeros(1), ends[:-1] + 1])
    timestep = torch.arange(n) - starts[episode]
    reward = data.get(("next", "reward")).reshape(n)
    cost = data.get(("next", "cost")).reshape(n)
    table = TensorDict(
        {
            "observation": data.get("observation").to(torch.float32),
            "action": data.get("action").to(torch.float32),
            ("next", "reward"): reward.unsqueeze(-1).to(torch.float32),
            ("next", "cost"): cost.unsqueeze(-1).to(torch.float32),
            "reward_to_go": episode_returns_to_go(reward, episode_end).to(torch.float32).unsqueeze(-1),
            "cost_to_go": episode_returns_to_go(cost, episode_end).to(torch.float32).unsqueeze(-1),
            "timestep": timestep.unsqueeze(-1),
            "episode_end": episode_end,
        },
        batch_size=[n],
    )
    if cost_weighting is None:
        sampler = RandomSampler()
    else:
        if (isinstance(cost_weighting, bool) or not isinstance(cost_weighting, (int, float))
                or not math.isfinite(cost_weighting)):
            raise ValueError(f"cost_weighting must be a finite number or None, got {cost_weighting!r}")
        episode_cost = episode_returns_to_go(cost, episode_end)[starts]
        weight = (float(cost_weighting) - episode_cost).clamp(min=0.0)
        if not bool((weight > 0).any()):
            raise ValueError(
                f"cost_weighting={cost_weighting} gives every episode weight 0 (the lowest "
                f"episode cost is {float(episode_cost.min())}); raise it or pass None"
            )
        lengths = (ends - starts + 1).to(torch.float64)
        priority = (weight / lengths)[episode]
        sampler = _FixedWeightSampler(priority)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(n),
        sampler=sampler,
        batch_size=batch_size,
        transform=_GatherSegments(table, context_length),
    )
    buffer.extend(TensorDict({"segment_start": torch.arange(n)}, batch_size=[n]))
    return buffer
