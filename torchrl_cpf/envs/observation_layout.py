"""Named slices of a flat Safety-Gymnasium observation vector.

Examples:
    >>> from torchrl_cpf.envs.observation_layout import ObservationLayout
    >>> layout = ObservationLayout({"goal_lidar": slice(0, 16), "hazards_lidar": slice(16, 32)})
    >>> layout.indices(["hazards_lidar"])[:3].tolist()
    [16, 17, 18]
    >>> layout.width
    32
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch


class ObservationLayout(Mapping):
    """An ordered mapping ``name -> slice`` over a flat observation.

    Args:
        slices: ``{name: slice(start, stop)}``; slices must be contiguous, non-overlapping and
            together cover ``[0, width)``.
    """

    def __init__(self, slices: Mapping[str, slice]) -> None:
        if not slices:
            raise ValueError("ObservationLayout needs at least one named component, got none")
        ordered = sorted(slices.items(), key=lambda item: item[1].start)
        position = 0
        for name, sl in ordered:
            if sl.start != position or sl.stop <= sl.start or sl.step not in (None, 1):
                raise ValueError(
                    f"component {name!r} has slice {sl}; expected a contiguous slice starting at "
                    f"{position} (components must tile the observation without gaps or overlap)"
                )
            position = sl.stop
        self._slices = dict(ordered)
        self.width = position

    @classmethod
    def from_safety_gymnasium(cls, builder: Any) -> "ObservationLayout":
        """Read the layout from a Safety-Gymnasium env (``Builder`` or a wrapper of one).

        Each component of the env's dict observation space is flattened alone with gymnasium's
        own ``flatten`` (the function the env uses), so the slices are where the env puts them.
        """
        import gymnasium

        task = builder.unwrapped.task
        space = task.obs_info.obs_space_dict
        probe = {key: np.zeros(sub.shape) for key, sub in space.spaces.items()}
        slices = {}
        for key in space.spaces:
            probe[key] = np.ones(space[key].shape)
            flat = np.flatnonzero(gymnasium.spaces.utils.flatten(space, probe))
            probe[key] = np.zeros(space[key].shape)
            slices[key] = slice(int(flat[0]), int(flat[-1]) + 1)
            if len(flat) != flat[-1] - flat[0] + 1:
                raise RuntimeError(f"component {key!r} is not contiguous in the flat observation")
        return cls(slices)

    def __getitem__(self, name: str) -> slice:
        try:
            return self._slices[name]
        except KeyError:
            raise KeyError(
                f"no observation component named {name!r}; this layout has {list(self._slices)}"
            ) from None

    def __iter__(self):  # noqa: ANN204
        return iter(self._slices)

    def __len__(self) -> int:
        return len(self._slices)

    def indices(self, names: Sequence[str] | str) -> torch.Tensor:
        """The flat observation indices of the named components, in the order given."""
        if isinstance(names, str):
            names = [names]
        return torch.cat([torch.arange(self[n].start, self[n].stop) for n in names])

    def select(self, observation: torch.Tensor, name: str) -> torch.Tensor:
        """``observation[..., slice_of(name)]``."""
        if observation.shape[-1] != self.width:
            raise ValueError(
                f"observation has width {observation.shape[-1]}, this layout expects {self.width}"
            )
        return observation[..., self[name]]

    def __repr__(self) -> str:
        body = ", ".join(f"{k}={v.start}:{v.stop}" for k, v in self._slices.items())
        return f"ObservationLayout({body})"
