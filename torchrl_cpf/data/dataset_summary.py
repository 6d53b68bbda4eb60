"""Per-episode reward and cost returns of an offline dataset.

Transitions are laid end to end, as in DSRL's files; an episode ends at a row whose
``("next", "done")`` is set (DSRL: ``terminals | timeouts``), exactly as DSRL splits its
trajectories. Rows after the last such row belong to no complete episode: they are counted in
``n_trailing_steps`` and left out of the per-episode statistics.

Two episode costs are reported: ``episode_costs``, the number of unsafe steps (the sum of the
binary ``("next", "cost")`` the library learns from) and ``episode_costs_raw``, the sum of the
stored cost (``("next", "cost_raw")`` where a buffer keeps it, the file's ``costs`` for a
path; equal to the binary one when no raw cost is kept).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cpf.data.dataset_summary import dataset_summary
    >>> td = TensorDict({
    ...     ("next", "reward"): torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0]).unsqueeze(-1),
    ...     ("next", "cost"): torch.tensor([0.0, 1.0, 1.0, 0.0, 1.0]).unsqueeze(-1),
    ...     ("next", "done"): torch.tensor([False, True, False, True, False]).unsqueeze(-1),
    ... }, batch_size=[5])
    >>> s = dataset_summary(td)
    >>> s.n_episodes, s.episode_rewards.tolist(), s.episode_costs.tolist(), s.n_trailing_steps
    (2, [3.0, 7.0], [1.0, 1.0], 1)
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Iterator

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer

from torchrl_cpf.data.dsrl_hdf5 import DEFAULT_CHUNK_SIZE, iter_dsrl_hdf5_chunks
from torchrl_cpf.utils.argument_checks import check_positive_int

__all__ = ["DatasetSummary", "dataset_summary"]


@dataclass(frozen=True)
class DatasetSummary:
    """Episode statistics of a dataset (see the module docstring).

    Attributes:
        n_transitions: rows in the dataset.
        episode_rewards: float64 ``[n_episodes]``, the reward return of each complete episode.
        episode_costs: float64 ``[n_episodes]``, unsafe steps per episode (binary cost summed).
        episode_costs_raw: float64 ``[n_episodes]``, the stored cost summed.
        episode_lengths: int64 ``[n_episodes]``.
        n_trailing_steps: rows after the last episode end.

    Examples:
        >>> import torch
        >>> from torchrl_cpf.data.dataset_summary import DatasetSummary
        >>> s = DatasetSummary(3, torch.tensor([1.0]).double(), torch.tensor([0.0]).double(),
        ...                    torch.tensor([0.0]).double(), torch.tensor([3]), 0)
        >>> s.as_dict()["reward_mean"], s.n_episodes
        (1.0, 1)
    """

    n_transitions: int
    episode_rewards: torch.Tensor
    episode_costs: torch.Tensor
    episode_costs_raw: torch.Tensor
    episode_lengths: torch.Tensor
    n_trailing_steps: int

    @property
    def n_episodes(self) -> int:
        """Number of complete episodes."""
        return int(self.episode_rewards.numel())

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly counts and min/mean/max of episode reward, cost and length.

        Statistics are ``None`` when there is no complete episode.
        """
        out: dict[str, Any] = {
            "n_transitions": self.n_transitions,
            "n_episodes": self.n_episodes,
            "n_trailing_steps": self.n_trailing_steps,
        }
        stats = {
            "reward": self.episode_rewards,
            "cost": self.episode_costs,
            "cost_raw": self.episode_costs_raw,
            "length": self.episode_lengths.double(),
        }
        for name, values in stats.items():
            empty = values.numel() == 0
            out[f"{name}_min"] = None if empty else float(values.min())
            out[f"{name}_mean"] = None if empty else float(values.mean())
            out[f"{name}_max"] = None if empty else float(values.max())
        return out


def _chunks(
    source: str | os.PathLike | TensorDictBase | ReplayBuffer, chunk_size: int
) -> Iterator[TensorDictBase]:
    if isinstance(source, (str, os.PathLike)):
        yield from iter_dsrl_hdf5_chunks(
            source, chunk_size=chunk_size, columns=("rewards", "costs", "terminals", "timeouts")
        )
        return
    if isinstance(source, ReplayBuffer):
        storage = source.storage
        n = len(storage)
        get = lambda a, b: storage[a:b]  # noqa: E731
    elif isinstance(source, TensorDictBase):
        flat = source.reshape(-1) if source.batch_dims != 1 else source
        n = flat.batch_size[0]
        get = lambda a, b: flat[a:b]  # noqa: E731
    else:
        raise TypeError(
            "source must be a DSRL HDF5 path, a TensorDict or a TorchRL ReplayBuffer, "
            f"got {type(source).__name__}"
        )
    for start in range(0, n, chunk_size):
        yield get(start, min(start + chunk_size, n))


def _column(td: TensorDictBase, key: tuple[str, str], n: int) -> torch.Tensor:
    value = td.get(key)
    if value.numel() != n:
        raise ValueError(
            f"{key!r} must have one entry per transition, got shape {list(value.shape)}"
        )
    return value.reshape(n)


def dataset_summary(
    source: str | os.PathLike | TensorDictBase | ReplayBuffer,
    *,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> DatasetSummary:
    """Split ``source`` into episodes and return their reward and cost returns.

    ``source`` is a DSRL HDF5 path (only its reward, cost and flag columns are read), a
    TensorDict (flattened row-major) or a replay buffer (in storage order). It needs
    ``("next", "reward")``, ``("next", "cost")`` and ``("next", "done")`` (or
    ``("next", "terminated")``/``("next", "truncated")``); memory is bounded by ``chunk_size``.

    Raises:
        TypeError: an unsupported ``source``.
        ValueError: ``chunk_size`` not a positive int; a missing key (named); any error of
            :func:`~torchrl_cpf.data.dsrl_hdf5.read_dsrl_hdf5` for a path.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_cpf.data.dataset_summary import dataset_summary
        >>> td = TensorDict({("next", "reward"): torch.ones(2, 3, 1),
        ...     ("next", "cost"): torch.zeros(2, 3, 1),
        ...     ("next", "terminated"): torch.zeros(2, 3, 1, dtype=torch.bool),
        ...     ("next", "truncated"): torch.tensor([0, 0, 1]).bool().expand(2, 3)[..., None]},
        ...     [2, 3])
        >>> dataset_summary(td).episode_lengths.tolist()
        [3, 3]
    """
    check_positive_int("chunk_size", chunk_size)
    rewards, costs, costs_raw, lengths = [], [], [], []
    carry = torch.zeros(3, dtype=torch.float64)  # reward, cost, raw cost of the open episode
    carry_length = 0
    n_total = 0
    for chunk in _chunks(source, chunk_size):
        n = chunk.batch_size[0] if chunk.batch_dims else 1
        if n == 0:
            continue
        keys = chunk.keys(include_nested=True)
        for required in (("next", "reward"), ("next", "cost")):
            if required not in keys:
                raise ValueError(f"dataset_summary needs {required!r}, which the data lacks")
        if ("next", "done") in keys:
            done = _column(chunk, ("next", "done"), n).bool()
        elif ("next", "terminated") in keys:
            done = _column(chunk, ("next", "terminated"), n).bool()
            if ("next", "truncated") in keys:
                done = done | _column(chunk, ("next", "truncated"), n).bool()
        else:
            raise ValueError(
                "dataset_summary needs ('next', 'done') or ('next', 'terminated'), "
                "which the data lacks"
            )
        cost = _column(chunk, ("next", "cost"), n).double()
        raw_key = ("next", "cost_raw") if ("next", "cost_raw") in keys else ("next", "cost")
        values = torch.stack(
            [
                _column(chunk, ("next", "reward"), n).double(),
                (cost > 0).double(),
                _column(chunk, raw_key, n).double(),
            ],
            dim=-1,
        )
        # Row i belongs to segment #(episode ends before i); the last segment stays open.
        done_long = done.long()
        segment = torch.cumsum(done_long, 0) - done_long
        n_ends = int(done_long.sum())
        sums = torch.zeros(n_ends + 1, 3, dtype=torch.float64).index_add_(0, segment, values)
        counts = torch.bincount(segment, minlength=n_ends + 1)
        sums[0] += carry
        counts[0] += carry_length
        if n_ends:
            rewards.append(sums[:n_ends, 0])
            costs.append(sums[:n_ends, 1])
            costs_raw.append(sums[:n_ends, 2])
            lengths.append(counts[:n_ends])
        carry, carry_length = sums[n_ends], int(counts[n_ends])
        n_total += n

    def cat(parts: list[torch.Tensor], dtype: torch.dtype) -> torch.Tensor:
        return torch.cat(parts) if parts else torch.zeros(0, dtype=dtype)

    return DatasetSummary(
        n_transitions=n_total,
        episode_rewards=cat(rewards, torch.float64),
        episode_costs=cat(costs, torch.float64),
        episode_costs_raw=cat(costs_raw, torch.float64),
        episode_lengths=cat(lengths, torch.int64),
        n_trailing_steps=carry_length,
    )
