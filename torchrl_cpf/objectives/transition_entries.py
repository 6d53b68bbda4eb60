"""Read a batch of transitions from a tensordict with the width and batch-shape checks every
offline loss needs, flattened to ``[N, width]``.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cpf.objectives.transition_entries import read_transition_entries
    >>> td = TensorDict({"observation": torch.zeros(4, 3, 5),
    ...                  ("next", "reward"): torch.zeros(4, 3, 1)}, [4, 3])
    >>> out = read_transition_entries(
    ...     td, {"observation": ("observation", 5), "reward": (("next", "reward"), 1)}, "MyLoss")
    >>> out["observation"].shape, out["reward"].shape
    (torch.Size([12, 5]), torch.Size([12, 1]))
    >>> read_transition_entries(td, {"observation": ("observation", 4)}, "MyLoss")
    Traceback (most recent call last):
    ...
    ValueError: 'observation' has shape (4, 3, 5); MyLoss expects a trailing width of 4
"""
from __future__ import annotations

from collections.abc import Mapping

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor


def read_transition_entries(
    tensordict: TensorDictBase,
    entries: Mapping[str, tuple[NestedKey, int]],
    owner: str,
) -> dict[str, Tensor]:
    """``{name: tensordict[key].reshape(-1, width)}`` for ``entries = {name: (key, width)}``.

    Raises ``KeyError`` for a missing entry and ``ValueError`` for a wrong trailing width or a
    batch shape that differs from the first entry's (named in the message).
    """
    first_key, batch, out = None, None, {}
    for name, (key, width) in entries.items():
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"{owner} needs the entry {key!r} ({name})")
        if value.dim() == 0 or value.shape[-1] != width:
            raise ValueError(
                f"{key!r} has shape {tuple(value.shape)}; {owner} expects a trailing width of "
                f"{width}"
            )
        if batch is None:
            first_key, batch = key, value.shape[:-1]
        elif value.shape[:-1] != batch:
            raise ValueError(
                f"{key!r} has batch shape {tuple(value.shape[:-1])}, expected {tuple(batch)} "
                f"(the batch shape of {first_key!r})"
            )
        out[name] = value.reshape(-1, width)
    return out
