"""Keep the steps of every episode of a batched evaluation, episode by episode.

:class:`EpisodeRecorder` is a ``step_callback`` for
:func:`~torchrl_cpf.evaluation.evaluate_policy.evaluate_policy`: at every step it keeps the
requested entries of the stepped tensordict (one copy of a ``[B]`` slice), and
:meth:`EpisodeRecorder.episodes` cuts each row's steps at the ends that ``evaluate_policy``
reported (done, or cut at ``max_steps``) into one ``[T]`` tensordict per episode, labelled with
the same ``(env_index, episode_in_env)`` as :class:`EpisodeResults`, so the kept episodes of an
evaluation are exactly :meth:`EpisodeRecorder.kept` of them. Episodes still running when the
evaluation stops (rows past their quota) are not returned.

Examples:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
    >>> from torchrl_cpf.evaluation.evaluate_policy import evaluate_policy
    >>> from torchrl_cpf.evaluation.episode_recorder import EpisodeRecorder
    >>> env = ToyNavigationEnv(num_envs=2, horizon=5, seed=0)
    >>> right = TensorDictModule(lambda obs: torch.ones(*obs.shape[:-1], 2),
    ...                          in_keys=["observation"], out_keys=["action"])
    >>> recorder = EpisodeRecorder(["observation", "action", ("next", "cost")])
    >>> results = evaluate_policy(env, right, 3, seed=0, progress=False, step_callback=recorder)
    >>> [(e, i, td.batch_size[0]) for e, i, td in recorder.kept(results)]
    [(0, 0, 5), (0, 1, 5), (1, 0, 5)]
    >>> float(sum(td["next", "cost"].sum() for *_, td in recorder.kept(results))) == float(
    ...     results.cost_return.sum())
    True
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["EpisodeRecorder"]


class EpisodeRecorder:
    """Record ``keys`` of every step, split into episodes (module docstring).

    Args:
        keys: entries to keep (``"observation"``, ``"action"``, ``("next", "cost")``,
            ``("cpf", "infeasible")``, ...); a key missing from a step raises ``KeyError``
            naming the keys the step has.
    """

    def __init__(self, keys: Sequence[NestedKey]) -> None:
        keys = list(keys)
        if not keys:
            raise ValueError("EpisodeRecorder needs at least one key to record")
        self.keys = keys
        self._steps: list[TensorDictBase] = []
        self._ended: list[torch.Tensor] = []

    def __call__(self, tensordict: TensorDictBase, ended: torch.Tensor) -> None:
        batch = max(1, tensordict.batch_size.numel())
        missing = [k for k in self.keys if k not in tensordict.keys(True, True)]
        if missing:
            raise KeyError(f"EpisodeRecorder: the step has no {missing}; it has "
                           f"{sorted(map(str, tensordict.keys(True, True)))}")
        step = tensordict.select(*self.keys).reshape(batch).clone()
        if ended.numel() != batch:
            raise ValueError(f"EpisodeRecorder: `ended` has {ended.numel()} entries for a batch "
                             f"of {batch} rows")
        self._steps.append(step)
        self._ended.append(ended.reshape(batch).to(torch.bool).cpu())

    def episodes(self) -> list[tuple[int, int, TensorDictBase]]:
        """``(env_index, episode_in_env, steps [T])`` of every finished episode, by row, then
        episode."""
        if not self._steps:
            return []
        steps = torch.stack(self._steps, 0)  # [S, B]
        ended = torch.stack(self._ended, 0)  # [S, B]
        out = []
        for row in range(ended.shape[1]):
            start, index = 0, 0
            for stop in (ended[:, row].nonzero().squeeze(-1) + 1).tolist():
                out.append((row, index, steps[start:stop, row]))
                start, index = stop, index + 1
        return out

    def kept(self, results) -> list[tuple[int, int, TensorDictBase]]:  # noqa: ANN001
        """The :meth:`episodes` that ``results`` (the evaluation's ``EpisodeResults``) kept, in
        its order; ``ValueError`` if one of them was not recorded or has another length (e.g.
        a recorder reused for a second evaluation: use one recorder per evaluation)."""
        recorded = {(e, i): td for e, i, td in self.episodes()}
        out = []
        for e, i, length in zip(results.env_index.tolist(), results.episode_in_env.tolist(),
                                results.length.tolist()):
            steps = recorded.get((e, i))
            if steps is None or steps.batch_size[0] != length:
                raise ValueError(
                    f"EpisodeRecorder: episode {i} of env {e} ({length} steps) was not recorded"
                    + ("" if steps is None else f" (recorded: {steps.batch_size[0]} steps)")
                    + ": was this recorder that evaluation's step_callback, and only its?")
            out.append((e, i, steps))
        return out
