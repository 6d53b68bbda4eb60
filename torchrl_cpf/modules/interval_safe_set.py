r"""The exact predicted-safe set of a product action grid, found by branch and bound.

Deciding that a state is infeasible (no candidate predicted safe) takes, done naively, one
estimator evaluation per candidate: 10,201 for the paper's BEAR grid. Most infeasible states are
infeasible by a wide margin (the robot is already inside or about to enter a hazard whatever it
does), and an interval bound proves it for a whole block of candidates at once.

:func:`interval_safe_mask` works on grids whose candidate action ``k`` depends only on the
grid coordinate of axis ``k``, monotonically (``GaussianGridCandidates``: ``a_k = tanh(mu_k +
offset_j)``). A block of consecutive indices on every axis is then an action box
``[a(lo), a(hi)]``. Starting from the whole grid, each block gets the lower bound
``L <= min_{a in box} d(s, a) <= max_{a in box} d(s, a) <= U`` of
:meth:`~torchrl_cpf.modules.safety_margin_estimator.SafetyMarginEstimator.unsafe_logit_bounds`;
a block with ``L + b > tolerance`` holds no predicted-safe candidate (every ``d + b > 0``) and is
dropped, a block with ``U + b <= -tolerance`` holds only predicted-safe candidates and is
accepted whole; the others are halved on every axis until they hold at most ``leaf_size``
candidates, whose decisions are then computed exactly with the estimator, as the full grid
would. The result is the full grid's predicted-safe mask: a dropped block is provably unsafe,
an accepted block provably safe, every other candidate is evaluated; only the blocks that the
boundary of the safe set crosses are split down to leaves. The bounds already hold the float32
network's own rounding (:mod:`~torchrl_cpf.modules.interval_bounds`), so the comparison with
``-b`` needs no slack: ``tolerance`` defaults to 0 (a positive value only makes pruning more
conservative).

Examples:
    >>> import torch
    >>> from torchrl_cpf.modules.interval_safe_set import interval_safe_mask
    >>> from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
    >>> _ = torch.manual_seed(0)
    >>> est = SafetyMarginEstimator(4, 2, [2, 3], hidden_sizes=[16, 16])
    >>> est.set_calibration_bias(0.05)
    >>> obs = torch.randn(3, 4)
    >>> axis = torch.tanh(torch.linspace(-2, 2, 41)).expand(3, 2, 41)  # [R, D, P]
    >>> safe, evaluated = interval_safe_mask(est, obs, axis, leaf_size=64)
    >>> a = torch.stack(torch.meshgrid(axis[0, 0], axis[0, 1], indexing="ij"), -1).reshape(-1, 2)
    >>> full = ~est.predicted_unsafe_for_candidates(obs, a.expand(3, -1, 2))
    >>> bool((safe == full).all()), safe.shape
    (True, torch.Size([3, 1681]))
"""
from __future__ import annotations

from collections.abc import Callable

import torch

#: ``(row [K], lo [K, D], hi [K, D]) -> (low, high)`` action bounds ``[K, action_dim]``.
BlockBounds = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
#: ``(row [L], index [L, M, D]) -> actions [L, M, action_dim]``.
LeafActions = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
#: ``(observation [L, obs], actions [L, M, action_dim]) -> bool [L, M]``: predicted safe.
PredictedSafe = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

__all__ = ["interval_safe_mask", "axis_block_bounds", "block_mask", "grid_blocks"]


def _split(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Halve every axis of the blocks ``[lo, hi)`` ``[K, D]``: ``[K * 2^D, D]`` (empty kept)."""
    mid = (lo + hi + 1) // 2  # an axis of one index keeps it in the lower half
    num_axes = lo.shape[-1]
    children_lo, children_hi = [], []
    for corner in range(2**num_axes):
        bits = [(corner >> axis) & 1 for axis in range(num_axes)]
        upper = torch.tensor(bits, dtype=torch.bool, device=lo.device)
        children_lo.append(torch.where(upper, mid, lo))
        children_hi.append(torch.where(upper, hi, mid))
    return torch.stack(children_lo, 1).reshape(-1, num_axes), torch.stack(
        children_hi, 1
    ).reshape(-1, num_axes)


def grid_blocks(
    num_axes: int, points: int, depth: int, device: torch.device | str | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The non-empty blocks ``[lo, hi)`` ``[K, D]`` of a ``points^num_axes`` grid after
    ``depth`` halvings of every axis (the blocks :func:`interval_safe_mask` bounds at that
    level; ``K <= 2^(D * depth)``).

    Examples:
        >>> lo, hi = grid_blocks(2, 5, 1)
        >>> lo.tolist(), hi.tolist()
        ([[0, 0], [3, 0], [0, 3], [3, 3]], [[3, 3], [5, 3], [3, 5], [5, 5]])
    """
    if depth < 0:
        raise ValueError(f"depth must be >= 0, got {depth!r}")
    lo = torch.zeros(1, num_axes, dtype=torch.long, device=device)
    hi = torch.full((1, num_axes), points, dtype=torch.long, device=device)
    for _ in range(depth):
        lo, hi = _split(lo, hi)
        nonempty = (hi > lo).all(-1)
        lo, hi = lo[nonempty], hi[nonempty]
    return lo, hi


def _check_bounded_blocks(blocks: tuple, rows: int, num_axes: int, points: int) -> None:
    """Clear errors for ``interval_safe_mask(bounded_blocks=...)``."""
    form = "(row [K] int64, lo [K, D] int64, hi [K, D] int64, lower [K], upper [K])"
    if not isinstance(blocks, (tuple, list)) or len(blocks) != 5 or not all(
        isinstance(t, torch.Tensor) for t in blocks
    ):
        raise ValueError(f"bounded_blocks must be five tensors {form}, got {blocks!r:.200}")
    row, lo, hi, lower, upper = blocks
    k = row.shape[0] if row.ndim == 1 else -1
    shapes_ok = (
        row.ndim == 1 and lower.shape == (k,) and upper.shape == (k,)
        and lo.shape == (k, num_axes) and hi.shape == (k, num_axes)
    )
    if not shapes_ok:
        raise ValueError(
            f"bounded_blocks must be {form} with D = {num_axes}, got shapes "
            f"{[tuple(t.shape) for t in blocks]}"
        )
    if any(t.dtype != torch.long for t in (row, lo, hi)):
        raise ValueError(f"bounded_blocks: row, lo and hi must be int64 {form}")
    if k and (int(row.min()) < 0 or int(row.max()) >= rows):
        raise ValueError(f"bounded_blocks: row must lie in [0, {rows}), the observation's rows")
    if k and (bool((lo < 0).any()) or bool((hi > points).any()) or bool((hi <= lo).any())):
        raise ValueError(f"bounded_blocks: blocks must satisfy 0 <= lo < hi <= {points}")


def block_mask(lo: torch.Tensor, hi: torch.Tensor, points: int) -> torch.Tensor:
    """Bool ``[K, points^D]``: the row-major flat indices inside each block ``[lo, hi)``.

    Examples:
        >>> import torch
        >>> block_mask(torch.tensor([[0, 1]]), torch.tensor([[1, 3]]), 3).int().tolist()
        [[0, 1, 1, 0, 0, 0, 0, 0, 0]]
    """
    grid = torch.arange(points, device=lo.device)
    inside = (grid >= lo.unsqueeze(-1)) & (grid < hi.unsqueeze(-1))  # [K, D, P]
    mask = inside[:, 0]
    for axis in range(1, lo.shape[-1]):
        mask = (mask.unsqueeze(-1) & inside[:, axis].unsqueeze(-2)).flatten(1)
    return mask


def _safe_in_passes(predicted_safe: "PredictedSafe", observation: torch.Tensor,
                    actions: torch.Tensor, width: int) -> torch.Tensor:
    """``d + b <= 0`` of candidates ``[R, M, A]`` at ``observation [R, obs]``, at most ``width``
    candidates per row in one estimator call."""
    return torch.cat(
        [predicted_safe(observation, actions[:, c : c + width])
         for c in range(0, actions.shape[1], width)],
        dim=-1,
    )


def _evaluate_blocks(
    predicted_safe: "PredictedSafe",
    observation: torch.Tensor,
    row: torch.Tensor,
    lo: torch.Tensor,
    hi: torch.Tensor,
    leaf_actions: "LeafActions",
    powers: torch.Tensor,
    safe: torch.Tensor,
    evaluated: torch.Tensor,
    max_pairs_per_pass: int,
) -> None:
    """Evaluate every candidate of the blocks exactly; write ``safe`` and count them.

    Small blocks are evaluated as a padded batch across rows (one pass holds many blocks);
    blocks of more than a quarter of a pass (after a level where the bounds decided little)
    are gathered per row into one list of that row's candidates instead, evaluated in full
    passes like the plain grid (padding and one short tail pass per block cost ~50% there)."""
    device = observation.device
    # Every block as a padded list of its candidates (per-axis offsets).
    extent = (hi - lo).amax(0)  # [D] the largest block extent per axis
    grids = torch.meshgrid(*[torch.arange(int(e), device=device) for e in extent], indexing="ij")
    offsets = torch.stack([g.reshape(-1) for g in grids], -1)  # [M, D]
    index = lo.unsqueeze(1) + offsets.unsqueeze(0)  # [L, M, D]
    valid = (index < hi.unsqueeze(1)).all(-1)  # [L, M]
    if 4 * offsets.shape[0] > max_pairs_per_pass:
        _evaluate_rows(predicted_safe, observation, row, index, valid, leaf_actions, powers, safe,
                       evaluated, max_pairs_per_pass)
        return
    index = torch.minimum(index, (hi - 1).unsqueeze(1))  # padded entries repeat a valid one
    per_pass = max(1, max_pairs_per_pass // offsets.shape[0])

    def leaves_safe(start: int) -> torch.Tensor:
        part = row[start : start + per_pass]
        actions = leaf_actions(part, index[start : start + per_pass]).to(observation.dtype)
        return _safe_in_passes(predicted_safe, observation[part], actions, max_pairs_per_pass)

    block_safe = torch.cat([leaves_safe(start) for start in range(0, row.numel(), per_pass)])
    flat = (index * powers).sum(-1)  # [L, M]
    block_safe &= valid
    safe[row.unsqueeze(1).expand_as(flat)[valid], flat[valid]] = block_safe[valid]
    evaluated.index_add_(0, row, valid.sum(-1))


def _evaluate_rows(
    predicted_safe: "PredictedSafe",
    observation: torch.Tensor,
    row: torch.Tensor,
    index: torch.Tensor,
    valid: torch.Tensor,
    leaf_actions: "LeafActions",
    powers: torch.Tensor,
    safe: torch.Tensor,
    evaluated: torch.Tensor,
    max_pairs_per_pass: int,
) -> None:
    """:func:`_evaluate_blocks` for large blocks: each row's valid candidates in one list."""
    for r in torch.unique(row).tolist():
        mine = row == r
        coords = index[mine][valid[mine]]  # [K, D] every candidate of this row's blocks
        at = torch.tensor([r], device=row.device)
        actions = leaf_actions(at, coords.unsqueeze(0)).to(observation.dtype)  # [1, K, A]
        row_safe = _safe_in_passes(predicted_safe, observation[at], actions, max_pairs_per_pass)
        safe[r, (coords * powers).sum(-1)] = row_safe[0]
        evaluated[r] += coords.shape[0]


def axis_block_bounds(axis_actions: torch.Tensor) -> tuple[BlockBounds, LeafActions]:
    """``block_bounds`` for a grid whose action ``k`` is the non-decreasing ``axis_actions[:, k]``
    (``[R, D, P]``): the actions at each block's first and last points."""

    def block_bounds(
        row: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        table = axis_actions[row].to(torch.float64)  # [K, D, P]
        low = table.gather(-1, lo.unsqueeze(-1)).squeeze(-1)
        high = table.gather(-1, (hi - 1).unsqueeze(-1)).squeeze(-1)
        return low, high

    def leaf_actions(row: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        table = axis_actions[row]  # [L, D, P]
        return torch.stack(
            [table[:, k, :].gather(-1, index[..., k]) for k in range(index.shape[-1])], -1
        )

    return block_bounds, leaf_actions


@torch.no_grad()
def interval_safe_mask(
    estimator: torch.nn.Module,
    observation: torch.Tensor,
    axis_actions: torch.Tensor | None = None,
    *,
    grid_shape: tuple[int, int] | None = None,
    block_bounds: BlockBounds | None = None,
    leaf_actions: LeafActions | None = None,
    leaf_size: int = 16,
    tolerance: float = 0.0,
    max_pairs_per_pass: int = 65_536,
    min_decided_fraction: float = 0.25,
    skip_whole_grid: bool = False,
    bounded_blocks: tuple[torch.Tensor, ...] | None = None,
    predicted_safe: PredictedSafe | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Predicted-safe mask of every candidate of a product grid (module docstring).

    Args:
        estimator: a ``SafetyMarginEstimator`` with ``supports_interval_bounds``.
        observation: ``[R, obs_dim]``.
        axis_actions: ``[R, D, P]``, the action value of each grid point on each axis,
            non-decreasing along ``P``; candidate ``(j_1, ..., j_D)`` (row-major flat index) is
            the action ``(axis_actions[:, 0, j_1], ..., axis_actions[:, D-1, j_D])``. Or, for
            any other grid, give ``grid_shape``, ``block_bounds`` and ``leaf_actions`` instead.

    Keyword Args:
        grid_shape: ``(D, P)``: axes and points per axis (with ``block_bounds``).
        block_bounds: ``(row [K], lo [K, D], hi [K, D]) -> (low, high)`` ``[K, action_dim]``,
            bounds of the actions of every candidate in the index blocks ``lo <= j < hi`` at
            the states ``row``.
        leaf_actions: ``(row [L], index [L, M, D]) -> actions [L, M, action_dim]``.
        leaf_size: blocks of at most this many candidates are evaluated exactly.
        tolerance: a block is dropped only if its bound exceeds ``-bias`` by this much.
        max_pairs_per_pass: memory bound of one estimator pass over leaf candidates.
        min_decided_fraction: below the first level, when fewer than this fraction of a
            level's blocks are dropped or accepted, the remaining blocks are evaluated whole
            instead of split further (the same mask; it only bounds the cost where the interval
            bounds are loose: at most one level of bounds more than the plain grid).
        skip_whole_grid: start from the grid's ``2^D`` halves instead of bounding the whole
            grid first (for callers that have just bounded it; the mask is the same).
        bounded_blocks: ``(row, lo, hi, lower, upper)``: start from every block of one level
            (the whole grid, or its blocks after some halvings, :func:`grid_blocks`) at the
            states ``row`` (int64 in ``[0, R)``), with the bounds the caller computed for them
            (``unsafe_logit_bounds``, ``[K]`` each), instead of from the whole grid; a state's
            blocks that are left out count as proven unsafe. Their bounds are not counted again
            in ``num_evaluated``.
        predicted_safe: ``(observation [L, obs], actions [L, M, A]) -> bool [L, M]``, the exact
            decisions of the leaf candidates (default
            ``~estimator.predicted_unsafe_for_candidates``; the filter passes its own, which
            skips the per-call input checks and may be compiled).

    Returns:
        ``(safe, num_evaluated)``: bool ``[R, P^D]`` (``d + b <= 0`` exactly where the full grid
        says so) and int64 ``[R]``, the candidates evaluated plus the blocks bounded per row.
    """
    if axis_actions is not None:
        if axis_actions.ndim != 3:
            raise ValueError(
                f"interval_safe_mask needs axis_actions [R, D, P], got {tuple(axis_actions.shape)}"
            )
        grid_shape = tuple(axis_actions.shape[1:])
        block_bounds, leaf_actions = axis_block_bounds(axis_actions)
    elif grid_shape is None or block_bounds is None or leaf_actions is None:
        raise ValueError("give axis_actions, or grid_shape with block_bounds and leaf_actions")
    if observation.ndim != 2:
        raise ValueError(
            f"interval_safe_mask needs observation [R, obs_dim], got {tuple(observation.shape)}"
        )
    if leaf_size < 1:
        raise ValueError(f"leaf_size must be >= 1, got {leaf_size!r}")
    rows = observation.shape[0]
    num_axes, points = (int(v) for v in grid_shape)
    device = observation.device
    n = points**num_axes
    safe = torch.zeros(rows, n, dtype=torch.bool, device=device)
    evaluated = torch.zeros(rows, dtype=torch.long, device=device)
    if rows == 0:
        return safe, evaluated
    bias = estimator.calibration_bias.to(torch.float64)
    if predicted_safe is None:
        def predicted_safe(o: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
            return ~estimator.predicted_unsafe_for_candidates(o, a)
    powers = points ** torch.arange(num_axes - 1, -1, -1, device=device)

    row = torch.arange(rows, device=device)
    lo = torch.zeros(rows, num_axes, dtype=torch.long, device=device)
    hi = torch.full((rows, num_axes), points, dtype=torch.long, device=device)
    leaves: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    safe_blocks = torch.zeros(rows, n, dtype=torch.int32, device=device)
    depth = 0
    given = None
    if bounded_blocks is not None:
        _check_bounded_blocks(bounded_blocks, rows, num_axes, points)
        row, lo, hi, *given = bounded_blocks
        depth = 0 if bool((hi - lo == points).all()) else 1  # the whole grid is level 0
    elif skip_whole_grid and n > 1:
        lo, hi = _split(lo, hi)
        row = row.repeat_interleave(2**num_axes)
        nonempty = (hi > lo).all(-1)
        row, lo, hi = row[nonempty], lo[nonempty], hi[nonempty]
        depth = 1
    while row.numel():
        if given is not None:  # the caller's bounds of this level
            lower, upper = (t.to(torch.float64) for t in given)
            given = None
        else:
            low, high = block_bounds(row, lo, hi)
            lower, upper = estimator.unsafe_logit_bounds(
                observation[row], low.unsqueeze(1), high.unsqueeze(1)
            )
            lower, upper = lower.squeeze(1), upper.squeeze(1)
            evaluated.index_add_(0, row, torch.ones_like(row))
        all_safe = upper + bias <= -tolerance  # every candidate of the block is safe
        if bool(all_safe.any()):
            mask = block_mask(lo[all_safe], hi[all_safe], points)
            safe_blocks.index_add_(0, row[all_safe], mask.to(torch.int32))
        # NaN bounds: kept and split (never dropped, never accepted on a NaN)
        keep = ~(lower + bias > tolerance) & ~all_safe
        decided = 1.0 - float(keep.sum()) / keep.numel()
        row, lo, hi = row[keep], lo[keep], hi[keep]
        if depth > 0 and decided < min_decided_fraction:
            # The bounds no longer decide blocks (too loose here): splitting further would cost
            # more bounds than it saves evaluations, so evaluate the remaining blocks whole.
            leaves.append((row, lo, hi))
            break
        size = (hi - lo).prod(-1)
        leaf = size <= leaf_size
        leaves.append((row[leaf], lo[leaf], hi[leaf]))
        row, lo, hi = row[~leaf], lo[~leaf], hi[~leaf]
        if row.numel():
            lo, hi = _split(lo, hi)
            row = row.repeat_interleave(2**num_axes)
            nonempty = (hi > lo).all(-1)
            row, lo, hi = row[nonempty], lo[nonempty], hi[nonempty]
        depth += 1

    safe |= safe_blocks > 0
    for row, lo, hi in leaves:
        if row.numel():
            _evaluate_blocks(predicted_safe, observation, row, lo, hi, leaf_actions, powers, safe,
                             evaluated, max_pairs_per_pass)
    return safe, evaluated
