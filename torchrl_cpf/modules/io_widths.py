"""Observation/action widths recorded in a module's state_dict, checked on load and against envs."""
from __future__ import annotations

from typing import Any

import torch
from torch import nn

IO_WIDTHS_BUFFER = "io_widths"


def check_io_widths(
    expected: tuple[int, int], observation_dim: int, action_dim: int, what: str
) -> None:
    """Raises ``ValueError`` naming both widths when ``(observation_dim, action_dim)`` differ.

    Examples:
        >>> check_io_widths((60, 2), 60, 2, "BEARActor")
        >>> try:
        ...     check_io_widths((60, 2), 72, 2, "BEARActor")
        ... except ValueError as err:
        ...     print(err)
        BEARActor was built for observation width 60 and action width 2, got observation width 72 and action width 2
    """
    for name, value in (("observation_dim", observation_dim), ("action_dim", action_dim)):
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{name} must be an int, got {value!r}")
    exp_obs, exp_act = expected
    if (exp_obs, exp_act) != (observation_dim, action_dim):
        raise ValueError(
            f"{what} was built for observation width {exp_obs} and action width {exp_act}, "
            f"got observation width {observation_dim} and action width {action_dim}"
        )


def register_io_widths(module: nn.Module, observation_dim: int, action_dim: int) -> None:
    """Stores ``[observation_dim, action_dim]`` as the buffer ``io_widths`` and checks it on load.

    Loading a state_dict whose ``io_widths`` differ (a checkpoint trained on another task or
    robot) raises a ``ValueError`` naming the checkpoint's and the module's widths, instead of
    PyTorch's size-mismatch message deep inside some layer.

    Examples:
        >>> a, b = nn.Linear(3, 2), nn.Linear(4, 2)
        >>> register_io_widths(a, 3, 2); register_io_widths(b, 4, 2)
        >>> try:
        ...     b.load_state_dict(a.state_dict())
        ... except ValueError as err:
        ...     print(err)
        checkpoint has observation width 3 and action width 2 but this Linear expects observation width 4 and action width 2 (was it trained on another task or robot?)
    """
    module.register_buffer(
        IO_WIDTHS_BUFFER, torch.tensor([observation_dim, action_dim], dtype=torch.int64)
    )
    module.register_load_state_dict_pre_hook(_check_io_widths_on_load)


def _check_io_widths_on_load(
    module: nn.Module, state_dict: dict[str, Any], prefix: str, *args: Any
) -> None:
    key = prefix + IO_WIDTHS_BUFFER
    if key not in state_dict:
        return
    theirs = [int(v) for v in torch.as_tensor(state_dict[key]).flatten().tolist()]
    ours = [int(v) for v in getattr(module, IO_WIDTHS_BUFFER).tolist()]
    if len(theirs) != 2:
        raise ValueError(
            f"checkpoint entry {key!r} must hold [observation width, action width], "
            f"got {theirs}"
        )
    if theirs != ours:
        raise ValueError(
            f"checkpoint has observation width {theirs[0]} and action width {theirs[1]} but "
            f"this {type(module).__name__} expects observation width {ours[0]} and action "
            f"width {ours[1]} (was it trained on another task or robot?)"
        )


def check_input_width(x: torch.Tensor, width: int, name: str, what: str) -> None:
    """Raises ``ValueError`` when the last dimension of ``x`` (the input ``name``) is not ``width``.

    Examples:
        >>> check_input_width(torch.zeros(5, 3), 3, "observation", "critic")
        >>> try:
        ...     check_input_width(torch.zeros(5, 4), 3, "observation", "critic")
        ... except ValueError as err:
        ...     print(err)
        observation has width 4, this critic expects 3
    """
    if x.shape[-1] != width:
        raise ValueError(f"{name} has width {x.shape[-1]}, this {what} expects {width}")
