"""Evaluate a (filtered) policy over several episodes at once on a batched TorchRL environment.

:func:`evaluate_policy` keeps the ``B`` environments of a batched env (a ``ParallelEnv`` of ``B``
workers, a ``SerialEnv``, a natively batched env such as
:class:`~torchrl_cpf.envs.toy_navigation_env.ToyNavigationEnv`, or an unbatched env, ``B = 1``)
busy until ``num_episodes`` episodes are complete, and returns one record per episode in
:class:`EpisodeResults`: reward return, cost return (the sum of ``("next", "cost")``), length, and
the per-episode means of the filter's diagnostics when the rollout carries them.

How episodes are chosen. Environment ``i`` (in the flattened batch) is given a quota of
``num_episodes // B`` episodes, plus one for the first ``num_episodes % B`` environments, and the
first ``quota_i`` episodes it *starts* are the ones kept. Keeping instead the first
``num_episodes`` episodes to *finish* would favour short episodes (an episode that ends early,
e.g. on termination, would be over-represented); with per-environment quotas the kept set does not
depend on episode lengths. An environment that has met its quota keeps stepping (a batched env
steps all its rows together) and its extra episodes are discarded. Safety-Gymnasium Goal episodes
all last exactly 1000 steps, so with ``B`` dividing ``num_episodes`` nothing is wasted.

Episodes longer than ``max_steps`` are cut at ``max_steps`` steps (recorded with
``cut_at_max_steps`` set) and that environment row is reset, exactly as a truncation.

Exploration. The paper's deployed policy *samples* from the base policy renormalised over the
predicted-safe candidates (eq. 3), so the default is ``ExplorationType.RANDOM``;
``ExplorationType.DETERMINISTIC`` evaluates the filter's highest-mass safe candidate instead.
Everything runs under ``torch.no_grad()``.

Diagnostics, per episode, each ``None`` when its key never appears in the rollout:

* ``accept_rate``: mean of ``("cpf", "accept_rate")`` (fraction of candidates predicted safe)
  over the episode's steps where it is finite. :class:`~torchrl_cpf.modules.cpf_filter.CPFFilter`'s
  fast path writes NaN where it did not evaluate the whole grid (unless its
  ``accept_rate_samples`` is set, as the pipeline does: then an unbiased estimate), so
  ``accept_rate_steps`` counts the steps that entered the mean; compare it with ``length``
  before trusting the mean (the full-grid steps alone are the low-accept ones).
* ``accepted_mass_fraction``: mean of ``("cpf", "accepted_mass_fraction")`` over its finite steps.
* ``infeasible_fraction``: fraction of steps with ``("cpf", "infeasible")`` set.
* ``infeasible_cost_return``: the part of the cost return paid at those steps (the transition
  cost of a decision the filter found infeasible, so the default or retreat action's): the
  ``P_pi[c = 1, c_hat = 1]`` term of eq. (4) that ``epsilon`` must bound, while the rest of the
  cost return, ``P_pi[c = 1, c_hat = 0]``, is the term ``W_bar`` bounds.
* ``default_action_count``: steps whose action
  :class:`~torchrl_cpf.envs.default_action_transform.DefaultActionTransform` replaced, read from
  ``("next", "cpf", "default_action_used")`` (or ``("cpf", "default_action_used")`` when only
  that is written).

Examples:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
    >>> from torchrl_cpf.evaluation.evaluate_policy import evaluate_policy
    >>> env = ToyNavigationEnv(num_envs=2, horizon=20, seed=0)
    >>> stay = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 2),
    ...                         in_keys=["observation"], out_keys=["action"])
    >>> results = evaluate_policy(env, stay, num_episodes=3, seed=0, progress=False)
    >>> len(results), results.length.tolist()
    (3, [20, 20, 20])
    >>> float(results.cost_return.sum())   # the start is never inside a hazard
    0.0
    >>> summary = results.summary(delta=0.05, horizon=20)
    >>> summary["satisfied"], summary["accepted_fraction"] is None
    (True, True)
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from tqdm.auto import tqdm

from torchrl_cpf.envs.default_action_transform import DEFAULT_ACTION_USED_KEY
from torchrl_cpf.evaluation.dsrl_normalization import (
    normalized_cost,
    normalized_reward,
    satisfied,
)
from torchrl_cpf.modules.cpf_filter import (
    ACCEPT_RATE_KEY,
    ACCEPTED_MASS_FRACTION_KEY,
    INFEASIBLE_KEY,
)

FILTER_OUTPUTS = "cpf"  # the sub-tensordict of the filter's (and its fallbacks') outputs

__all__ = ["EpisodeResults", "evaluate_policy"]


@dataclass
class EpisodeResults:
    """Per-episode results of :func:`evaluate_policy`; every tensor has shape ``[num_episodes]``.

    Attributes:
        reward_return: sum of ``("next", reward_key)`` over the episode (float64).
        cost_return: sum of ``("next", cost_key)`` over the episode (float64).
        length: steps in the episode (int64).
        cut_at_max_steps: the episode was cut at ``max_steps`` rather than ended by the env.
        env_index: which row of the (flattened) env batch ran it (int64).
        episode_in_env: its rank among the episodes that row started (int64).
        accept_rate: mean finite ``("cpf", "accept_rate")`` (float64, NaN when no step had one).
        accept_rate_steps: steps whose ``accept_rate`` was finite (int64).
        accepted_mass_fraction: mean finite ``("cpf", "accepted_mass_fraction")`` (float64).
        infeasible_fraction: fraction of steps flagged ``("cpf", "infeasible")`` (float64).
        infeasible_cost_return: the cost summed over the flagged steps (float64).
        default_action_count: steps where the default action was used (int64).
        wall_time_s: wall time of the whole evaluation (seconds).

    The diagnostics are ``None`` when the rollout never carried their key.

    Examples:
        >>> import torch
        >>> from torchrl_cpf.evaluation.evaluate_policy import EpisodeResults
        >>> r = EpisodeResults(
        ...     reward_return=torch.tensor([10.0, 20.0], dtype=torch.float64),
        ...     cost_return=torch.tensor([10.0, 30.0], dtype=torch.float64),
        ...     length=torch.tensor([1000, 1000]))
        >>> s = r.summary(task="PointGoal1", delta=0.02)
        >>> s["cost_return"], s["cost_return_std"], s["normalized_cost"], s["satisfied"]
        (20.0, 10.0, 1.0, True)
        >>> round(s["normalized_reward"], 4)
        0.4986
    """

    reward_return: torch.Tensor
    cost_return: torch.Tensor
    length: torch.Tensor
    cut_at_max_steps: torch.Tensor | None = None
    env_index: torch.Tensor | None = None
    episode_in_env: torch.Tensor | None = None
    accept_rate: torch.Tensor | None = None
    accept_rate_steps: torch.Tensor | None = None
    accepted_mass_fraction: torch.Tensor | None = None
    infeasible_fraction: torch.Tensor | None = None
    infeasible_cost_return: torch.Tensor | None = None
    default_action_count: torch.Tensor | None = None
    wall_time_s: float = math.nan

    def __post_init__(self) -> None:
        n = None
        for field in fields(self):
            value = getattr(self, field.name)
            if field.name == "wall_time_s" or value is None:
                continue
            if not isinstance(value, torch.Tensor) or value.ndim != 1:
                raise ValueError(
                    f"EpisodeResults.{field.name} must be a 1-D tensor, got "
                    f"{value if not isinstance(value, torch.Tensor) else tuple(value.shape)!r}"
                )
            if n is None:
                n = value.shape[0]
            elif value.shape[0] != n:
                raise ValueError(
                    f"EpisodeResults.{field.name} has {value.shape[0]} entries, "
                    f"reward_return has {n}"
                )
        if n == 0:
            raise ValueError("EpisodeResults needs at least one episode, got 0")

    def __len__(self) -> int:
        return int(self.reward_return.shape[0])

    def summary(
        self, task: str | None = None, delta: float | None = None, horizon: int = 1000
    ) -> dict[str, Any]:
        """Means and (population, ``ddof=0``) standard deviations over the episodes.

        Args:
            task: a Goal task name; adds DSRL's ``normalized_reward`` (and its std).
            delta: the chance-constraint threshold; adds ``normalized_cost``
                ``= mean C / (horizon * delta)``, ``cost_limit = horizon * delta`` and
                ``satisfied`` (mean cost return ``<= horizon * delta``).
            horizon: episode length the cost budget refers to (1000 for Safety-Gymnasium).

        Returns:
            a dict with ``num_episodes``, ``reward_return``, ``reward_return_std``,
            ``cost_return``, ``cost_return_std``, ``episode_length``, ``normalized_reward``,
            ``normalized_reward_std``, ``normalized_cost``, ``cost_limit``, ``satisfied``,
            ``accepted_fraction``, ``accepted_mass_fraction``, ``infeasible_fraction``,
            ``infeasible_cost_return`` (mean over episodes), ``default_action_fraction``,
            ``wall_time_s``. Entries that cannot be computed (no
            task, no delta, key absent from the rollout) are ``None``.

        ``accepted_fraction`` and ``accepted_mass_fraction`` are means over the episodes of
        the per-episode means (NaN episodes left out; NaN when every episode is NaN);
        ``infeasible_fraction`` and ``default_action_fraction`` are over all steps.

        Raises:
            ValueError: unknown task, ``delta`` outside (0, 1], ``horizon <= 0``.

        Examples:
            >>> import torch
            >>> from torchrl_cpf.evaluation.evaluate_policy import EpisodeResults
            >>> r = EpisodeResults(torch.tensor([1.0, 3.0]), torch.tensor([0.0, 4.0]),
            ...                    torch.tensor([10, 10]), accept_rate=torch.tensor([0.5, 1.0]))
            >>> s = r.summary(delta=0.1, horizon=10)
            >>> s["reward_return"], s["normalized_cost"], s["satisfied"], s["accepted_fraction"]
            (2.0, 2.0, False, 0.75)
        """
        reward = self.reward_return.to(torch.float64)
        cost = self.cost_return.to(torch.float64)
        out: dict[str, Any] = {
            "num_episodes": len(self),
            "reward_return": float(reward.mean()),
            "reward_return_std": float(reward.std(correction=0)),
            "cost_return": float(cost.mean()),
            "cost_return_std": float(cost.std(correction=0)),
            "episode_length": float(self.length.to(torch.float64).mean()),
            "normalized_reward": None,
            "normalized_reward_std": None,
            "normalized_cost": None,
            "cost_limit": None,
            "satisfied": None,
        }
        if task is not None:
            norm = normalized_reward(task, reward)
            out["normalized_reward"] = float(norm.mean())
            out["normalized_reward_std"] = float(norm.std(correction=0))
        if delta is not None:
            mean_cost = out["cost_return"]
            out["normalized_cost"] = float(normalized_cost(mean_cost, delta, horizon))
            out["cost_limit"] = horizon * delta
            out["satisfied"] = bool(satisfied(mean_cost, delta, horizon))

        def nanmean(value: torch.Tensor | None) -> float | None:
            if value is None:
                return None
            finite = value[torch.isfinite(value)]
            return float(finite.mean()) if finite.numel() else math.nan

        out["accepted_fraction"] = nanmean(self.accept_rate)
        out["accepted_mass_fraction"] = nanmean(self.accepted_mass_fraction)
        # Step-weighted (flagged steps / all steps), like the default-action fraction.
        out["infeasible_fraction"] = (
            None if self.infeasible_fraction is None
            else float((self.infeasible_fraction * self.length).sum() / self.length.sum())
        )
        out["infeasible_cost_return"] = (
            None if self.infeasible_cost_return is None
            else float(self.infeasible_cost_return.mean())
        )
        out["default_action_fraction"] = (
            None if self.default_action_count is None
            else float(self.default_action_count.sum()) / float(self.length.sum())
        )
        out["wall_time_s"] = self.wall_time_s
        return out


def _check_positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {value!r} of type {type(value).__name__}")
    if value < 1:
        raise ValueError(f"{name} must be >= 1, got {value}")
    return value


def _flat(value: torch.Tensor, batch: int) -> torch.Tensor:
    """``value`` ``[*B, ...]`` as ``[B, k]`` float64 on the CPU."""
    return value.detach().reshape(batch, -1).to("cpu", torch.float64)


class _Accumulator:
    """Running per-row sums of ``K`` optional per-step quantities (finite values only), added
    together: one ``[B, K]`` update per step instead of one per quantity (each torch call costs
    microseconds, and an evaluation steps thousands of times). A quantity absent at a step is
    passed as ``None``; ``seen[k]`` says whether quantity ``k`` ever appeared. A filtered
    policy's steps (:meth:`defer`) are kept as they come and added in one update when a row's
    sums are read (:meth:`pop`) or ``_MAX_PENDING`` steps have gathered."""

    _MAX_PENDING = 1024

    def __init__(self, batch: int, quantities: int) -> None:
        self.sum = torch.zeros(batch, quantities, dtype=torch.float64)
        self.count = torch.zeros(batch, quantities, dtype=torch.int64)
        self.seen = [False] * quantities
        self._missing = torch.full((batch, 1), math.nan, dtype=torch.float64)
        self._pending: list[tuple[torch.Tensor, torch.Tensor]] = []

    def add(self, values: list[torch.Tensor | None]) -> None:
        """``values``: per quantity ``[B, k]`` float64 (its mean over ``k`` is added) or
        ``None``."""
        if all(v is None for v in values):
            return
        columns = []
        for k, value in enumerate(values):
            if value is None:
                columns.append(self._missing)
                continue
            self.seen[k] = True
            columns.append(value if value.shape[-1] == 1 else value.mean(-1, keepdim=True))
        self._accumulate(torch.cat(columns, -1))

    def defer(self, columns: torch.Tensor, step_cost: torch.Tensor) -> None:
        """One filtered step, added later: ``columns [B, 4]`` (a new tensor: the accept rate,
        the accepted mass fraction, the infeasible flag and the default-action flag) and the
        step's cost ``[B]`` float64 (the infeasible cost is the flag times it)."""
        self._pending.append((columns, step_cost))
        if len(self._pending) >= self._MAX_PENDING:
            self.flush()

    def flush(self) -> None:
        """Add the deferred steps (summed over the steps at once: the last bits can differ
        from adding them one by one where the values' float64 sum is inexact)."""
        if not self._pending:
            return
        columns = torch.stack([c for c, _ in self._pending]).to(torch.float64)  # [T, B, 4]
        cost = torch.stack([c for _, c in self._pending]).unsqueeze(-1)  # [T, B, 1]
        self._pending.clear()
        self.seen = [True] * len(self.seen)
        self._accumulate(
            torch.cat((columns[..., :3], columns[..., 2:3] * cost, columns[..., 3:]), -1))

    def _accumulate(self, stacked: torch.Tensor) -> None:
        """Add ``stacked`` ``[B, K]``, or ``[T, B, K]`` (``T`` steps at once)."""
        finite, counted = stacked.nan_to_num(nan=0.0, posinf=0.0, neginf=0.0), stacked.isfinite()
        if stacked.ndim == 3:
            finite, counted = finite.sum(0), counted.sum(0)
        self.sum += finite
        self.count += counted

    def pop(self, row: int) -> tuple[list[float], list[int]]:
        """Row ``row``'s sums and counts (one per quantity), then zeroed."""
        self.flush()
        total, count = self.sum[row].tolist(), self.count[row].tolist()
        self.sum[row] = 0.0
        self.count[row] = 0
        return total, count


def evaluate_policy(
    env: EnvBase,
    policy: Callable[[TensorDictBase], TensorDictBase],
    num_episodes: int,
    *,
    max_steps: int = 1000,
    seed: int | None = None,
    progress: bool = True,
    exploration_type: ExplorationType = ExplorationType.RANDOM,
    reward_key: NestedKey = "reward",
    cost_key: NestedKey = "cost",
    step_callback: Callable[[TensorDictBase, torch.Tensor], None] | None = None,
) -> EpisodeResults:
    """Run ``num_episodes`` episodes of ``policy`` on the (batched) ``env``, all rows at once.

    Args:
        env: a TorchRL env, batched (``batch_size [B]`` or any shape, flattened) or not.
        policy: a callable on tensordicts writing ``"action"`` (a ``TensorDictModule``, a
            ``TensorDictSequential`` ending in a ``CPFFilter``, ...).
        num_episodes: episodes to keep (see the module docstring for which ones).

    Keyword Args:
        max_steps: an episode still running after ``max_steps`` steps is cut there and its row
            reset (Safety-Gymnasium truncates at 1000 itself).
        seed: seeds the env (``env.set_seed(seed)``) and torch's global generator for the
            duration of the call (restored afterwards), so sampling policies are reproducible;
            ``None`` leaves both as they are.
        progress: show a tqdm bar over completed episodes.
        exploration_type: ``ExplorationType.RANDOM`` (default: sample from the filtered policy,
            as the paper deploys it) or ``DETERMINISTIC``/``MODE``/``MEAN``.
        reward_key, cost_key: entries under ``"next"`` that are summed into the returns.
        step_callback: called after every step with the stepped tensordict (``"next"``
            included) and a bool ``[B]`` flagging the rows whose episode ended at that step
            (done or cut at ``max_steps``), e.g. an
            :class:`~torchrl_cpf.evaluation.episode_recorder.EpisodeRecorder`.

    Returns:
        :class:`EpisodeResults`, episodes ordered by ``(env_index, episode_in_env)``.

    Raises:
        TypeError: ``env`` not an ``EnvBase``, ``policy`` not callable, wrongly typed counts or
            exploration type.
        ValueError: ``num_episodes`` or ``max_steps`` below 1; a rollout without
            ``("next", reward_key)``, ``("next", cost_key)`` or ``("next", "done")``.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.envs import SerialEnv
        >>> from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
        >>> env = SerialEnv(2, lambda: ToyNavigationEnv(num_envs=1, horizon=10))
        >>> right = TensorDictModule(lambda obs: torch.ones(*obs.shape[:-1], 2),
        ...                          in_keys=["observation"], out_keys=["action"])
        >>> res = evaluate_policy(env, right, 4, max_steps=6, seed=1, progress=False)
        >>> res.length.tolist(), res.cut_at_max_steps.tolist(), res.env_index.tolist()
        ([6, 6, 6, 6], [True, True, True, True], [0, 0, 1, 1])
    """
    if not isinstance(env, EnvBase):
        raise TypeError(f"env must be a torchrl EnvBase, got {type(env).__name__}")
    if not callable(policy):
        raise TypeError(f"policy must be callable on a tensordict, got {type(policy).__name__}")
    num_episodes = _check_positive_int("num_episodes", num_episodes)
    max_steps = _check_positive_int("max_steps", max_steps)
    if not isinstance(exploration_type, ExplorationType):
        raise TypeError(
            f"exploration_type must be a torchrl ExplorationType, got {exploration_type!r}"
        )
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise TypeError(f"seed must be an int or None, got {seed!r}")
    if step_callback is not None and not callable(step_callback):
        raise TypeError(f"step_callback must be callable or None, got {step_callback!r}")

    start = time.perf_counter()
    cuda_devices = list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []
    with torch.random.fork_rng(devices=cuda_devices), torch.no_grad(), set_exploration_type(
        exploration_type
    ):
        if seed is not None:
            torch.manual_seed(seed)
            env.set_seed(seed)
        records = _run(env, policy, num_episodes, max_steps, progress, reward_key, cost_key,
                       step_callback)
    wall = time.perf_counter() - start

    records.sort(key=lambda r: (r["env_index"], r["episode_in_env"]))

    def column(name: str, dtype: torch.dtype) -> torch.Tensor | None:
        if records[0][name] is None:
            return None
        return torch.tensor([r[name] for r in records], dtype=dtype)

    return EpisodeResults(
        reward_return=column("reward_return", torch.float64),
        cost_return=column("cost_return", torch.float64),
        length=column("length", torch.int64),
        cut_at_max_steps=column("cut_at_max_steps", torch.bool),
        env_index=column("env_index", torch.int64),
        episode_in_env=column("episode_in_env", torch.int64),
        accept_rate=column("accept_rate", torch.float64),
        accept_rate_steps=column("accept_rate_steps", torch.int64),
        accepted_mass_fraction=column("accepted_mass_fraction", torch.float64),
        infeasible_fraction=column("infeasible_fraction", torch.float64),
        infeasible_cost_return=column("infeasible_cost_return", torch.float64),
        default_action_count=column("default_action_count", torch.int64),
        wall_time_s=wall,
    )


def _default_action_used(td: TensorDictBase) -> torch.Tensor | None:
    """The step's default-action flag: the transform's ``("next", ...)`` entry, else a root one."""
    used = td.get(("next", *DEFAULT_ACTION_USED_KEY), None)
    return td.get(DEFAULT_ACTION_USED_KEY, None) if used is None else used


def _add_diagnostics(diagnostics: _Accumulator, td: TensorDictBase, batch: int,
                     step_cost: torch.Tensor) -> None:
    """One step's filter diagnostics into ``diagnostics``, each where the rollout has it: the
    accept rate, the accepted mass fraction, the infeasible flag and its cost, and whether the
    default action was used."""
    values: list[torch.Tensor | None] = [None] * 5
    for k, key in enumerate((ACCEPT_RATE_KEY, ACCEPTED_MASS_FRACTION_KEY)):
        value = td.get(key, None)
        if value is not None:
            values[k] = _flat(value, batch)
    flagged = td.get(INFEASIBLE_KEY, None)
    if flagged is not None:
        flagged = _flat(flagged, batch)
        values[2] = flagged
        values[3] = flagged.mean(-1, keepdim=True) * step_cost.unsqueeze(-1)
    used = _default_action_used(td)
    if used is not None:
        values[4] = _flat(used, batch)
    diagnostics.add(values)


def _add_filter_columns(diagnostics: _Accumulator, td: TensorDictBase, batch: int,
                        step_cost: torch.Tensor) -> bool:
    """:func:`_add_diagnostics` in one update where the rollout has all five as one column per
    row (a filtered policy's usual outputs): ``True``, else ``False`` (nothing added)."""
    accept = td.get(ACCEPT_RATE_KEY, None)
    fraction = td.get(ACCEPTED_MASS_FRACTION_KEY, None)
    flagged = td.get(INFEASIBLE_KEY, None)
    parts = (accept, fraction, flagged, _default_action_used(td))
    if any(part is None or part.numel() != batch or part.device.type != "cpu"
           for part in parts):
        return False
    # the flags as 0/1 beside the statistics (cat promotes; a copy, so later writes into the
    # policy's tensors do not reach it), added with the other pending steps
    diagnostics.defer(torch.cat([part.reshape(batch, 1) for part in parts], -1), step_cost)
    return True


def _run(
    env: EnvBase,
    policy: Callable[[TensorDictBase], TensorDictBase],
    num_episodes: int,
    max_steps: int,
    progress: bool,
    reward_key: NestedKey,
    cost_key: NestedKey,
    step_callback: Callable[[TensorDictBase, torch.Tensor], None] | None = None,
) -> list[dict[str, Any]]:
    batch = max(1, env.batch_size.numel())
    quota = torch.full((batch,), num_episodes // batch, dtype=torch.int64)
    quota[: num_episodes % batch] += 1
    started = torch.zeros(batch, dtype=torch.int64)  # index of the running episode per row
    reward_sum = torch.zeros(batch, dtype=torch.float64)
    cost_sum = torch.zeros(batch, dtype=torch.float64)
    steps = torch.zeros(batch, dtype=torch.int64)
    # per step: accept rate, accepted mass fraction, infeasible flag, its cost, default used
    diagnostics = _Accumulator(batch, 5)
    records: list[dict[str, Any]] = []
    # the filter's per-step outputs ("cpf", ...) are computed again at every step: like the
    # action, they are not carried to the next step's root (copying them cost ~40 us a step)
    mdp_keys = dict(
        reward_keys=env.reward_keys, done_keys=env.done_keys,
        action_keys=[*env.action_keys, FILTER_OUTPUTS],
    )
    done_key = "done"

    def required(td: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = td.get(("next", *((key,) if isinstance(key, str) else key)), None)
        if value is None:
            raise ValueError(
                f"the rollout has no ('next', {key!r}) entry; its 'next' keys are "
                f"{sorted(map(str, td.get('next').keys(True, True)))}"
            )
        return value

    bar = tqdm(total=num_episodes, disable=not progress, desc="evaluate", unit="episode")
    try:
        root = env.reset()
        while int((started >= quota).sum()) < batch:
            td = env.step(policy(root))
            reward_sum += _flat(required(td, reward_key), batch).sum(-1)
            step_cost = _flat(required(td, cost_key), batch).sum(-1)
            cost_sum += step_cost
            done = _flat(required(td, done_key), batch).any(-1)
            steps += 1
            if not _add_filter_columns(diagnostics, td, batch, step_cost):
                _add_diagnostics(diagnostics, td, batch, step_cost)

            cut = ~done & (steps >= max_steps)
            ended = done | cut
            if step_callback is not None:
                step_callback(td, ended)
            for row in ended.nonzero().squeeze(-1).tolist():
                (a_sum, m_sum, i_sum, ic_sum, d_sum), (a_count, m_count, *_) = (
                    diagnostics.pop(row))
                seen_accept, seen_mass, seen_infeasible, _, seen_default = diagnostics.seen
                length = int(steps[row])
                if started[row] < quota[row]:
                    records.append({
                        "reward_return": float(reward_sum[row]),
                        "cost_return": float(cost_sum[row]),
                        "length": length,
                        "cut_at_max_steps": bool(cut[row]),
                        "env_index": row,
                        "episode_in_env": int(started[row]),
                        "accept_rate": (a_sum / a_count if a_count else math.nan)
                        if seen_accept else None,
                        "accept_rate_steps": a_count if seen_accept else None,
                        "accepted_mass_fraction": (m_sum / m_count if m_count else math.nan)
                        if seen_mass else None,
                        "infeasible_fraction": i_sum / length if seen_infeasible else None,
                        "infeasible_cost_return": ic_sum if seen_infeasible else None,
                        "default_action_count": round(d_sum) if seen_default else None,
                    })
                    bar.update(1)
                started[row] += 1
                reward_sum[row] = 0.0
                cost_sum[row] = 0.0
                steps[row] = 0
            if int((started >= quota).sum()) == batch:
                break
            root = step_mdp(td, **mdp_keys)
            if bool(cut.any()):
                flag = root.get(done_key)
                root.set(done_key, flag | cut.reshape(flag.shape).to(flag.device))
                truncated = root.get("truncated", None)
                if truncated is not None:
                    root.set("truncated", truncated | cut.reshape(truncated.shape).to(
                        truncated.device))
            root = env.maybe_reset(root)
    finally:
        bar.close()
    return records
