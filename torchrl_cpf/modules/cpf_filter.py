r"""The chance-constrained policy filter: the deployed policy of eq. (3) of the paper.

``TensorDictSequential(actor, CPFFilter(candidates, estimator))`` is the deployed policy. At each
state the candidate grid
(:class:`~torchrl_cpf.modules.gaussian_grid_candidates.GaussianGridCandidates` for BEAR,
:class:`~torchrl_cpf.modules.latent_grid_candidates.LatentGridCandidates` for BCQ) gives
``n`` candidate actions ``a_i`` with base masses ``p_i``, the calibrated estimator marks each one
predicted safe (``d(s, a_i) + b <= 0``) or not, and with ``S`` the predicted-safe set

* ``ExplorationType.RANDOM``: the action is ``a_i`` with probability ``q_i = p_i 1[i in S] / p(S)``
  (eq. 3: the base policy renormalised over the safe candidates);
* any other mode (``DETERMINISTIC``, ``MODE``, ``MEAN``): the safe candidate of highest mass
  (ties: the lowest flat index);
* ``S`` empty: ``("cpf", "infeasible")`` is set, ``("cpf", "candidate_index")`` is -1 and
  ``"action"`` is left as the actor wrote it (or the highest-mass candidate if the actor wrote
  none); :class:`~torchrl_cpf.envs.default_action_transform.DefaultActionTransform` on the
  environment replaces it with the default action. The base action is kept so that a missing
  transform shows up as "unfiltered in infeasible states", visibly flagged, not as a silently
  invented action.

With no exploration type set (``exploration_type() is None``, e.g. a bare ``env.rollout``) the
filter uses ``default_interaction_type``, ``DETERMINISTIC`` by default like TorchRL's
probabilistic actors; collectors set ``RANDOM``.

Exact fast path (``fast=True``, the default; issue 6). Both modes give the same decisions as the
full-grid rule above while evaluating the estimator on far fewer candidates:

*RANDOM: rejection sampling with an exact fallback.* Draw candidates i.i.d. from the normalised
base mass ``p_i / p(grid)`` (one categorical draw per axis, exact for a product grid), evaluate
them in rounds of ``draws_per_round = (k_1, ..., k_R)`` draws, and return the first predicted-safe
draw; if all ``K = k_1 + ... + k_R`` draws are rejected, the fallback draws from ``q`` exactly (or
flags infeasibility, which it then decides on every candidate). *Proof.* Let
``s = p(S) / p(grid)``, the probability that one draw is safe. The first ``j``-th draw is the first
safe one and equals ``i in S`` with probability ``(1 - s)^{j-1} p_i / p(grid)``; summing over
``j <= K`` gives ``P(first accepted draw = i) = (1 - (1 - s)^K) q_i`` (using
``p_i / p(grid) = s q_i``).
All ``K`` draws are rejected with probability ``(1 - s)^K``, after which the fallback returns ``i``
with probability ``q_i``. In total ``P(i) = (1 - (1 - s)^K) q_i + (1 - s)^K q_i = q_i`` for every
``i``, and ``S`` empty (``s = 0``) always reaches the fallback, which flags it. Splitting the draws
into rounds only changes how many are evaluated, not which one is returned (the first safe in
draw order). Whether a row takes its ``j``-th draw may even depend on the draws before it (all
rejected): the ``j``-th draw is independent of them, so ``P(first accepted draw = i) =
sum_j P(reach j) p_i / p(grid) = A q_i`` with ``A`` the probability that some draw is accepted,
the fallback returns ``i`` with probability ``q_i`` otherwise, and again ``P(i) = q_i``. A row
whose first round hit few distinct candidates therefore goes to the fallback at once
(``concentrated_draws``). A decision costs ``k_1`` evaluations unless all of them are rejected
(probability ``(1 - s)^{k_1}``).

*The fallback: an inverse-CDF draw in mass order* (``random_fallback="search"``, the default).
Order the candidates ``c_1, c_2, ...`` by a rule that never depends on the row's own ``u``
(here: the ``4k`` highest masses, the ``16k`` next, then the rest in index order; where the
first chunk leaves at most 1% of every searched row's grid mass, the ``4k``, ``8k`` and ``16k``
highest, then the rest; whether a batch takes more ``topk`` chunks depends on the masses and on
the other rows), leave out those
known to be predicted unsafe (the rounds' rejected draws and the precheck's blocks proven unsafe,
below), let ``C_j = sum_{l <= j} p_{c_l} 1[c_l in S]`` and
``Z = p(S) = C_last``, draw ``u`` uniform on ``(0, 1]`` and return the first ``c_j`` with
``C_j >= u Z``: it is ``c_j`` with probability ``P(C_{j-1} < u Z <= C_j) = p_{c_j} 1[c_j in S] / Z =
q_{c_j}``, independent of the rounds before it. It never needs all of ``S``: after evaluating the
first ``j`` candidates, with ``T`` the mass of those not yet evaluated, ``Z`` lies in
``[C_j, C_j + T]``, and the first index with ``C >= t`` is non-decreasing in ``t``; once
``t = u C_j`` and ``t = u (C_j + T)`` both select the same evaluated index, so does ``t = u Z``,
and the search stops there. When every draw was rejected, the policy's unsafe mode usually holds
nearly all the mass, and the few safe candidates of highest mass decide the draw. On the states of
a filtered PointGoal1 BEAR evaluation (``benchmarks/eval_replay.py``) the filter made 508
evaluations per state instead of 996 and took 15.1-15.4 instead of 19.1-20.3 ms per 10-state
batch (``docs/results.md``, session 19). ``"full_grid"`` instead computes the exact safe set of the grid
and draws from ``q`` there (the same law, exact statistics).

*DETERMINISTIC: highest mass first.* Take the set ``T`` of the ``k`` candidates of largest mass
(``topk``), evaluate them, and let ``m*`` be the largest mass of a safe member of ``T`` and ``v``
the smallest mass in ``T``. Every candidate outside ``T`` has mass ``<= v``, so if ``m* > v`` the
safe member of ``T`` with mass ``m*`` and lowest index is the full-grid answer. Without the native
first round, ``T``'s ``h`` highest masses (``deterministic_first_chunk``) are evaluated first and
decide a row where ``m*`` among them exceeds the ``h + 1``-th highest mass (an upper bound on every
mass outside them, by the same argument); the rest of ``T`` is evaluated only for the rows they
leave. Otherwise (no safe
member, or ``m* = v`` where a tie outside ``T`` might have a lower index) the same test runs on the
``5k`` highest masses (where the full grid has interval pruning, below). A row still undecided goes
through the candidates in a stable descending-mass order (mass descending, index ascending:
exactly the full-grid order of preference) in chunks of growing size, and stops at the first safe
one; a row that exhausts them is infeasible. The candidates already found unsafe and those of
blocks that the precheck (below) proves unsafe are left out of that order: they are predicted
unsafe, so the first safe candidate is the same. Cells of zero base mass are never the answer,
as in the full grid (where a safe set of zero mass is infeasible). Without blocks to skip, a grid
with interval pruning decides the row by the full grid's branch and bound instead (the exact safe
set, whose highest-mass member is the answer).

The estimator is evaluated on the candidates with the state's part of its first layer computed once
per state
(:meth:`~torchrl_cpf.modules.safety_margin_estimator.SafetyMarginEstimator.margins_for_candidates`),
all states of the batch at once, in calls of at most ``evaluation_chunk`` (state, candidate)
pairs to bound memory. "Same decisions" holds up to floating-point rounding of the estimator at
``d + b = 0`` exactly (a different batch size can change the last bit of ``d``); calibration
returns biases strictly between breakpoints, so the calibration data never sits there.

Outputs (all ``[*B, 1]``): ``"action"`` ``[*B, action_dim]``; ``("cpf", "infeasible")`` bool;
``("cpf", "candidate_index")`` int64 (flat grid index, -1 when infeasible);
``("cpf", "accept_rate")`` the fraction of the ``n`` candidates predicted safe;
``("cpf", "safe_mass")`` the base mass on the predicted-safe candidates ``p(S)``;
``("cpf", "accepted_mass_fraction")`` ``p(S) / p(grid)``; ``("cpf", "grid_outside_mass")``
``alpha``; ``("cpf", "grid_evaluated")`` bool, whether every candidate was decided for this row
(evaluated, or proved unsafe by interval pruning, below);
``("cpf", "num_evaluated")`` int64, how many (state, candidate) evaluations (plus interval
bounds) the decision took (a searched row is charged its chunk's width, padding included, so it
may exceed ``n`` by the draws and bounds before the search).

*Interval pruning of the full grid (exact).* For BEAR's Gaussian grid the action of a candidate
is ``tanh`` of its coordinate on each axis, so a block of grid indices is an action box. A
full-grid row is decided by branch and bound
(:func:`~torchrl_cpf.modules.interval_safe_set.interval_safe_mask`): blocks whose interval lower
bound of ``d`` exceeds ``-b`` hold no predicted-safe candidate and are dropped without
evaluation; every other candidate is evaluated. The safe set is the full grid's, so every
statement above holds unchanged; infeasible states, which need the whole grid to be proved
infeasible, get much cheaper.

*Whole-grid bound (exact).* For the rows that every round of draws (RANDOM; a row with
``concentrated_draws`` after its first round) or the
highest-mass chunks (DETERMINISTIC) leave undecided, the fast path bounds ``d`` from below over
boxes whose union holds every candidate's action (on grids that bound index blocks, e.g. BEAR's,
the ``2^(D * precheck_depth)`` blocks of the grid, 16 for BEAR's 2-d grid by default, at most
``MAX_PRECHECK_BLOCKS``; otherwise
:meth:`~torchrl_cpf.modules.product_candidate_grid.ProductCandidateGrid.grid_action_boxes`, for BCQ
the decoder's and perturbation's bounds over the whole latent box, then over its 16 sub-boxes
for the rows that one leaves: ``precheck_box_levels``), in one bound call per level. A
row whose bound exceeds ``-b`` on every box has no predicted-safe candidate, so it is infeasible
exactly as the full grid would find, at the cost of the bounds instead of the remaining rounds
and the full grid (``infeasibility_precheck``). For the other rows these are the blocks, and the
bounds, of one level of the full grid's branch and bound, which therefore starts from them (the
same mask), and the searches (DETERMINISTIC's, and RANDOM's in mass order) leave out the blocks
proven unsafe; on BCQ's grid they leave out the candidates of the sub-boxes proven unsafe
(``box_membership``). Rows decided before it never pay for it. On grids whose candidates cost
far more than the proof (``precheck_before_rounds``: BCQ's, each decoded) RANDOM tries it right
after the first round, before the later rounds' draws: every row it proves is infeasible
whatever the draws, and the others go on as before, so the law is unchanged.
The statistics are exact where ``grid_evaluated`` is set. Elsewhere (fast path) ``accept_rate`` is
NaN (it cannot be estimated from mass-weighted draws without huge variance) unless
``accept_rate_samples = k > 0``: then it is the safe fraction of ``k`` candidates drawn uniformly
(with replacement) from the grid, an unbiased estimate of the exact accept rate (``k`` more
evaluations per fast-path row; the draws do not touch the action's), and under RANDOM
``accepted_mass_fraction`` is the fraction of safe draws among the evaluated draws (a consistent
estimate) and ``safe_mass`` that times ``p(grid)``; under DETERMINISTIC they are NaN too. A row
that the RANDOM search decided reports ``C_j + T f`` for ``p(S)``, with ``f`` the safe fraction of
``accept_rate_samples`` draws by mass from the candidates it did not evaluate (unbiased; exact where
it evaluated them all, and NaN where it did not and ``k = 0``); where ``T`` is below ``e^-50 C`` (a
steep policy) it reports ``C``, which ``C + T f`` equals to float64 rounding for any ``f``, without
draws.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule, TensorDictSequential
    >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
    >>> from torchrl_cpf.modules.cpf_filter import CPFFilter
    >>> from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
    >>> from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
    >>> _ = torch.manual_seed(0)
    >>> class GaussianHead(torch.nn.Module):
    ...     def forward(self, observation):
    ...         loc = observation[..., :2]
    ...         return loc, torch.full_like(loc, 0.3), torch.tanh(loc)
    >>> actor = TensorDictModule(GaussianHead(), ["observation"], ["loc", "scale", "action"])
    >>> estimator = SafetyMarginEstimator(4, 2, safety_indices=[2, 3], hidden_sizes=[32])
    >>> policy = TensorDictSequential(actor, CPFFilter(GaussianGridCandidates(2), estimator))
    >>> td = TensorDict({"observation": torch.randn(5, 4)}, [5])
    >>> with set_exploration_type(ExplorationType.RANDOM):
    ...     td = policy(td)
    >>> td["action"].shape, td["cpf", "infeasible"].shape
    (torch.Size([5, 2]), torch.Size([5, 1]))
    >>> estimator.set_calibration_bias(float("inf"))  # nothing is safe
    >>> bool(policy(td)["cpf", "infeasible"].all())
    True
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_cpf.modules.forward_hook_check import (filter_network_parts, first_hooked_module,
                                                    hooked_module_names)
from torchrl_cpf.modules.interval_safe_set import block_mask, grid_blocks, interval_safe_mask
from torchrl_cpf.modules.product_candidate_grid import ProductCandidateGrid

INFEASIBLE_KEY = ("cpf", "infeasible")
CANDIDATE_INDEX_KEY = ("cpf", "candidate_index")
ACCEPT_RATE_KEY = ("cpf", "accept_rate")
SAFE_MASS_KEY = ("cpf", "safe_mass")
ACCEPTED_MASS_FRACTION_KEY = ("cpf", "accepted_mass_fraction")
GRID_OUTSIDE_MASS_KEY = ("cpf", "grid_outside_mass")
GRID_EVALUATED_KEY = ("cpf", "grid_evaluated")
NUM_EVALUATED_KEY = ("cpf", "num_evaluated")
LEAST_UNSAFE_ACTION_KEY = ("cpf", "least_unsafe_action")
OUTPUTS = "cpf"  # the sub-tensordict holding every key above


def _write_outputs(tensordict: TensorDictBase, action_key: NestedKey, action: torch.Tensor,
                   outputs: dict[NestedKey, torch.Tensor]) -> None:
    """Write the action and the ``("cpf", name)`` outputs: one sub-tensordict where
    ``tensordict`` has no ``"cpf"`` entry yet (a fresh step: fewer checks than one write per
    key), else into the one it has (in one update where ``set`` would only store them)."""
    tensordict.set(action_key, action)
    existing = tensordict.get(OUTPUTS, None)
    if existing is None:
        # the values are the filter's own, shaped [*batch, k] on the tensordict's device: the
        # unchecked constructor (TensorDict's checks cost about 18 us of a 10-state call;
        # tensordict is pinned, pyproject.toml)
        tensordict.set(OUTPUTS, TensorDict._new_unsafe(
            {key[1]: value for key, value in outputs.items()}, tensordict.batch_size,
            device=tensordict.device))
    elif (type(existing) is TensorDict and not existing.is_locked
          and existing.batch_size == tensordict.batch_size
          and existing.device in (None, action.device) and not torch.compiler.is_compiling()):
        # a step that kept the last one's outputs (TorchRL's rollout keeps the root's other
        # entries): what ``set`` would do for these values, which are shaped [*batch, k] on
        # the sub-tensordict's device, without its checks (about 9 us a key here)
        existing._tensordict.update({key[1]: value for key, value in outputs.items()})
    elif isinstance(existing, TensorDictBase):  # into the sub-tensordict: one lookup each
        for key, value in outputs.items():
            existing.set(key[1], value)
    else:
        for key, value in outputs.items():
            tensordict.set(key, value)  # the clear error of a non-tensordict entry
# A bound must exceed -b by this much to prove a row infeasible. The bounds already hold the
# float32 estimator's rounding (interval_bounds), and a float64 sum that rounds above 0 is above 0,
# so no slack is needed (as interval_safe_mask's default tolerance).
_BOUND_TOLERANCE = 0.0


#: The RANDOM search takes smaller chunks after its first when the mass left outside that chunk
#: is at most this fraction of every searched row's grid mass (log; a policy far narrower than
#: the grid, as a trained BEAR's in most states where every draw was rejected).
_LOG_STEEP_REST_FRACTION = math.log(1e-2)
#: A searched row's unsearched mass ``T`` below ``e^-50`` times its safe mass found ``C`` changes
#: ``C + T f`` by less than float64's rounding (relative spacing 2^-52): no tail draws for it.
_LOG_NEGLIGIBLE_REST = -50.0
#: The most index blocks the precheck bounds per state (16 for a 2-d grid at depth 2; a 4-d
#: latent grid would need 256 there and keeps its ``grid_action_boxes`` instead).
MAX_PRECHECK_BLOCKS = 64
# The box precheck's coarsest level (BCQ: the whole latent box) is tried first while it proves
# at least this share of the rows it is tried on (a decayed count, ``_COARSE_MEMORY`` per try),
# and once every ``_COARSE_RETRY`` proof calls otherwise. One coarse bound costs about a third
# of what a proven row saves (the later rounds' draws and the sub-boxes: 3-4 against ~3 + ~6 ms
# on the trained PointGoal1 BCQ); where the bounds are too loose to prove anything (untrained
# networks, states infeasible by a hair) it would only add its cost.
_COARSE_PAYS = 1.0 / 3.0
_COARSE_MEMORY = 0.9
_COARSE_RETRY = 16
_COARSE_MIN_ROWS = 4.0  # the counts judge only from this many rows (decayed) on
#: With more than one torch thread, the native kernel evaluates at most this many (state,
#: candidate) pairs per call (it splits a call's states over the threads, never one state's
#: candidates); larger calls take torch's threaded matrix products.
_NATIVE_PAIRS_WITH_THREADS = 4096
#: How the RANDOM fast path decides the rows that every round of draws rejected.
RANDOM_FALLBACKS = ("search", "full_grid")


@dataclass
class _Decisions:
    """Per-row results over a flat batch of ``N`` states."""

    index: torch.Tensor  # long [N], -1 = infeasible / undecided
    action: torch.Tensor  # [N, A]
    infeasible: torch.Tensor  # bool [N]
    accept_rate: torch.Tensor  # float64 [N]
    safe_mass: torch.Tensor  # float64 [N]
    accepted_mass_fraction: torch.Tensor  # float64 [N]
    grid_evaluated: torch.Tensor  # bool [N]
    num_evaluated: torch.Tensor  # long [N]
    least_unsafe_action: torch.Tensor | None = None  # [N, A] when the filter writes it
    # (row [M], lo [M, D], hi [M, D], lower [M], upper [M]): every precheck block of the rows it
    # did not prove infeasible, with its bounds (product grids), for the full grid to start from
    # and for the DETERMINISTIC search to skip the blocks proven unsafe
    bounded_blocks: tuple[torch.Tensor, ...] | None = None
    # (rows [M], unsafe [M, K]): the rows the block precheck kept and which of the grid's K
    # precheck blocks its bounds proved unsafe (the same facts as bounded_blocks, per row)
    precheck_block_unsafe: tuple[torch.Tensor, torch.Tensor] | None = None
    # (rows [M], unsafe [M, m], member [m, n]): the rows the box precheck kept, which of their
    # finest level's m boxes it proved unsafe, and which candidates each box holds (grids with
    # ``box_membership``, e.g. BCQ's latent sub-boxes), for the search to skip
    precheck_box_unsafe: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    def mark_infeasible(self, rows: torch.Tensor, accept_rate_known: bool = True) -> None:
        """``rows`` (indices or a mask) have no predicted-safe candidate of positive mass: their
        mass statistics are exactly zero, and with ``accept_rate_known`` (every candidate
        decided; not when cells of zero mass were left unevaluated) the accept rate too."""
        self.infeasible[rows] = True
        self.index[rows] = -1
        self.safe_mass[rows] = 0.0
        self.accepted_mass_fraction[rows] = 0.0
        if accept_rate_known:
            self.accept_rate[rows] = 0.0
            self.grid_evaluated[rows] = True


def _take(value: torch.Tensor | TensorDictBase,
          rows: torch.Tensor) -> torch.Tensor | TensorDictBase:
    """``value[rows]`` for sorted, distinct ``rows`` of its leading dimension: ``value`` itself
    when they are all of them (the usual one-state call), which saves a tensordict index (tens of
    microseconds) or a tensor gather. The caller must not write into the result."""
    size = value.batch_size[0] if isinstance(value, TensorDictBase) else value.shape[0]
    return value if rows.numel() == size else value[rows]


class _PreparedStates:
    """The estimator's per-state parts (:meth:`SafetyMarginEstimator.prepare_candidate_states`)
    of a decision's states, sliceable by rows like the observation they came from."""

    __slots__ = ("parts",)

    def __init__(self, parts: tuple[torch.Tensor | None, ...]) -> None:
        self.parts = parts

    def __getitem__(self, rows: slice) -> _PreparedStates:
        return _PreparedStates(tuple(None if p is None else p[rows] for p in self.parts))


def _check_int_sequence(name: str, values: Sequence[int], allow_empty: bool) -> tuple[int, ...]:
    values = tuple(values)
    if (not values and not allow_empty) or any(
        isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in values
    ):
        raise ValueError(f"{name} must be a sequence of positive ints, got {values!r}")
    return values


class CPFFilter(TensorDictModuleBase):
    """Filter a base policy's candidate actions with a calibrated safety-margin estimator.

    Args:
        candidates: a :class:`~torchrl_cpf.modules.product_candidate_grid.ProductCandidateGrid`
            (``GaussianGridCandidates`` for BEAR, ``LatentGridCandidates`` for BCQ).
        estimator: a :class:`~torchrl_cpf.modules.safety_margin_estimator.SafetyMarginEstimator`
            (anything with ``predicted_unsafe_for_candidates(observation, actions)``).

    Keyword Args:
        fast: use the exact fast path (default ``True``; see the module docstring).
        draws_per_round: RANDOM fast path, draws evaluated per round before the exact
            fallback (``random_fallback``; default ``(16, 256)``: 16 evaluations when one of 16
            draws is safe, probability ``1 - (1 - s)^16``, above 0.97 once a fifth of the mass
            is safe; at most 272 extra evaluations, under 3% of the paper grid, where nothing
            is safe).
        concentrated_draws: RANDOM fast path: a row whose first round was rejected and hit at
            most this fraction of distinct candidates (default 0.5: at most 8 of 16) skips the
            later rounds and goes to the fallback at once (exact: module docstring). Its base
            mass sits on a few unsafe candidates, which later draws would mostly repeat, while
            the fallback leaves them out: on the states of a filtered PointGoal1 BEAR
            evaluation the second round decided 4 of the 1,041 rows it was given, and 1,022 of
            them had at most 8 distinct first draws (``docs/results.md``, session 20). 0: every
            row takes every round.
        deterministic_chunk: DETERMINISTIC fast path, size ``k`` of the first highest-mass chunk
            (default 64). With interval pruning the ``5k`` highest masses come next (where
            ``5k < n``); then the precheck; after it, chunks in stable descending-mass order
            growing 4x, without the candidates already found unsafe or in the precheck's blocks
            proven unsafe (a barely infeasible state of the paper grid evaluates 3,855 of its
            10,201 candidates in ``benchmarks/filter_latency.py``). The RANDOM search after
            rejected draws evaluates the ``4k`` and ``16k`` highest masses, then the rest
            (``4k``, ``8k``, ``16k`` for policies far narrower than the grid).
        deterministic_first_chunk: DETERMINISTIC fast path without the native first round
            (BCQ's latent grid; any grid with ``native=False``): the ``h`` highest masses of
            the first chunk are evaluated alone first (default 16), the rest of the chunk only
            for the rows they leave. A row is decided by them where a safe one's mass exceeds
            the ``h + 1``-th highest. ``h >= k``: the whole chunk at once.
        max_pairs_per_pass: memory bound, (state, candidate) pairs per batch of rows
            (default 65,536).
        evaluation_chunk: (state, candidate) pairs per estimator call (default 2,048; a row's
            candidates are split too). On one CPU core the whole 10,201-candidate grid in one
            call takes 15-17 ms, in chunks of 2,048 6.7 ms: the chunk's activations stay in
            cache and reuse the allocator's memory instead of fresh pages.
        default_interaction_type: the mode used when no exploration type is set.
        interval_pruning: decide full-grid rows by branch and bound with interval bounds of the
            estimator (:func:`~torchrl_cpf.modules.interval_safe_set.interval_safe_mask`: the
            same safe set, far fewer evaluations in states that are infeasible by a margin);
            used where the grid has ``axis_actions`` and the estimator
            ``supports_interval_bounds`` (default ``True``; not with ``least_unsafe_fallback``).
        interval_leaf_size: blocks of at most this many candidates are evaluated exactly
            instead of split (default 700: 26 x 26 blocks of the paper grid). One bound call
            costs about as much as a thousand exact evaluations on a CPU core (fixed operator
            overhead), so splitting small blocks does not pay: on 2,000 states of a filtered
            BEAR rollout 700 took 19-22 s against 34-41 s with leaves of 16.
        infeasibility_precheck: on the fast path, prove the rows left after the rounds of
            draws (RANDOM; after the second round the 3%-accepted RANDOM state of
            ``benchmarks/filter_latency.py`` rarely needs it: 3.7 -> 1.5 ms, session 20) or
            the highest-mass chunks (DETERMINISTIC) infeasible with bounds over
            action boxes that hold every candidate (the
            ``2^(D * precheck_depth)`` index blocks of a grid with ``supports_action_bounds``,
            e.g. BEAR's, where they are at most ``MAX_PRECHECK_BLOCKS``; else
            ``grid_action_boxes``: the latent box, then its 16 sub-boxes for BCQ; default
            ``True``; used where the estimator ``supports_interval_bounds``; not with
            ``least_unsafe_fallback``, which needs the whole grid's logits).
        precheck_depth: halvings of every grid axis for the precheck's blocks (default 2: 16
            blocks of about 25 x 25 on the paper's BEAR grid, each within the default
            ``interval_leaf_size``, so a row the precheck leaves is decided by evaluating its
            blocks not proven unsafe). A bound call costs nearly the same for 1 block as for 16
            (operator overhead): on 200 full-grid states of a filtered PointGoal1 BEAR rollout
            (delta = 0.04) the blocks of depth 0 / 2 / 3 / 4 proved 0 / 86 / 94 / 99% of the
            infeasible ones, and on 300 of its 10-env steps the filter took 22.0 / 16.9 / 20.3
            ms per step at depth 0 / 2 / 3 (depth 4: 2.3x depth 2). 0: the whole grid as one
            box.
        accept_rate_samples: fast path, estimate ``("cpf", "accept_rate")`` from this many
            uniform draws of the grid in the rows it did not evaluate whole (default 0: NaN
            there; see the module docstring). RANDOM evaluates them for every row with its
            first round's draws (one estimator call), so every row is charged them in
            ``num_evaluated``; the rows decided on the whole grid report the exact rate.
        random_fallback: RANDOM fast path, how the rows that every round of draws rejected are
            decided: ``"search"`` (default): the candidates in descending-mass order until the
            inverse-CDF draw of eq. (3) is fixed (module docstring), or ``"full_grid"``: the
            exact safe set of the whole grid, then a draw from it. The same law; the search is
            1.26-1.32x faster on the states of a filtered PointGoal1 BEAR evaluation (module
            docstring).
        compile: evaluate the candidates with ``torch.compile`` of the estimator's
            :meth:`~torchrl_cpf.modules.safety_margin_estimator.SafetyMarginEstimator.unchecked_unsafe_logit_for_candidates`
            (``dynamic=True``: one graph for every batch of candidates), and the precheck's
            bounds with ``torch.compile`` of its
            :meth:`~torchrl_cpf.modules.safety_margin_estimator.SafetyMarginEstimator.unchecked_unsafe_logit_bounds`
            (the weights are inputs of the graph, so it follows every change of them), both
            compiled on first use (seconds; needs a C++ compiler on CPU; dynamo compiles again
            for every new shape or stride, so it pays only in long runs: docs/decisions.md).
            The same decisions up to the compiled kernel's float rounding (a candidate with
            ``d + b`` within a few ulps of 0 may flip; docs/decisions.md). Default ``False``.
        native: on a :class:`~torchrl_cpf.modules.gaussian_grid_candidates.GaussianGridCandidates`
            grid with a ReLU :class:`~torchrl_cpf.modules.safety_margin_estimator.SafetyMarginEstimator`,
            run the fast path's first round (RANDOM's first draws, DETERMINISTIC's first chunk)
            as one native call (:mod:`~torchrl_cpf.modules.native_first_round`, compiled with the
            C compiler on first use), and the fast path's other estimator evaluations there too;
            the rows the round leaves undecided are decided in the same call over the whole grid
            by the kernel's sweep (grids of at most ``SWEEP_MAX_CANDIDATES``; exact statistics),
            else the eager path continues from the round. The same law of decisions (exact:
            that module's docstring); about 30x less time than the full grid in states where
            the first round decides, 5-10x in the others. Default ``True``; it falls back to
            the eager path where the kernel cannot be built or does not apply.
        least_unsafe_fallback: also write ``("cpf", "least_unsafe_action")`` ``[*B, A]``: in
            an infeasible state the candidate of smallest raw ``d`` over the whole grid (the
            action the estimator expects to reduce the violation most), elsewhere the chosen
            action. ``DefaultActionTransform(fallback_key=...)`` uses it instead of a constant
            default action (default ``False``; see ``docs/decisions.md``).
        observation_key, action_key: entries read / written.

    A forward hook, pre-hook, replaced method or layer class with its own forward (a
    ``Linear`` subclass) on a module the filter evaluates (the estimator's network, a latent
    grid's decoder and perturbation) raises a ``ValueError`` at the call: the filter computes
    those networks through their layers and would not run it
    (:mod:`~torchrl_cpf.modules.forward_hook_check`).

    See the module docstring for the outputs.
    """

    def __init__(
        self,
        candidates: ProductCandidateGrid,
        estimator: torch.nn.Module,
        *,
        fast: bool = True,
        draws_per_round: Sequence[int] = (16, 256),
        concentrated_draws: float = 0.5,
        deterministic_chunk: int = 64,
        deterministic_first_chunk: int = 16,
        max_pairs_per_pass: int = 65_536,
        evaluation_chunk: int = 2_048,
        default_interaction_type: ExplorationType = ExplorationType.DETERMINISTIC,
        least_unsafe_fallback: bool = False,
        interval_pruning: bool = True,
        interval_leaf_size: int = 700,
        infeasibility_precheck: bool = True,
        precheck_depth: int = 2,
        accept_rate_samples: int = 0,
        random_fallback: str = "search",
        compile: bool = False,  # noqa: A002 (named after torch.compile)
        native: bool = True,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
    ) -> None:
        super().__init__()
        if not isinstance(candidates, ProductCandidateGrid):
            raise TypeError(
                "candidates must be a ProductCandidateGrid (GaussianGridCandidates or "
                f"LatentGridCandidates), got {type(candidates).__name__}"
            )
        if not callable(getattr(estimator, "predicted_unsafe_for_candidates", None)):
            raise TypeError(
                "estimator must provide predicted_unsafe_for_candidates(observation, actions) "
                f"(a SafetyMarginEstimator), got {type(estimator).__name__}"
            )
        self.least_unsafe_fallback = bool(least_unsafe_fallback)
        self.interval_pruning = bool(interval_pruning)
        self.infeasibility_precheck = bool(infeasibility_precheck)
        if isinstance(precheck_depth, bool) or not isinstance(precheck_depth, int) or not (
            0 <= precheck_depth <= 8
        ):
            raise ValueError(f"precheck_depth must be an int in [0, 8], got {precheck_depth!r}")
        self.precheck_depth = precheck_depth
        self._block_cache: dict = {}
        (self.interval_leaf_size,) = _check_int_sequence(
            "interval_leaf_size", [interval_leaf_size], False
        )
        if self.least_unsafe_fallback and not (
            callable(getattr(estimator, "unsafe_logit_for_candidates", None))
            and callable(getattr(estimator, "predicted_unsafe", None))
        ):
            raise TypeError(
                "least_unsafe_fallback=True needs an estimator with unsafe_logit_for_candidates "
                f"and predicted_unsafe (a SafetyMarginEstimator), got {type(estimator).__name__}"
            )
        if (
            isinstance(accept_rate_samples, bool)
            or not isinstance(accept_rate_samples, int)
            or accept_rate_samples < 0
        ):
            raise ValueError(
                f"accept_rate_samples must be a non-negative int, got {accept_rate_samples!r}"
            )
        self.accept_rate_samples = accept_rate_samples
        if random_fallback not in RANDOM_FALLBACKS:
            raise ValueError(
                f"random_fallback must be one of {RANDOM_FALLBACKS}, got {random_fallback!r}"
            )
        self.random_fallback = random_fallback
        self.draws_per_round = _check_int_sequence("draws_per_round", draws_per_round, True)
        if (
            isinstance(concentrated_draws, bool)
            or not isinstance(concentrated_draws, (int, float))
            or not 0.0 <= concentrated_draws < 1.0
        ):
            raise ValueError(
                f"concentrated_draws must be a number in [0, 1), got {concentrated_draws!r}"
            )
        self.concentrated_draws = float(concentrated_draws)
        (self.deterministic_chunk,) = _check_int_sequence(
            "deterministic_chunk", [deterministic_chunk], False
        )
        (self.deterministic_first_chunk,) = _check_int_sequence(
            "deterministic_first_chunk", [deterministic_first_chunk], False
        )
        (self.max_pairs_per_pass,) = _check_int_sequence(
            "max_pairs_per_pass", [max_pairs_per_pass], False
        )
        (self.evaluation_chunk,) = _check_int_sequence(
            "evaluation_chunk", [evaluation_chunk], False
        )
        self.candidates = candidates
        self.estimator = estimator
        # A SafetyMarginEstimator's inputs are checked once per call, and the candidates are
        # then evaluated without the per-evaluation checks (the same decisions)
        self._checks_inputs_once = callable(
            getattr(estimator, "unchecked_unsafe_logit_for_candidates", None)
        ) and callable(getattr(estimator, "check_candidate_inputs", None))
        if not isinstance(compile, bool):
            raise TypeError(f"compile must be a bool, got {compile!r}")
        if compile and not self._checks_inputs_once:
            raise TypeError(
                "compile=True needs an estimator with unchecked_unsafe_logit_for_candidates and "
                f"check_candidate_inputs (a SafetyMarginEstimator), got {type(estimator).__name__}"
            )
        self.compile = compile
        self._compiled_kernel = None
        if not isinstance(native, bool):
            raise TypeError(f"native must be a bool, got {native!r}")
        self.native = native
        self._native_round = None  # (grid, estimator, GaussianFirstRound), built on first use
        # the precheck's bounds are compiled too where the estimator separates their checks
        self._compiles_bounds = callable(
            getattr(estimator, "unchecked_unsafe_logit_bounds", None)
        ) and callable(getattr(estimator, "bound_parameters", None))
        self._compiled_bounds = None
        # rows the box precheck's coarsest level was tried on and proved (decayed), and the
        # proof calls since it was last tried: see _coarse_level_pays
        self._coarse_tried = self._coarse_proven = 0.0
        self._coarse_skipped = 0
        # (observation, _PreparedStates | None) during a decision: see _logit_calls
        self._prepared_states: tuple[torch.Tensor, _PreparedStates | None] | None = None
        self.fast = bool(fast)
        self.default_interaction_type = ExplorationType(default_interaction_type)
        self.observation_key = observation_key
        self.action_key = action_key
        in_keys = [observation_key]
        for key in candidates.in_keys:
            if key not in in_keys:
                in_keys.append(key)
        self.in_keys = in_keys
        self.out_keys = [
            action_key,
            INFEASIBLE_KEY,
            CANDIDATE_INDEX_KEY,
            ACCEPT_RATE_KEY,
            SAFE_MASS_KEY,
            ACCEPTED_MASS_FRACTION_KEY,
            GRID_OUTSIDE_MASS_KEY,
            GRID_EVALUATED_KEY,
            NUM_EVALUATED_KEY,
        ]
        if self.least_unsafe_fallback:
            self.out_keys.append(LEAST_UNSAFE_ACTION_KEY)

    # ------------------------------------------------------------------ evaluation helpers
    def _in_passes(
        self,
        evaluate: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        observation: torch.Tensor,
        actions: torch.Tensor,
    ) -> torch.Tensor:
        """``evaluate(observation, actions)`` ``[R, k]`` in calls of at most
        ``evaluation_chunk`` (state, candidate) pairs (whole rows, or parts of one row)."""
        rows, k = actions.shape[:2]
        limit = self.evaluation_chunk
        if rows * k <= limit:
            return evaluate(observation, actions)
        if k <= limit:
            per_call = limit // k
            return torch.cat(
                [
                    evaluate(observation[start : start + per_call], actions[start : start + per_call])
                    for start in range(0, rows, per_call)
                ]
            )
        return torch.cat(
            [
                torch.cat(
                    [
                        evaluate(observation[row : row + 1], actions[row : row + 1, c : c + limit])
                        for c in range(0, k, limit)
                    ],
                    dim=-1,
                )
                for row in range(rows)
            ]
        )

    def _prepares_states(self) -> bool:
        """The eager kernel is in use and the estimator can split off its per-state parts."""
        estimator = self.estimator
        return (self._checks_inputs_once and not self.compile
                and callable(getattr(estimator, "prepare_candidate_states", None))
                and callable(getattr(estimator, "unchecked_unsafe_logit_for_prepared", None)))

    def _logit_kernel(self) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """The estimator's unchecked ``d`` of candidates (the filter checks the inputs once per
        call), compiled on first use with ``compile=True``."""
        kernel = self.estimator.unchecked_unsafe_logit_for_candidates
        if not self.compile:
            return kernel
        if self._compiled_kernel is None:
            # dynamic: the rounds, chunks and leaf batches have many sizes; one graph serves all
            self._compiled_kernel = torch.compile(kernel, dynamic=True)
        return self._compiled_kernel

    def _bounds(self, observation: torch.Tensor, low: torch.Tensor,
                high: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The estimator's lower and upper bounds of ``d`` over the action boxes ``[R, m, A]``
        (the precheck's); with ``compile=True`` its unchecked bounds, compiled on first use."""
        estimator = self.estimator
        if not (self.compile and self._compiles_bounds):
            return estimator.unsafe_logit_bounds(observation, low, high)
        if self._compiled_bounds is None:
            self._compiled_bounds = torch.compile(estimator.unchecked_unsafe_logit_bounds,
                                                  dynamic=True)
        return self._compiled_bounds(observation, low, high, estimator.bound_parameters())

    def _safe(self, observation: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Predicted-safe mask ``[R, k]`` for ``observation [R, obs]``, ``actions [R, k, A]``."""
        estimator = self.estimator
        if not self._checks_inputs_once:
            return ~self._in_passes(estimator.predicted_unsafe_for_candidates, observation, actions)
        self.estimator._check_dtype(actions, "action")  # a Python comparison
        if self._uses_native_evaluation(actions.shape[0] * actions.shape[1]):
            safe = self._native_kernel().predicted_safe(observation, actions)
            if safe is not None:
                return safe
        logit = self._logit_calls(observation, actions)
        # d + b <= 0, False for a NaN d (predicted unsafe), as estimator.predicted_unsafe
        return logit + estimator.calibration_bias.to(logit.dtype) <= 0

    def _logit_calls(self, observation: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``d`` of the candidates in :meth:`_in_passes` calls. A call on all of the decision's
        states (the same tensor) that :meth:`_in_passes` does not split by rows reuses their
        per-state parts, computed on the first such call by the same operations on the same rows,
        so the numbers are those of the plain kernel bit for bit. A split call (more than one row
        and more than ``evaluation_chunk`` pairs) computes them per pass as before: a slice of a
        matrix product over all rows need not round like the product over the slice.

        The parts live on the module for the duration of one :meth:`forward` (identity-checked,
        cleared in ``finally``). Threads sharing one filter, or a nested call, stay correct (a
        mismatched entry falls back to the plain kernel) but may lose the reuse."""
        prepared = getattr(self, "_prepared_states", None)  # None: a filter pickled before it
        rows, k = actions.shape[:2]
        if (prepared is None or observation is not prepared[0]
                or (rows > 1 and rows * k > self.evaluation_chunk)):
            return self._in_passes(self._logit_kernel(), observation, actions)
        states = prepared[1]
        if states is None:
            states = _PreparedStates(self.estimator.prepare_candidate_states(observation))
            self.__dict__["_prepared_states"] = (observation, states)
        kernel = self.estimator.unchecked_unsafe_logit_for_prepared
        return self._in_passes(lambda part, a: kernel(part.parts, a), states, actions)

    def _logits(self, observation: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Raw ``d`` ``[R, k]`` of every candidate."""
        if not self._checks_inputs_once:
            return self._in_passes(self.estimator.unsafe_logit_for_candidates, observation, actions)
        self.estimator._check_dtype(actions, "action")  # a Python comparison
        return self._logit_calls(observation, actions)

    def _least_unsafe_rows(
        self, flat: TensorDictBase, rows: torch.Tensor, out: _Decisions
    ) -> None:
        """The whole grid's candidate of smallest ``d`` (NaN counts as +inf) for ``rows``."""
        per_pass = self._rows_per_pass(self.candidates.num_candidates)
        observation = flat.get(self.observation_key)
        for start in range(0, rows.numel(), per_pass):
            part = rows[start : start + per_pass]
            sub = flat[part]
            actions = self.candidates.candidate_actions(sub)
            self._store_least_unsafe(out, part, actions, self._logits(observation[part], actions))
            out.num_evaluated[part] += self.candidates.num_candidates

    @staticmethod
    def _store_least_unsafe(
        out: _Decisions, part: torch.Tensor, actions: torch.Tensor, logit: torch.Tensor
    ) -> None:
        """``out.least_unsafe_action[part]``: the candidate of smallest ``d`` (NaN as +inf)."""
        least = logit.nan_to_num(nan=float("inf")).argmin(-1)
        arange = torch.arange(part.numel(), device=least.device)
        out.least_unsafe_action[part] = actions[arange, least].to(out.action.dtype)

    def _interval_pruning_applies(self) -> bool:
        """Interval pruning is on and both the grid and the estimator give bounds."""
        return (
            self.interval_pruning
            and not self.least_unsafe_fallback
            and bool(getattr(self.estimator, "supports_interval_bounds", False))
            and self.candidates.supports_action_bounds
        )

    def _precheck_applies(self) -> bool:
        """The whole-grid infeasibility precheck is on and the estimator gives bounds."""
        return (
            self.infeasibility_precheck
            and not self.least_unsafe_fallback
            and bool(getattr(self.estimator, "supports_interval_bounds", False))
        )

    def _prove_infeasible(
        self, flat: TensorDictBase, rows: torch.Tensor, out: _Decisions, coarse: bool = True
    ) -> torch.Tensor:
        """Bool mask over ``rows``: the rows whose whole grid is provably predicted unsafe (one
        bound call over boxes that hold every candidate), marked infeasible in ``out``; all
        False where the check does not apply. On grids with block bounds every block of the
        other rows is kept, with its bounds, in ``out.bounded_blocks``. ``coarse``: the box
        precheck starts from the grid's coarsest level (see :meth:`_coarse_level_pays`)."""
        proven = torch.zeros(rows.numel(), dtype=torch.bool, device=rows.device)
        if not (rows.numel() and self._precheck_applies()):
            return proven
        sub = _take(flat, rows)
        observation = sub.get(self.observation_key)
        bias = self.estimator.calibration_bias.to(torch.float64)
        grid = self.candidates
        if self._block_precheck_applies():
            lo, hi = self._precheck_blocks(rows.device)  # [K, D]
            num_rows, num_blocks = rows.numel(), lo.shape[0]
            low, high = grid.shared_block_action_bounds(sub, lo, hi)  # [r, K, A]
            lower, upper = self._bounds(observation, low, high)  # [r, K]
            local = torch.arange(num_rows, device=rows.device).repeat_interleave(num_blocks)
            block_lo, block_hi = lo.repeat(num_rows, 1), hi.repeat(num_rows, 1)
            unsafe = lower + bias > _BOUND_TOLERANCE
            proven = unsafe.all(-1)
            out.num_evaluated[rows] += num_blocks
            # every block of the rows left, the proven-unsafe ones too, so that the branch and
            # bound sees this level as if it had bounded it itself
            kept = (~proven).repeat_interleave(num_blocks)
            out.bounded_blocks = (rows[local[kept]], block_lo[kept], block_hi[kept],
                                  lower.reshape(-1)[kept], upper.reshape(-1)[kept])
            out.precheck_block_unsafe = (rows[~proven], unsafe[~proven])
        else:
            self._prove_by_boxes(sub, observation, rows, bias, proven, out, coarse)
        if bool(proven.any()):
            out.mark_infeasible(rows[proven])
        return proven

    def _prove_by_boxes(self, sub: TensorDictBase, observation: torch.Tensor, rows: torch.Tensor,
                        bias: torch.Tensor, proven: torch.Tensor, out: _Decisions,
                        coarse: bool = True) -> None:
        """The box precheck of ``rows`` (``sub``, ``observation`` theirs): at each of the grid's
        ``precheck_box_levels`` (without the coarsest unless ``coarse``), coarse to fine, bound
        ``d`` over boxes whose union holds every candidate's action, for the rows the levels
        before left; sets ``proven`` where every box of a level clears ``-b``. The last level's
        unsafe boxes of the rows left go to ``out.precheck_box_unsafe`` where the grid tells
        which candidates each box holds."""
        grid = self.candidates
        left = torch.arange(rows.numel(), device=rows.device)  # positions in rows
        unsafe = level = None
        levels = grid.precheck_box_levels()
        if len(levels) > 1 and not coarse:
            levels = levels[1:]
        for depth, level in enumerate(levels):
            part = sub if left.numel() == rows.numel() else _take(sub, left)
            boxes = grid.grid_action_boxes(part, out.action.shape[-1], level)
            if boxes is None:
                return
            low, high = boxes  # [r, m, A]: every candidate's action lies in one of the m boxes
            bound = self._bounds(_take(observation, left), low, high)[0]
            unsafe = bound + bias.to(bound.dtype) > _BOUND_TOLERANCE
            out.num_evaluated[rows[left]] += low.shape[-2]
            now = unsafe.all(-1)
            proven[left[now]] = True
            if depth == 0 and len(levels) > 1 and coarse:  # how often the coarsest level proves
                self._coarse_tried = _COARSE_MEMORY * self._coarse_tried + left.numel()
                self._coarse_proven = _COARSE_MEMORY * self._coarse_proven + int(now.sum())
            left, unsafe = left[~now], unsafe[~now]
            if left.numel() == 0:
                return
        if self._interval_pruning_applies():  # its branch and bound decides the rows left
            return
        member = grid.box_membership(level, observation.dtype, observation.device)
        if member is not None and member.shape == (unsafe.shape[-1], grid.num_candidates):
            out.precheck_box_unsafe = (rows[left], unsafe, member)

    def _starts_coarse(self, num_rows: int) -> bool:
        """:meth:`_coarse_level_pays` where a precheck of ``num_rows`` rows will run, else
        ``True`` (nothing to decide, nothing counted)."""
        if num_rows == 0 or not self._precheck_applies():
            return True
        return self._coarse_level_pays()

    def _coarse_level_pays(self) -> bool:
        """Whether this decision's box precheck starts from the grid's coarsest level (and, on
        grids with ``precheck_before_rounds``, runs before the later rounds): while that level
        proves at least ``_COARSE_PAYS`` of the rows it is tried on (decayed counts, judged
        from ``_COARSE_MIN_ROWS`` rows on), and on every ``_COARSE_RETRY``-th call otherwise,
        so that the counts follow the states. Either
        way the decisions are the same (only which bounds are computed, and when, changes)."""
        tried = self._coarse_tried
        if tried < _COARSE_MIN_ROWS or self._coarse_proven >= _COARSE_PAYS * tried:
            return True
        self._coarse_skipped += 1
        if self._coarse_skipped < _COARSE_RETRY:
            return False
        self._coarse_skipped = 0
        return True

    def _block_precheck_applies(self) -> bool:
        """The precheck bounds index blocks: the grid bounds blocks and has at most
        ``MAX_PRECHECK_BLOCKS`` of them at ``precheck_depth`` (else its ``grid_action_boxes``)."""
        grid = self.candidates
        return bool(grid.supports_action_bounds) and (
            2 ** (grid.num_axes * self.precheck_depth) <= MAX_PRECHECK_BLOCKS
        )

    def _precheck_blocks(self, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """The grid's index blocks at ``precheck_depth`` (cached per device)."""
        return self._precheck_block_table(device)[:2]

    def _precheck_block_table(
        self, device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(lo [K, D], hi [K, D], member [n])``: the precheck's blocks and, for every
        candidate, the block that holds it (the blocks partition the grid), cached per device."""
        grid = self.candidates
        key = (grid.num_axes, grid.points_per_axis, self.precheck_depth, str(device))
        cached = self._block_cache.get(key)
        if cached is None:
            lo, hi = grid_blocks(*key[:3], device=device)
            member = block_mask(lo, hi, grid.points_per_axis).to(torch.int8).argmax(0)
            cached = (lo, hi, member)
            self._block_cache = {key: cached}
        return cached

    @staticmethod
    def _positions_in(rows: torch.Tensor, num_rows: int) -> torch.Tensor:
        """``[num_rows]``: the position of each flat row in ``rows``, -1 for rows not in it."""
        position = torch.full((num_rows,), -1, dtype=torch.long, device=rows.device)
        position[rows] = torch.arange(rows.numel(), device=rows.device)
        return position

    @staticmethod
    def _blocks_of(bounded: tuple[torch.Tensor, ...] | None, part: torch.Tensor,
                   num_rows: int) -> tuple[torch.Tensor, ...] | None:
        """The precheck's bounded blocks of the flat rows ``part``, re-indexed to positions in
        ``part``; ``None`` where the precheck did not bound every row of ``part``."""
        if bounded is None:
            return None
        local = CPFFilter._positions_in(part, num_rows)[bounded[0]]
        mine = local >= 0
        if torch.unique(local[mine]).numel() != part.numel():
            return None  # a row the precheck did not bound
        return (local[mine], *(t[mine] for t in bounded[1:]))

    def _rows_per_pass(self, candidates_per_row: int) -> int:
        return max(1, self.max_pairs_per_pass // max(candidates_per_row, 1))

    def _full_grid(
        self,
        flat: TensorDictBase,
        rows: torch.Tensor,
        random: bool,
        out: _Decisions,
        axis_log_mass: torch.Tensor,
    ) -> None:
        """Exact full-grid decision (and exact statistics) for ``rows`` of the flat batch (where
        the precheck bounded blocks of these rows, the branch and bound starts from them)."""
        n = self.candidates.num_candidates
        per_pass = self._rows_per_pass(n)
        observation = flat.get(self.observation_key)
        for start in range(0, rows.numel(), per_pass):
            part = rows[start : start + per_pass]
            sub = _take(flat, part)
            lm = self.candidates.candidate_log_mass(sub, _take(axis_log_mass, part))  # [r, n]
            actions = self.candidates.candidate_actions(sub)  # [r, n, A]
            obs_part = _take(observation, part)
            if self._interval_pruning_applies():
                grid = self.candidates

                def block_bounds(row, lo, hi, sub=sub):  # noqa: ANN001, ANN202
                    return grid.block_action_bounds(sub[row], lo, hi)

                def leaf_actions(row, index, sub=sub):  # noqa: ANN001, ANN202
                    flat_index = grid.axis_to_flat_index(index)
                    return grid.candidate_actions(sub[row], flat_index)

                safe, count = interval_safe_mask(
                    self.estimator,
                    obs_part,
                    grid_shape=(grid.num_axes, grid.points_per_axis),
                    block_bounds=block_bounds,
                    leaf_actions=leaf_actions,
                    leaf_size=self.interval_leaf_size,
                    max_pairs_per_pass=min(self.max_pairs_per_pass, self.evaluation_chunk),
                    bounded_blocks=self._blocks_of(out.bounded_blocks, part,
                                                   flat.batch_size[0]),
                    predicted_safe=self._safe,
                )
                out.num_evaluated[part] += count - n  # n is added below for every row
            elif out.least_unsafe_action is not None:
                logit = self._logits(obs_part, actions)
                safe = ~self.estimator.predicted_unsafe(logit)
                self._store_least_unsafe(out, part, actions, logit)
            else:
                safe = self._safe(obs_part, actions)
            safe_lm = lm.masked_fill(~safe, float("-inf"))
            safe_lse = torch.logsumexp(safe_lm, dim=-1)
            total_lse = torch.logsumexp(lm, dim=-1)
            feasible = safe_lse > float("-inf")
            if random:
                probs = torch.softmax(torch.where(feasible.unsqueeze(-1), safe_lm, lm), dim=-1)
                pick = torch.multinomial(probs, 1).squeeze(-1)
            else:
                pick = safe_lm.argmax(dim=-1)  # first maximal value: ties -> lowest index
            arange = torch.arange(part.numel(), device=pick.device)
            out.action[part] = actions[arange, pick].to(out.action.dtype)
            out.index[part] = torch.where(feasible, pick, torch.full_like(pick, -1))
            out.infeasible[part] = ~feasible
            out.accept_rate[part] = safe.to(torch.float64).mean(-1)
            out.safe_mass[part] = safe_lse.exp()
            out.accepted_mass_fraction[part] = torch.where(
                feasible, (safe_lse - total_lse).exp(), torch.zeros_like(safe_lse)
            )
            out.grid_evaluated[part] = True
            out.num_evaluated[part] += n

    def _fast_random(
        self, flat: TensorDictBase, out: _Decisions, axis_log_mass: torch.Tensor,
        alpha: torch.Tensor, first_round: Any = None,
    ) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
        """Rejection sampling rounds; returns the rows left for the fallback and every round's
        ``(rows, index)`` of draws (``alpha``: the grid's outside mass ``[N, 1]``). The native
        ``first_round`` (its draws and their decisions, of every row) replaces round 0."""
        observation = flat.get(self.observation_key)
        num_rows = observation.shape[0]
        device = observation.device
        remaining = torch.arange(num_rows, device=device)
        parked = remaining[:0]  # rows sent to the fallback before the last round
        safe_draws = total_draws = decided = None
        proved_early = False  # the infeasibility proof ran after the first round
        coarse = None  # asked once, where a proof runs: see _coarse_level_pays
        draws: list[tuple[torch.Tensor, torch.Tensor]] = []
        for round_index, k in enumerate(self.draws_per_round):
            if remaining.numel() == 0:
                break
            whole = remaining.numel() == num_rows  # first round: no indexing needed
            sub, sub_axis = _take(flat, remaining), _take(axis_log_mass, remaining)
            if round_index == 0 and first_round is not None:  # the native round, every row
                index = first_round.candidates
                actions = self.candidates.candidate_actions(sub, index)
                safe = first_round.safe
                uniform = False
                if first_round.accept_rate is not None:  # its uniform draws' safe share
                    out.accept_rate.copy_(first_round.accept_rate)
                    out.num_evaluated += self.accept_rate_samples
            else:
                index = self.candidates.sample_candidate_index(sub, k, sub_axis)  # [r, k]
                uniform = round_index == 0 and self.accept_rate_samples > 0
                if uniform:  # the accept-rate draws join the first round's estimator call
                    index = torch.cat([index, self._uniform_index(num_rows, device)], dim=-1)
                actions = self.candidates.candidate_actions(sub, index)  # [r, k (+ k_u), A]
                safe = self._safe(_take(observation, remaining), actions)
            if uniform:
                self._store_accept_rate(out, safe[:, k:])
                index, actions, safe = index[:, :k], actions[:, :k], safe[:, :k]
            hit = safe.any(-1)
            first = safe.to(torch.int8).argmax(-1)  # position of the first safe draw
            if round_index == 0 and bool(hit.all()):  # every row decided by its first round
                out.num_evaluated += k
                out.index.copy_(index.gather(-1, first.unsqueeze(-1)).squeeze(-1))
                picked = first.reshape(-1, 1, 1).expand(-1, 1, actions.shape[-1])
                out.action.copy_(actions.gather(1, picked).squeeze(1).to(out.action.dtype))
                fraction = safe.sum(-1, dtype=torch.float64) / k
                out.accepted_mass_fraction.copy_(fraction)
                out.safe_mass.copy_(fraction * (1.0 - alpha.squeeze(-1)))
                return remaining[:0], draws
            if safe_draws is None:
                safe_draws = torch.zeros(num_rows, dtype=torch.float64, device=device)
                total_draws = torch.zeros(num_rows, dtype=torch.float64, device=device)
                decided = torch.zeros(num_rows, dtype=torch.bool, device=device)
            num_hit = int(hit.sum())
            if whole:  # the rows are 0..N-1: whole-tensor updates, no index puts
                safe_draws += safe.sum(-1).to(torch.float64)
                total_draws += k
                out.num_evaluated += k
            else:
                safe_draws[remaining] += safe.sum(-1).to(torch.float64)
                total_draws[remaining] += k
                out.num_evaluated[remaining] += k
            if num_hit:
                rows_hit = remaining[hit]
                arange = torch.arange(rows_hit.numel(), device=device)
                out.index[rows_hit] = index[hit][arange, first[hit]]
                out.action[rows_hit] = actions[hit][arange, first[hit]].to(out.action.dtype)
                decided[rows_hit] = True
            draws.append((remaining, index))
            remaining = remaining[~hit]
            if round_index == 0 and remaining.numel() and len(self.draws_per_round) > 1:
                concentrated = self._few_distinct(index[remaining])  # round 0 is whole
                parked, remaining = remaining[concentrated], remaining[~concentrated]
                if self.candidates.precheck_before_rounds:
                    coarse = self._starts_coarse(remaining.numel() + parked.numel())
                if self.candidates.precheck_before_rounds and coarse:  # before the later rounds
                    proved_early = True
                    left = torch.cat([parked, remaining]).sort().values
                    proven = torch.zeros(num_rows, dtype=torch.bool, device=device)
                    proven[left[self._prove_infeasible(flat, left, out)]] = True
                    parked, remaining = parked[~proven[parked]], remaining[~proven[remaining]]
        if safe_draws is None:  # no rounds (draws_per_round=()) or no rows
            return remaining, draws
        fraction = safe_draws / total_draws.clamp_min(1.0)
        inside = 1.0 - alpha.squeeze(-1)
        out.accepted_mass_fraction[decided] = fraction[decided]
        out.safe_mass[decided] = (fraction * inside)[decided]
        if parked.numel():
            remaining = torch.cat([parked, remaining]).sort().values
        if proved_early:
            return remaining, draws
        # prove the rows that every round rejected infeasible, if possible (one bound call)
        if coarse is None:
            coarse = self._starts_coarse(remaining.numel())
        return remaining[~self._prove_infeasible(flat, remaining, out, coarse)], draws

    def _few_distinct(self, index: torch.Tensor) -> torch.Tensor:
        """Bool ``[r]``: the rows of draws ``index [r, k]`` that hit at most
        ``concentrated_draws * k`` distinct candidates."""
        ordered = index.sort(-1).values
        distinct = 1 + (ordered[:, 1:] != ordered[:, :-1]).sum(-1)  # at least 1
        return distinct <= math.floor(self.concentrated_draws * index.shape[-1])

    def _fast_deterministic(
        self, flat: TensorDictBase, out: _Decisions, axis_log_mass: torch.Tensor,
        first_round: Any = None,
    ) -> None:
        """Highest-mass-first search (exact; see the module docstring), in row chunks."""
        n = self.candidates.num_candidates
        num_rows = flat.batch_size[0]
        device = out.index.device
        if self.deterministic_chunk >= n:  # the first chunk would be the whole grid
            rows = torch.arange(num_rows, device=device)
            self._full_grid(flat, rows, False, out, axis_log_mass)
            return
        per_pass = self._rows_per_pass(n)  # bounds the [r, n] log-mass and sort buffers
        for start in range(0, num_rows, per_pass):
            rows = torch.arange(start, min(start + per_pass, num_rows), device=device)
            self._deterministic_rows(flat, rows, out, axis_log_mass, first_round)

    @staticmethod
    def _top_decisions(
        top_lm: torch.Tensor, top_index: torch.Tensor, safe: torch.Tensor, n: int,
        outside: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """For the ``k`` highest masses ``top_lm`` ``[r, k]`` (descending) at ``top_index`` and
        their ``safe`` mask: ``done`` (the full-grid answer is among them: a safe member's mass
        exceeds every mass outside them, so no candidate outside ties with it; ``outside [r]``
        bounds those masses, default the smallest member's), the ``chosen`` flat index (the
        safe member of largest mass, ties: lowest index) and its ``position`` ``[r]``."""
        best = top_lm.masked_fill(~safe, float("-inf")).max(dim=-1).values
        is_best = safe & (top_lm == best.unsqueeze(-1))
        chosen, position = torch.where(is_best, top_index, torch.full_like(top_index, n)).min(-1)
        done = (best > float("-inf")) & (best > (top_lm[:, -1] if outside is None else outside))
        return done, chosen, position

    def _head_of_chunk(
        self, out: _Decisions, rows: torch.Tensor, whole: bool, sub: TensorDictBase,
        observation: torch.Tensor, log_mass: torch.Tensor, top_lm: torch.Tensor,
        top_index: torch.Tensor,
    ) -> tuple[torch.Tensor, ...] | None:
        """DETERMINISTIC, eager path: the ``h = deterministic_first_chunk`` highest masses of
        the chunk ``top_lm``/``top_index`` ``[r, k]`` (``h < k``) of the flat ``rows`` (``sub``,
        ``observation``, ``log_mass`` theirs) first. A row is decided by them where a safe one's
        mass exceeds the ``h + 1``-th highest, ``top_lm[:, h]``: every mass outside them is at
        most that, so the full-grid answer is among them (:meth:`_top_decisions`); those rows
        are written to ``out``. Returns ``None`` where that is every row, else the other rows'
        ``(rows, sub, observation, log_mass, top_lm, top_index, actions, safe)``, the rest of
        their chunk evaluated after the head's (which are reused)."""
        head = self.deterministic_first_chunk
        index = top_index[:, :head]
        actions = self.candidates.candidate_actions(sub, index)
        safe = self._safe(observation, actions)
        done, chosen, position = self._top_decisions(top_lm[:, :head], index, safe,
                                                     self.candidates.num_candidates,
                                                     top_lm[:, head])
        if whole and bool(done.all()):  # every row decided by the head: no index puts
            self._store_every_row(out, head, chosen, position, actions)
            return None
        out.num_evaluated[rows] += head
        if bool(done.any()):
            self._store_top(out, rows, done, chosen, position, actions)
            keep = (~done).nonzero().squeeze(-1)
            if keep.numel() == 0:  # a pass of rows that is not the whole batch, all decided
                return None
            rows, sub, observation = rows[keep], _take(sub, keep), _take(observation, keep)
            log_mass, top_lm, top_index = log_mass[keep], top_lm[keep], top_index[keep]
            actions, safe = actions[keep], safe[keep]
        rest = self.candidates.candidate_actions(sub, top_index[:, head:])
        safe = torch.cat([safe, self._safe(observation, rest)], dim=-1)
        actions = torch.cat([actions, rest.to(actions.dtype)], dim=-2)
        return rows, sub, observation, log_mass, top_lm, top_index, actions, safe

    @staticmethod
    def _store_every_row(out: _Decisions, evaluated: int, chosen: torch.Tensor,
                         position: torch.Tensor, actions: torch.Tensor) -> None:
        """Write the decisions of every row of the batch (``rows`` 0..N-1, all decided after
        ``evaluated`` evaluations each), with whole-tensor copies instead of index puts."""
        out.num_evaluated += evaluated
        out.index.copy_(chosen)
        picked = position.reshape(-1, 1, 1).expand(-1, 1, actions.shape[-1])
        out.action.copy_(actions.gather(1, picked).squeeze(1).to(out.action.dtype))

    @staticmethod
    def _store_top(out: _Decisions, rows: torch.Tensor, done: torch.Tensor, chosen: torch.Tensor,
                   position: torch.Tensor, actions: torch.Tensor) -> None:
        """Write the decisions of the ``done`` rows among ``rows`` (flat indices)."""
        local = done.nonzero().squeeze(-1)
        out.index[rows[local]] = chosen[local]
        out.action[rows[local]] = actions[local, position[local]].to(out.action.dtype)

    def _deterministic_rows(
        self,
        flat: TensorDictBase,
        rows: torch.Tensor,
        out: _Decisions,
        axis_log_mass: torch.Tensor,
        first_round: Any = None,
    ) -> None:
        n = self.candidates.num_candidates
        k = self.deterministic_chunk
        device = rows.device
        whole = rows.numel() == flat.batch_size[0]  # rows are 0..N-1
        sub = _take(flat, rows)
        observation = sub.get(self.observation_key)
        log_mass = self.candidates.candidate_log_mass(sub, _take(axis_log_mass, rows))  # [r, n]
        # a filter pickled before deterministic_first_chunk existed: the whole chunk at once
        head = getattr(self, "deterministic_first_chunk", k) if first_round is None else k
        if first_round is not None:  # the native round: the k highest masses, descending
            top_index = _take(first_round.candidates, rows)
            top_lm = log_mass.gather(-1, top_index)
            safe = _take(first_round.safe, rows)
            actions = self.candidates.candidate_actions(sub, top_index)
        else:
            top_lm, top_index = log_mass.topk(k, dim=-1)  # sorted descending
            if head < k:  # the chunk's ``head`` highest masses alone first
                left = self._head_of_chunk(out, rows, whole, sub, observation, log_mass, top_lm,
                                           top_index)
                if left is None:
                    return
                rows, sub, observation, log_mass, top_lm, top_index, actions, safe = left
                whole = False
            else:
                actions = self.candidates.candidate_actions(sub, top_index)
                safe = self._safe(observation, actions)
        done, chosen, position = self._top_decisions(top_lm, top_index, safe, n)
        if whole and bool(done.all()):  # every row decided by the first chunk: no index puts
            self._store_every_row(out, k, chosen, position, actions)
            return
        out.num_evaluated[rows] += k - head if head < k else k
        self._store_top(out, rows, done, chosen, position, actions)
        remaining = (~done).nonzero().squeeze(-1)  # local row positions
        tested_index, tested_safe = top_index[remaining], safe[remaining]  # the last chunk's
        pruned = self._interval_pruning_applies()
        wide = 5 * k  # the second chunk: the 5k highest masses (the first chunk among them)
        if pruned and remaining.numel() and wide < n:
            top_lm, top_index = _take(log_mass, remaining).topk(wide, dim=-1)
            actions = self.candidates.candidate_actions(_take(sub, remaining), top_index)
            safe = self._safe(_take(observation, remaining), actions)
            done, chosen, position = self._top_decisions(top_lm, top_index, safe, n)
            out.num_evaluated[rows[remaining]] += wide
            self._store_top(out, rows[remaining], done, chosen, position, actions)
            tested_index, tested_safe = top_index[~done], safe[~done]
            remaining = remaining[~done]
        kept = ~self._prove_infeasible(flat, rows[remaining], out,
                                       self._starts_coarse(remaining.numel()))
        remaining, tested_index, tested_safe = remaining[kept], tested_index[kept], tested_safe[kept]
        if remaining.numel() == 0:
            return
        unsafe = self._proven_unsafe_candidates(rows[remaining], out, flat.batch_size[0])
        if unsafe is None and pruned:  # no blocks to skip: the branch and bound beats a search
            self._full_grid(flat, rows[remaining], False, out, axis_log_mass)
            return
        # Skipped: the candidates the last chunk found unsafe and those of the precheck's blocks
        # proven unsafe (all predicted unsafe, so the first safe candidate is the same).
        log_mass = _take(log_mass, remaining)
        skipped = torch.zeros_like(log_mass, dtype=torch.bool)
        skipped.scatter_(-1, tested_index, ~tested_safe)
        if unsafe is not None:
            skipped |= unsafe
        self._first_safe_search(flat, rows[remaining], _take(sub, remaining),
                                _take(observation, remaining), log_mass, skipped, out)

    def _search_rows(
        self, flat: TensorDictBase, rows: torch.Tensor, out: _Decisions,
        axis_log_mass: torch.Tensor, draws: list[tuple[torch.Tensor, torch.Tensor]],
    ) -> None:
        """RANDOM fallback for the flat ``rows`` that the rounds of draws left: the search in
        mass order (module docstring), without the candidates of the precheck's blocks proven
        unsafe and the rounds' ``draws`` (``(rows, index)`` per round: all rejected for these
        rows); the full grid's branch and bound where the precheck bounded no blocks."""
        if self.random_fallback == "full_grid":
            self._full_grid(flat, rows, True, out, axis_log_mass)
            return
        num_rows = flat.batch_size[0]
        skipped = self._proven_unsafe_candidates(rows, out, num_rows)
        if skipped is None and self._interval_pruning_applies():
            self._full_grid(flat, rows, True, out, axis_log_mass)
            return
        if skipped is None:
            skipped = torch.zeros(rows.numel(), self.candidates.num_candidates, dtype=torch.bool,
                                  device=rows.device)
        position = self._positions_in(rows, num_rows)
        for drawn_rows, index in draws:  # every draw of these rows was rejected
            at = position[drawn_rows]
            mine = at >= 0
            skipped[at[mine]] = skipped[at[mine]].scatter(-1, index[mine], True)
        observation = flat.get(self.observation_key)
        per_pass = self._rows_per_pass(self.candidates.num_candidates)
        for start in range(0, rows.numel(), per_pass):
            part = rows[start : start + per_pass]
            sub, part_axis = _take(flat, part), _take(axis_log_mass, part)
            log_mass = self.candidates.candidate_log_mass(sub, part_axis)  # [r, n]
            # the grid's mass is the product of its axes' masses: no pass over [r, n]
            log_total = torch.logsumexp(part_axis, -1).sum(-1)
            self._inverse_cdf_search(flat, part, sub, _take(observation, part), log_mass,
                                     log_total, skipped[start : start + per_pass], out)

    def _first_safe_search(
        self,
        flat: TensorDictBase,
        rows: torch.Tensor,
        sub: TensorDictBase,
        observation: torch.Tensor,
        log_mass: torch.Tensor,
        skipped: torch.Tensor,
        out: _Decisions,
    ) -> None:
        """DETERMINISTIC: decide the flat ``rows`` (``sub``, ``observation``, ``log_mass [r, n]``
        theirs) by the first safe candidate in stable descending-mass order (chunks growing
        4x), without the ``skipped`` ones (all predicted unsafe); a row that exhausts its
        candidates is infeasible."""
        device = log_mass.device
        zero_mass = log_mass == float("-inf")  # cells the full grid never picks
        unevaluated = (zero_mass & ~skipped).any(-1)  # their accept rate stays unknown
        open_lm = log_mass.masked_fill(skipped, float("-inf"))
        # Stable descending order: mass descending, then index ascending. Skipped candidates
        # and cells of zero mass sort last, past ``limit``.
        limit = (open_lm > float("-inf")).sum(-1)  # [r]: the candidates left to search
        width = int(limit.max()) if limit.numel() else 0
        if 2 * width <= open_lm.shape[-1]:  # most are skipped: sort only the open ones,
            # gathered in index order, so that the stable sort breaks ties as above
            index, compact_lm = self._open_in_index_order(open_lm, width)
            order = index.gather(
                -1, torch.sort(compact_lm, dim=-1, descending=True, stable=True).indices)
        else:
            order = torch.sort(open_lm, dim=-1, descending=True, stable=True).indices
        found = torch.zeros(rows.numel(), dtype=torch.bool, device=device)
        active = torch.arange(rows.numel(), device=device)
        active = active[limit[active] > 0]
        begin, size = 0, 4 * self.deterministic_chunk
        most = width  # int(limit[active].max()): active holds every row with limit > 0
        while active.numel():
            stop = min(begin + size, most)
            index = order[active, begin:stop]
            sub_actions = self.candidates.candidate_actions(_take(sub, active), index)
            position = torch.arange(begin, stop, device=device)
            sub_safe = self._safe(_take(observation, active), sub_actions)
            sub_safe &= position < limit[active].unsqueeze(-1)
            out.num_evaluated[rows[active]] += stop - begin
            hit = sub_safe.any(-1)
            first = sub_safe.to(torch.int8).argmax(-1)
            if bool(hit.any()):
                arange = torch.arange(int(hit.sum()), device=device)
                target = rows[active[hit]]
                out.index[target] = index[hit][arange, first[hit]]
                out.action[target] = sub_actions[hit][arange, first[hit]].to(out.action.dtype)
                found[active[hit]] = True
            active = active[~hit & (limit[active] > stop)]
            begin, size = stop, 4 * size
            if active.numel():
                most = int(limit[active].max())
        self._mark_exhausted(flat, rows, found, unevaluated, out)

    def _mark_exhausted(self, flat: TensorDictBase, rows: torch.Tensor, found: torch.Tensor,
                        unevaluated: torch.Tensor, out: _Decisions) -> None:
        """The searched ``rows`` not ``found`` evaluated every candidate left: infeasible."""
        exhausted = rows[~found]
        if exhausted.numel():
            out.mark_infeasible(rows[~found & ~unevaluated])
            out.mark_infeasible(rows[~found & unevaluated], accept_rate_known=False)
            if out.least_unsafe_action is not None:
                self._least_unsafe_rows(flat, exhausted, out)

    def _inverse_cdf_search(
        self,
        flat: TensorDictBase,
        rows: torch.Tensor,
        sub: TensorDictBase,
        observation: torch.Tensor,
        log_mass: torch.Tensor,
        log_total: torch.Tensor,
        skipped: torch.Tensor,
        out: _Decisions,
    ) -> None:
        """RANDOM: decide the flat ``rows`` by the inverse-CDF draw of eq. (3) over their
        candidates, without the ``skipped`` ones, in the order: the ``4k`` highest masses, the
        ``16k`` next (``topk``; ``8k`` then ``16k`` where the first chunk leaves at most 1% of
        every row's grid mass), then every candidate left in index order (an order that never
        depends on the row's own ``u``; ``k = deterministic_chunk``), stopping as soon as the
        candidates evaluated fix the draw whatever the others are (module docstring); a row
        that exhausts its candidates is infeasible. Also writes the rows' mass statistics, with
        ``log_total [r]`` the log mass of their grids
        (:meth:`_tail_mass_estimate`)."""
        device = log_mass.device
        num, n = log_mass.shape
        minus_inf = float("-inf")
        unevaluated = ((log_mass == minus_inf) & ~skipped).any(-1)
        # open: the log masses not yet searched (skipped ones and searched ones at -inf)
        open_lm = log_mass.masked_fill(skipped, minus_inf)
        limit = (open_lm > minus_inf).sum(-1)  # [r]: the candidates left to search
        order = torch.zeros(num, n, dtype=torch.long, device=device)  # search position -> index
        cumulative = torch.full_like(open_lm, minus_inf)  # log C_j at every searched position j
        log_u = torch.log1p(-torch.rand(num, dtype=open_lm.dtype, device=device))  # u in (0, 1]
        found = torch.zeros(num, dtype=torch.bool, device=device)
        found_safe = torch.full_like(log_total, minus_inf)  # C and T where a row was decided
        found_rest = torch.full_like(log_total, minus_inf)
        active = torch.arange(num, device=device)
        active = active[limit[active] > 0]
        begin, size, ranked = 0, 4 * self.deterministic_chunk, 0
        growth, ranked_chunks = 4, 2  # 4k, 16k, then the rest; steep rows: 4k, 8k, 16k
        while active.numel():
            whole = active.numel() == num  # every row: no gathers
            left = int((limit[active] - begin).max())
            active_lm = open_lm if whole else open_lm[active]
            if ranked < ranked_chunks and 2 * size < left:  # the highest masses left
                ranked += 1
                stop = begin + size
                chunk_lm, index = active_lm.topk(size, dim=-1)  # [a, w], descending
                rest = active_lm.scatter_(-1, index, minus_inf)  # not searched after it
                if not whole:
                    open_lm[active] = rest
                log_rest = torch.logsumexp(rest, -1)  # T, the mass not searched
                if ranked == 1 and bool(
                    (log_rest <= log_total[active] + _LOG_STEEP_REST_FRACTION).all()
                ):
                    # The first chunk holds all but a sliver of every row's grid mass: masses
                    # fall steeply past it, and a draw is fixed soon after the first safe
                    # candidate, so smaller chunks evaluate less (an order of the masses
                    # alone, never of u: the law is unchanged).
                    growth, ranked_chunks = 2, 3
            else:  # every candidate left, in index order (no sort of most of the grid)
                stop = begin + left
                index, chunk_lm = self._open_in_index_order(active_lm, left)
                log_rest = chunk_lm.new_full((active.numel(),), minus_inf)
            order[active, begin:stop] = index
            sub_actions = self.candidates.candidate_actions(_take(sub, active), index)
            position = torch.arange(begin, stop, device=device)
            sub_safe = self._safe(_take(observation, active), sub_actions)
            sub_safe &= position < limit[active].unsqueeze(-1)
            out.num_evaluated[rows[active]] += stop - begin
            chunk = torch.logcumsumexp(chunk_lm.masked_fill(~sub_safe, minus_inf), -1)
            if begin:
                chunk = torch.logaddexp(chunk, cumulative[active, begin - 1].unsqueeze(-1))
            cumulative[active, begin:stop] = chunk
            known, log_safe = cumulative[active, :stop], chunk[:, -1]  # C_j, C = C_stop
            # The draw is the first j with C_j >= u Z, and u Z lies in [u C, u (C + T)]: it is
            # fixed once both ends pick the same j.
            high = log_u[active] + torch.logaddexp(log_safe, log_rest)
            reach_high = known >= high.unsqueeze(-1)
            pick = (known >= (log_u[active] + log_safe).unsqueeze(-1)).to(torch.int8).argmax(-1)
            hit = (log_safe > minus_inf) & reach_high[:, -1] & (
                reach_high.to(torch.int8).argmax(-1) == pick)
            if bool(hit.any()):
                local = active[hit]
                chosen = order[local, pick[hit]]
                out.index[rows[local]] = chosen
                in_chunk = pick[hit] - begin  # where this chunk evaluated the draw, if it did
                if bool((in_chunk >= 0).all()):  # the usual case: its action is at hand
                    arange = torch.arange(local.numel(), device=device)
                    action = sub_actions[hit][arange, in_chunk]
                else:
                    action = self.candidates.candidate_actions(
                        _take(sub, local), chosen.unsqueeze(-1))[:, 0]
                out.action[rows[local]] = action.to(out.action.dtype)
                found[local] = True
                found_safe[local], found_rest[local] = log_safe[hit], log_rest[hit]
            active = active[~hit & (limit[active] > stop)]
            begin, size = stop, growth * size
        self._mark_exhausted(flat, rows, found, unevaluated, out)
        if bool(found.any()):  # a decided row's open_lm holds what it did not search
            local = found.nonzero().squeeze(-1)
            self._tail_mass_estimate(rows[local], _take(sub, local), _take(observation, local),
                                     _take(open_lm, local), found_safe[local], found_rest[local],
                                     log_total[local], out)

    @staticmethod
    def _open_in_index_order(open_lm: torch.Tensor,
                             width: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The candidates of finite ``open_lm [a, n]`` in index order, padded to ``width``:
        ``(index [a, width], log_mass [a, width])``, the padding at ``-inf``."""
        num, n = open_lm.shape
        is_open = open_lm > float("-inf")
        slot = (is_open.cumsum(-1) - 1).masked_fill(~is_open, width)  # width: a dump slot
        index = torch.zeros(num, width + 1, dtype=torch.long, device=open_lm.device)
        index.scatter_(-1, slot, torch.arange(n, device=open_lm.device).expand(num, n))
        index = index[:, :width]
        valid = torch.arange(width, device=open_lm.device) < is_open.sum(-1, keepdim=True)
        return index, open_lm.gather(-1, index).masked_fill(~valid, float("-inf"))

    def _tail_mass_estimate(
        self, rows: torch.Tensor, sub: TensorDictBase, observation: torch.Tensor,
        rest_lm: torch.Tensor, log_safe: torch.Tensor, log_rest: torch.Tensor,
        log_total: torch.Tensor, out: _Decisions,
    ) -> None:
        """``safe_mass`` and ``accepted_mass_fraction`` of rows the inverse-CDF search decided:
        the safe mass found ``C`` plus the mass ``T`` not searched (log masses ``rest_lm``)
        times the safe fraction of ``accept_rate_samples`` draws from it by mass (an unbiased
        estimate of ``p(S)``; exact where ``T = 0``; NaN where ``T > 0`` without draws). Where
        ``T < e^-50 C``, far below float64's rounding of ``C``, ``C + T f`` is ``C`` to that
        rounding whatever ``f`` is (and the float32 outputs are equal): no draws are made, and
        ``C`` is reported with or without them."""
        open_rest = (log_rest > float("-inf")) & (log_rest > log_safe + _LOG_NEGLIGIBLE_REST)
        k = self.accept_rate_samples
        if bool(open_rest.any()):
            if k:
                at = open_rest.nonzero().squeeze(-1)
                probs = torch.softmax(rest_lm[at], -1)
                index = torch.multinomial(probs, k, replacement=True)
                actions = self.candidates.candidate_actions(_take(sub, at), index)
                fraction = self._safe(_take(observation, at), actions).sum(
                    -1, dtype=torch.float64) / k
                log_safe = log_safe.clone()
                log_safe[at] = torch.logaddexp(log_safe[at], log_rest[at] + fraction.log())
                out.num_evaluated[rows[at]] += k
            else:
                log_safe = log_safe.masked_fill(open_rest, float("nan"))
        out.safe_mass[rows] = log_safe.exp()
        out.accepted_mass_fraction[rows] = (log_safe - log_total).exp()

    def _proven_unsafe_candidates(
        self, part: torch.Tensor, out: _Decisions, num_rows: int
    ) -> torch.Tensor | None:
        """Bool ``[len(part), n]``: the candidates of the precheck's blocks (or boxes) whose
        lower bound proves them predicted unsafe, for the flat rows ``part`` (one gather
        through the table of which block holds each candidate; for boxes, any unsafe box that
        holds it); ``None`` where the precheck did not bound every row of ``part``."""
        blocks = out.precheck_block_unsafe
        kept = blocks if blocks is not None else out.precheck_box_unsafe
        if kept is None:
            return None
        at = self._positions_in(kept[0], num_rows)[part]
        if bool((at < 0).any()):
            return None  # a row the precheck did not bound
        if blocks is not None:
            return blocks[1][at][:, self._precheck_block_table(part.device)[2]]
        _, box_unsafe, member = kept
        # a candidate is ruled out by any unsafe box that holds it
        return (box_unsafe[at].unsqueeze(-1) & member).any(-2)

    # ------------------------------------------------------------------ forward
    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the filtered action and the ``("cpf", ...)`` diagnostics (see module docstring).

        The decision runs under ``torch.inference_mode()`` (no autograd or version-counter
        bookkeeping: the same numbers, less time per decision where small operators dominate);
        every output is then copied to an ordinary tensor, so the caller may update it in place
        or use it in autograd as before. A custom estimator or grid must therefore not need
        autograd inside its evaluation (``torch.enable_grad()`` there fails under inference
        mode); the project's own never do."""
        self._check_networks_unhooked()
        batch = tensordict.batch_size
        mode = exploration_type()
        if mode is None:
            mode = self.default_interaction_type
        random = ExplorationType(mode) == ExplorationType.RANDOM
        first_round = self._native_decision(tensordict, random)
        if first_round is True:  # every row decided and written
            return tensordict
        inputs = tensordict.select(*self.in_keys, self.action_key, strict=False)
        # reshape(numel), not reshape(-1): tensordict maps -1 to 1 for batches like [2, 0]
        if len(batch) == 1:
            flat = inputs
        elif len(batch) == 0:  # one state (a deployed controller): unsqueeze is half a reshape
            flat = inputs.unsqueeze(0)
        else:
            flat = inputs.reshape(batch.numel())
        observation = flat.get(self.observation_key, None)
        if observation is None:
            raise KeyError(
                f"CPFFilter reads {self.observation_key!r}, which the tensordict lacks; it "
                f"holds {sorted(map(str, tensordict.keys(True, True)))}"
            )
        if observation.ndim != 2:
            raise ValueError(
                f"CPFFilter: {self.observation_key!r} must have shape [*batch, obs_dim] with "
                f"batch {tuple(batch)}, got {tuple(tensordict.get(self.observation_key).shape)}"
            )
        with torch.inference_mode():
            # the states' per-state estimator parts, computed once (see _logit_calls)
            # (through __dict__: nn.Module's __setattr__ costs microseconds per call)
            self.__dict__["_prepared_states"] = (
                (observation, None) if self._prepares_states() else None)
            try:
                out, action, alpha = self._decide(flat, observation, random, first_round)
            finally:
                self.__dict__["_prepared_states"] = None

        def shaped(value: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
            # outside inference mode a conversion gives an ordinary tensor; a clone does otherwise
            value = value.clone() if dtype in (None, value.dtype) else value.to(dtype)
            return value.reshape(*batch, *value.shape[1:])

        outputs = {
            INFEASIBLE_KEY: shaped(out.infeasible.unsqueeze(-1)),
            CANDIDATE_INDEX_KEY: shaped(out.index.unsqueeze(-1)),
            ACCEPT_RATE_KEY: shaped(out.accept_rate.unsqueeze(-1), torch.float32),
            SAFE_MASS_KEY: shaped(out.safe_mass.unsqueeze(-1), torch.float32),
            ACCEPTED_MASS_FRACTION_KEY: shaped(out.accepted_mass_fraction.unsqueeze(-1),
                                               torch.float32),
            GRID_OUTSIDE_MASS_KEY: shaped(alpha, torch.float32),
            GRID_EVALUATED_KEY: shaped(out.grid_evaluated.unsqueeze(-1)),
            NUM_EVALUATED_KEY: shaped(out.num_evaluated.unsqueeze(-1)),
        }
        if out.least_unsafe_action is not None:
            outputs[LEAST_UNSAFE_ACTION_KEY] = shaped(out.least_unsafe_action)
        _write_outputs(tensordict, self.action_key, shaped(action), outputs)
        return tensordict

    def _check_networks_unhooked(self) -> None:
        """The clear error for a forward hook, pre-hook, replaced method or layer class with
        its own forward on the networks the filter evaluates (:mod:`~torchrl_cpf.modules.forward_hook_check`: its evaluations,
        bounds and kernels compute their layers directly, so its decisions would not be the
        hooked network's). The filter's own hooks, and global module hooks, are fine."""
        modules = self.__dict__["_modules"]
        parts = filter_network_parts(modules.get("estimator"), modules.get("candidates"))
        if first_hooked_module(parts) is None:
            return
        names = hooked_module_names(parts)
        raise ValueError(
            f"CPFFilter: {', '.join(names)} {'has' if len(names) == 1 else 'have'} a forward "
            "hook, a forward pre-hook, an instance attribute replacing a method the filter "
            "computes, or a layer class with its own forward (e.g. a Linear subclass). The "
            "filter evaluates the estimator's and the grid's networks through their layers "
            "(shared per-state parts, interval bounds, native kernels) and never runs such "
            "code, so its decisions would differ from the network the calibration evaluated. "
            "Remove it (to observe activations, hook a copy of the network; for weight "
            "normalisation use torch.nn.utils.parametrizations); hooks on the CPFFilter itself "
            "are fine."
        )

    def _native_kernel(self) -> Any:
        """The native kernels for this grid and estimator (``GaussianFirstRound``, built on
        first use and again when either is replaced)."""
        cached = self.__dict__.get("_native_round")
        if cached is None or cached[0] is not self.candidates or cached[1] is not self.estimator:
            from torchrl_cpf.modules.native_first_round import GaussianFirstRound

            cached = (self.candidates, self.estimator,
                      GaussianFirstRound(self.candidates, self.estimator))
            self.__dict__["_native_round"] = cached
        return cached[2]

    def _uses_native_evaluation(self, pairs: int) -> bool:
        """The fast path's estimator evaluations try the native kernel (``native``): one
        thread, or few enough (state, candidate) pairs that torch's threads would not pay
        (the kernel itself declines an estimator it cannot compute)."""
        return (getattr(self, "native", False) and self.fast and not self.compile
                and (pairs <= _NATIVE_PAIRS_WITH_THREADS or torch.get_num_threads() == 1))

    def _native_decision(self, tensordict: TensorDictBase, random: bool) -> Any:
        """The native first round (``native``) of ``tensordict``'s flattened batch: ``True``
        where it decided every row (the outputs are written), its
        :class:`~torchrl_cpf.modules.native_first_round.FirstRound` where some rows are left
        for the eager path to continue from, ``None`` where it does not apply (the eager path
        decides from scratch and raises the clear errors for bad inputs: the kernel declines
        anything it does not check)."""
        if not (getattr(self, "native", False) and self.fast and not self.compile
                and not self.least_unsafe_fallback):
            return None
        grid = self.candidates
        if random:
            if not self.draws_per_round:
                return None
            k = self.draws_per_round[0]
        else:
            k = self.deterministic_chunk
            if k >= grid.num_candidates:
                return None
        first_round = self._native_kernel()
        if not first_round.grid_supported:  # the round checks the estimator itself
            return None
        batch = tensordict.batch_size
        observation = tensordict.get(self.observation_key, None)
        loc = tensordict.get(grid.loc_key, None)
        scale = tensordict.get(grid.scale_key, None)
        existing = tensordict.get(self.action_key, None)
        if (not isinstance(observation, torch.Tensor) or not isinstance(loc, torch.Tensor)
                or not isinstance(scale, torch.Tensor)
                or observation.shape[:-1] != batch or loc.shape[:-1] != batch
                or scale.shape[:-1] != batch or observation.ndim != len(batch) + 1
                or (existing is not None and existing.shape != (*batch, grid.action_dim))):
            return None  # the eager path names the problem
        rows = batch.numel()
        if len(batch) != 1:
            observation = observation.reshape(rows, observation.shape[-1])
            loc, scale = loc.reshape(rows, loc.shape[-1]), scale.reshape(rows, scale.shape[-1])
        # the rows the round leaves are decided over the whole grid by the kernel's sweep (eq. 3,
        # exact statistics) in the same call, the infeasible ones keeping the actor's action;
        # where the sweep declines, the eager path continues from the round
        if existing is not None:
            existing = existing if len(batch) == 1 else existing.reshape(rows, grid.action_dim)
        kept = (existing if existing is not None and existing.dtype == torch.float32
                and existing.device.type == "cpu" else None)  # what the kernel reads
        result = first_round(observation, loc, scale, random, k, self.accept_rate_samples,
                             sweep=True, keep_action=kept)
        if result is None or not result.complete:
            return result
        if existing is not None and kept is None and result.swept is not None:
            infeasible = result.infeasible
            if bool(infeasible.any()):  # they keep the actor's action
                result.action[infeasible] = existing[infeasible].to(result.action.dtype)
        if len(batch) == 1:
            def column(value: torch.Tensor) -> torch.Tensor:
                return value.unsqueeze(-1)
            action = result.action
        elif not batch:  # one state: the [1] statistics are its [1] columns already
            def column(value: torch.Tensor) -> torch.Tensor:
                return value
            action = result.action.reshape(result.action.shape[-1])
        else:
            def column(value: torch.Tensor) -> torch.Tensor:
                return value.reshape(*batch, 1)
            action = result.action.reshape(*batch, result.action.shape[-1])
        if result.swept is None:  # a grid too large to sweep, every row decided by the round
            infeasible = torch.zeros(rows, dtype=torch.bool)
            grid_evaluated = torch.zeros(rows, dtype=torch.bool)
        else:
            infeasible, grid_evaluated = result.infeasible, result.swept
        accept_rate = (torch.full((rows,), float("nan"), dtype=torch.float32)
                       if result.accept_rate is None else result.accept_rate)
        num_evaluated = result.num_evaluated
        if self.accept_rate_samples:
            num_evaluated += self.accept_rate_samples
        _write_outputs(tensordict, self.action_key, action, {
            INFEASIBLE_KEY: column(infeasible),
            CANDIDATE_INDEX_KEY: column(result.index),
            ACCEPT_RATE_KEY: column(accept_rate),
            SAFE_MASS_KEY: column(result.safe_mass),
            ACCEPTED_MASS_FRACTION_KEY: column(result.accepted_mass_fraction),
            GRID_OUTSIDE_MASS_KEY: column(result.alpha),
            GRID_EVALUATED_KEY: column(grid_evaluated),
            NUM_EVALUATED_KEY: column(num_evaluated),
        })
        return True

    def _decide(
        self, flat: TensorDictBase, observation: torch.Tensor, random: bool,
        first_round: Any = None,
    ) -> tuple[_Decisions, torch.Tensor, torch.Tensor]:
        """The decisions for the flat batch: ``(out, action [N, A], alpha [N, 1])``; with
        ``least_unsafe_fallback``, ``out.least_unsafe_action`` is the action for feasible rows
        too. ``first_round``: the native round (``FirstRound``) that the fast path continues
        from instead of its own first round."""
        # clear errors first
        axis_log_mass, alpha = self.candidates.checked_axis_log_mass_and_outside(flat)
        num_rows = observation.shape[0]
        device = observation.device
        action_dim = self._action_dim(flat)
        if self._checks_inputs_once:
            self.estimator.check_candidate_inputs(observation, action_dim)
        nan = torch.full((num_rows,), float("nan"), dtype=torch.float64, device=device)
        out = _Decisions(
            index=torch.full((num_rows,), -1, dtype=torch.long, device=device),
            action=torch.zeros(num_rows, action_dim, dtype=observation.dtype, device=device),
            infeasible=torch.zeros(num_rows, dtype=torch.bool, device=device),
            accept_rate=nan.clone(),
            safe_mass=nan.clone(),
            accepted_mass_fraction=nan.clone(),
            grid_evaluated=torch.zeros(num_rows, dtype=torch.bool, device=device),
            num_evaluated=torch.zeros(num_rows, dtype=torch.long, device=device),
        )
        if self.least_unsafe_fallback:
            out.least_unsafe_action = torch.zeros_like(out.action)
        if num_rows:
            if not self.fast:
                rows = torch.arange(num_rows, device=device)
                self._full_grid(flat, rows, random, out, axis_log_mass)
            else:
                self._fast(flat, out, axis_log_mass, random, alpha, first_round)
                if first_round is not None and not random:  # its decided rows needed fewer
                    decided = first_round.decided
                    out.num_evaluated[decided] = first_round.num_evaluated[decided]
                # RANDOM's first round evaluated the uniform draws with its own draws
                if self.accept_rate_samples and not (random and self.draws_per_round):
                    if first_round is not None and first_round.accept_rate is not None:
                        # the native round's uniform draws, where the grid was not evaluated
                        rows = ~out.grid_evaluated
                        out.accept_rate[rows] = first_round.accept_rate[rows].to(torch.float64)
                        out.num_evaluated[rows] += self.accept_rate_samples
                    else:
                        self._estimate_accept_rate(flat, out)
        action = self._infeasible_action(flat, out, axis_log_mass)
        if out.least_unsafe_action is not None:
            feasible = ~out.infeasible.unsqueeze(-1)
            out.least_unsafe_action = torch.where(feasible, out.action, out.least_unsafe_action)
        return out, action, alpha

    def _fast(
        self, flat: TensorDictBase, out: _Decisions, axis_log_mass: torch.Tensor, random: bool,
        alpha: torch.Tensor, first_round: Any = None,
    ) -> None:
        """The exact fast path of the module docstring for every row of ``flat``, from the
        native ``first_round`` where given."""
        if random:
            remaining, draws = self._fast_random(flat, out, axis_log_mass, alpha, first_round)
            if remaining.numel():
                self._search_rows(flat, remaining, out, axis_log_mass, draws)
        else:
            self._fast_deterministic(flat, out, axis_log_mass, first_round)

    def _uniform_index(self, num_rows: int, device: torch.device) -> torch.Tensor:
        """``accept_rate_samples`` flat indices per row, uniform over the grid."""
        return torch.randint(self.candidates.num_candidates, (num_rows, self.accept_rate_samples),
                             device=device)

    @staticmethod
    def _store_accept_rate(out: _Decisions, safe: torch.Tensor, rows: torch.Tensor | None = None
                           ) -> None:
        """The safe fraction of the uniform draws ``safe [r, k]`` as the accept rate of
        ``rows`` (default: every row), charged ``k`` evaluations; rows the full grid decides
        later overwrite it with the exact rate."""
        rate = safe.sum(-1, dtype=torch.float64) / safe.shape[-1]
        if rows is None:
            out.accept_rate.copy_(rate)
            out.num_evaluated += safe.shape[-1]
        else:
            out.accept_rate[rows] = rate
            out.num_evaluated[rows] += safe.shape[-1]

    def _estimate_accept_rate(self, flat: TensorDictBase, out: _Decisions) -> None:
        """Unbiased ``accept_rate`` from uniform draws where the grid was not evaluated whole."""
        rows = (~out.grid_evaluated).nonzero().squeeze(-1)
        if rows.numel() == 0:
            return
        index = self._uniform_index(rows.numel(), rows.device)
        actions = self.candidates.candidate_actions(_take(flat, rows), index)
        safe = self._safe(_take(flat.get(self.observation_key), rows), actions)
        self._store_accept_rate(out, safe, rows)

    def _action_dim(self, flat: TensorDictBase) -> int:
        try:
            width = int(self.candidates.action_dim)
        except AttributeError:  # a latent grid learns its action width from one decode
            device = flat.get(self.observation_key).device  # flat.device may be None
            probe = torch.zeros(1, 1, dtype=torch.long, device=device)
            width = int(self.candidates.candidate_actions(flat[:1], probe).shape[-1])
        existing = flat.get(self.action_key, None)
        if existing is not None and existing.shape[-1:] != (width,):
            raise ValueError(
                f"CPFFilter: the actor's {self.action_key!r} has shape {tuple(existing.shape)} "
                f"(flattened), but the candidates have action width {width}"
            )
        return width

    def _infeasible_action(
        self, flat: TensorDictBase, out: _Decisions, axis_log_mass: torch.Tensor
    ) -> torch.Tensor:
        """Infeasible rows keep the actor's action (or get the highest-mass candidate)."""
        rows = out.infeasible.nonzero().squeeze(-1)
        if rows.numel() == 0:
            return out.action
        existing = flat.get(self.action_key, None)
        action = out.action.clone()
        if existing is not None:
            if existing.shape != action.shape:
                raise ValueError(
                    f"CPFFilter: the actor's {self.action_key!r} has shape "
                    f"{tuple(existing.shape)} (flattened), expected {tuple(action.shape)}"
                )
            action[rows] = existing[rows].to(action.dtype)
        else:
            sub = _take(flat, rows)
            log_mass = self.candidates.candidate_log_mass(sub, _take(axis_log_mass, rows))
            mode_index = log_mass.argmax(-1, keepdim=True)
            candidates = self.candidates.candidate_actions(sub, mode_index)
            action[rows] = candidates[:, 0].to(action.dtype)
        return action

    def extra_repr(self) -> str:
        return (
            f"fast={self.fast}, draws_per_round={self.draws_per_round}, "
            f"concentrated_draws={self.concentrated_draws}, "
            f"deterministic_chunk={self.deterministic_chunk}, "
            f"deterministic_first_chunk={getattr(self, 'deterministic_first_chunk', None)}, "
            f"default_interaction_type={self.default_interaction_type.value!r}, "
            f"least_unsafe_fallback={self.least_unsafe_fallback}, "
            f"interval_pruning={self.interval_pruning}, "
            f"infeasibility_precheck={self.infeasibility_precheck}, "
            f"precheck_depth={self.precheck_depth}, "
            f"accept_rate_samples={self.accept_rate_samples}, "
            f"random_fallback={self.random_fallback!r}, compile={self.compile}, "
            f"native={self.native}"
        )

    def __getstate__(self) -> dict:
        state = dict(super().__getstate__())
        state["_compiled_kernel"] = None  # compiled again on first use (not picklable)
        state["_compiled_bounds"] = None
        state["_prepared_states"] = None  # a decision's own, never kept
        state["_native_round"] = None  # holds ctypes pointers: rebuilt on first use
        return state
