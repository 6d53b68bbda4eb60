"""A ``SerialEnv`` step that hands each sub-env only the keys it reads.

TorchRL's ``SerialEnv._step`` copies the whole input tensordict and splits every key of it
across the sub-envs, though they read only the env's input keys (the actions and any state
keys). A filtered policy writes a dozen diagnostics next to its action (``("cpf", ...)``,
``loc``, ``scale``, the fallback action), and splitting them cost about 0.4 ms of a 6 ms
10-env PointGoal1 step on this project's 2-core CPU (6.39 against 6.01 ms, measured in
session 27 with the filtered policy's keys). :class:`SubEnvInputSelection` selects the
input keys first; a partial step (a ``"_step"`` mask, whose placeholders copy the previous
step's other keys) goes through unchanged. The step's outputs are the same: the sub-envs
never read the other keys.

Examples:
    >>> import torch
    >>> from torchrl_cpf.envs.make_env import make_env
    >>> env = make_env("PointGoal1", seed=0, num_envs=2)
    >>> td = env.reset()
    >>> td["action"] = torch.zeros(2, 2)
    >>> td["diagnostic"] = torch.ones(2, 1)  # a policy output the sub-envs never read
    >>> out = env.step(td)
    >>> out["next", "observation"].shape, bool((out["diagnostic"] == 1).all())
    (torch.Size([2, 60]), True)
    >>> env.close()
"""
from __future__ import annotations

from tensordict import TensorDictBase

__all__ = ["SubEnvInputSelection"]


class SubEnvInputSelection:
    """Mixin for a ``SerialEnv``: ``_step`` passes on only ``_env_input_keys``."""

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if "_step" not in tensordict.keys():
            tensordict = tensordict.select(*self._env_input_keys, strict=False)
        return super()._step(tensordict)
