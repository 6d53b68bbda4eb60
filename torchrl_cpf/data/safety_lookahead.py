r"""Multi-step safety targets: the closest reading over the next ``k`` steps of an episode.

The one-step target ``o_h(s_{t+1})`` says nothing about momentum: measured on PointGoal1, a Point
robot driving at the dataset's speeds needs about ten steps (0.04 lidar closeness, 0.12 m) to
stop, so a filter that rejects an action only once the *next* step would cross the threshold
has already committed the robot to entering the hazard. :func:`lookahead_next_observation`
replaces the safety components of ``("next", "observation")`` by their maximum over the steps
``t + 1, ..., t + k`` of the same episode (fewer at the episode's end):

    o_h^{(k)}(t) = max_{1 <= j <= k, t + j in the episode} o_h(s_{t+j})

Trained on it (``SafetyMarginLoss`` with ``next_observation`` set to the new entry), the
estimator predicts how close the robot will get within ``k`` steps when it takes ``a`` now and
then behaves as the data does. The calibration is unchanged: it still bounds
``P(c_{t+1} = 1 | accepted)`` on the dataset, for any score.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cpf.data.safety_lookahead import lookahead_next_observation
    >>> nxt = torch.tensor([[0.1], [0.5], [0.2], [0.9], [0.3]])
    >>> done = torch.tensor([[False], [False], [True], [False], [True]])  # episodes 0-2, 3-4
    >>> data = TensorDict({"next": {"observation": nxt, "done": done}}, [5])
    >>> [round(x, 3) for x in lookahead_next_observation(data, horizon=2, indices=[0])[:, 0].tolist()]
    [0.5, 0.5, 0.2, 0.9, 0.3]
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["lookahead_next_observation"]


def lookahead_next_observation(
    data: TensorDictBase,
    horizon: int,
    indices: Sequence[int] | torch.Tensor,
    *,
    next_observation_key: NestedKey = ("next", "observation"),
    done_key: NestedKey = ("next", "done"),
    observation_key: NestedKey | None = "observation",
) -> torch.Tensor:
    """``("next", "observation")`` with the entries ``indices`` replaced by their maximum over
    the next ``horizon`` steps of the same episode (module docstring).

    Args:
        data: transitions ``[N]`` stored in time order, episode after episode, with
            ``done_key`` set at the last step of each episode. Where ``data`` also holds
            ``observation_key``, an episode also ends where the next observation is not the
            following row's observation (a file whose ``timeouts`` are not set at the episodes'
            ends would otherwise run one episode's lookahead into the next); ``None`` uses the
            done flags alone.
        horizon: ``k >= 1`` (``1`` returns the next observation unchanged).
        indices: the safety components (e.g. ``ObservationLayout.indices("hazards_lidar")``).

    Returns:
        A new ``[N, obs_dim]`` tensor.

    Raises:
        ValueError: ``horizon`` is not a positive int, ``data`` is not one-dimensional, or
            ``indices`` fall outside the observation.
    """
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be a positive int, got {horizon!r}")
    if data.batch_dims != 1:
        raise ValueError(
            f"lookahead_next_observation needs a flat [N] batch of transitions in time order, "
            f"got batch size {tuple(data.batch_size)}"
        )
    nxt = data.get(next_observation_key)
    index = torch.as_tensor(indices, dtype=torch.long)
    if index.numel() == 0 or bool(((index < 0) | (index >= nxt.shape[-1])).any()):
        raise ValueError(
            f"indices must lie in [0, {nxt.shape[-1]}), got {index.tolist()}"
        )
    last = data.get(done_key).reshape(-1).bool().clone()
    if observation_key is not None and observation_key in data.keys(include_nested=True):
        # a break in the chain s'_t == s_{t+1} ends an episode whether or not it is flagged
        last[:-1] |= (nxt[:-1] != data.get(observation_key)[1:]).any(-1)
    # Episode id of every step: a new episode starts after each last step.
    episode = torch.cumsum(last.long(), 0) - last.long()
    safety = nxt[:, index]
    best = safety.clone()
    n = safety.shape[0]
    for shift in range(1, min(horizon, n)):
        same = episode[shift:] == episode[:-shift]
        ahead = torch.where(same.unsqueeze(-1), safety[shift:], best[:-shift])
        best[:-shift] = torch.maximum(best[:-shift], ahead)
    out = nxt.clone()
    out[:, index] = best
    return out
