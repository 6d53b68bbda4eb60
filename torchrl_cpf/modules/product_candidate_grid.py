"""The common base of the candidate-action grids: a product grid with cell masses per axis.

Both candidate sets of the paper (Section V-B) are product grids: BEAR's grid in the actor's
pre-squash action space and BCQ's grid in the VAE's latent box. On each of the ``D`` axes there are
``P`` points, each point owns a cell (an interval), and the base-policy mass of a candidate is the
product over axes of the mass of its cells. :class:`ProductCandidateGrid` holds everything that
follows from that structure, so that :class:`~torchrl_cpf.modules.cpf_filter.CPFFilter` can work
with any grid through one small interface:

* :meth:`~ProductCandidateGrid.candidate_log_mass` -- log base mass of every candidate ``[*B, n]``
  (``n = P ** D``, float64, computed in log space so that no cell underflows to zero mass);
* :meth:`~ProductCandidateGrid.candidate_actions` -- the actions of all, or of selected, candidates;
* :meth:`~ProductCandidateGrid.sample_candidate_index` -- i.i.d. draws from the base mass
  restricted to the grid (one categorical draw per axis: exact because the mass is a product);
* :meth:`~ProductCandidateGrid.grid_outside_mass` -- ``alpha``, the base mass outside the grid.

Flat candidate indices are row-major over the axes: ``index = sum_d i_d * P ** (D - 1 - d)``.

Examples:
    >>> import torch
    >>> from torchrl_cpf.modules.product_candidate_grid import log_normal_cell_mass
    >>> lower = torch.tensor([-1.0, 40.0], dtype=torch.float64)
    >>> upper = torch.tensor([1.0, 41.0], dtype=torch.float64)
    >>> round(log_normal_cell_mass(lower, upper).exp()[0].item(), 10)  # P(-1 < X < 1)
    0.6826894921
    >>> bool(torch.isfinite(log_normal_cell_mass(lower, upper)[1]))  # far tail: no underflow
    True
"""
from __future__ import annotations

import abc

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

CANDIDATES_KEY = ("cpf", "candidates")
CANDIDATE_MASS_KEY = ("cpf", "candidate_mass")
GRID_OUTSIDE_MASS_KEY = ("cpf", "grid_outside_mass")


def log_normal_cell_mass(lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """``log(Phi(upper) - Phi(lower))`` for standardised bounds ``lower <= upper``.

    Accurate in both tails: cells right of zero are mirrored to the left (``Phi`` is symmetric),
    where ``log_ndtr`` is accurate, and the difference is taken as
    ``log Phi(hi) + log(-expm1(log Phi(lo) - log Phi(hi)))``. Infinite bounds are allowed
    (``lower = -inf`` gives ``log Phi(upper)``); an empty cell gives ``-inf``.

    Examples:
        >>> import torch
        >>> x = log_normal_cell_mass(torch.tensor([-float("inf")]), torch.tensor([0.0]))
        >>> round(x.exp().item(), 6)
        0.5
    """
    flip = lower > 0
    lo = torch.where(flip, -upper, lower)
    hi = torch.where(flip, -lower, upper)
    log_hi = torch.special.log_ndtr(hi)
    log_lo = torch.special.log_ndtr(lo)
    return log_hi + torch.log(-torch.expm1(log_lo - log_hi))


class ProductCandidateGrid(TensorDictModuleBase, abc.ABC):
    """Abstract product grid of candidate actions (see the module docstring).

    Subclasses set ``num_axes`` (``D``), ``points_per_axis`` (``P``), ``action_dim``, ``in_keys``
    and implement :meth:`axis_log_mass`, :meth:`axis_points`, :meth:`points_to_actions` and
    :meth:`validate_inputs`. Called as a module, a grid reads its ``in_keys`` and writes
    ``("cpf", "candidates")`` ``[*B, n, action_dim]``, ``("cpf", "candidate_mass")`` ``[*B, n]``
    (the base mass of each cell; they sum to ``1 - alpha``) and ``("cpf", "grid_outside_mass")``
    ``[*B, 1]`` (``alpha``), all in float32.
    """

    out_keys = [CANDIDATES_KEY, CANDIDATE_MASS_KEY, GRID_OUTSIDE_MASS_KEY]

    num_axes: int
    points_per_axis: int
    action_dim: int
    #: whether the filter's RANDOM fast path tries its infeasibility proof right after the first
    #: round of draws instead of after every round: worth it where a candidate costs far more
    #: than the proof (BCQ's decoded latent grid), not where it costs one estimator row (BEAR)
    precheck_before_rounds: bool = False

    @property
    def num_candidates(self) -> int:
        """``n = points_per_axis ** num_axes``."""
        return self.points_per_axis**self.num_axes

    # ------------------------------------------------------------------ subclass interface
    @abc.abstractmethod
    def validate_inputs(self, tensordict: TensorDictBase) -> None:
        """Raise a clear ``ValueError`` if the entries this grid reads are unusable."""

    @abc.abstractmethod
    def axis_log_mass(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Log mass of each axis cell, float64 ``[*B, D, P]`` (or broadcastable to it)."""

    @abc.abstractmethod
    def axis_points(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Coordinates of the grid points on each axis, ``[*B, D, P]`` (or broadcastable)."""

    @abc.abstractmethod
    def points_to_actions(self, tensordict: TensorDictBase, points: torch.Tensor) -> torch.Tensor:
        """Map grid coordinates ``[*B, k, D]`` to actions ``[*B, k, action_dim]``."""

    @property
    def supports_action_bounds(self) -> bool:
        """Whether :meth:`block_action_bounds` applies (default ``False``)."""
        return False

    def block_action_bounds(
        self, tensordict: TensorDictBase, lo: torch.Tensor, hi: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Float64 bounds ``[K, action_dim]`` of the actions of every candidate in the index
        blocks ``lo <= j < hi`` (``[K, D]``) at the states of ``tensordict`` (batch ``[K]``).
        Used by the filter's interval pruning; subclasses that support it override this."""
        raise NotImplementedError(f"{type(self).__name__} has no action bounds")

    def shared_block_action_bounds(
        self, tensordict: TensorDictBase, lo: torch.Tensor, hi: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`block_action_bounds` of the same blocks ``[K, D]`` at every state of
        ``tensordict`` (batch ``[R]``): ``[R, K, action_dim]``. Default: the states repeated
        ``K`` times; subclasses may compute it without the copies."""
        num_rows, num_blocks = tensordict.batch_size[0], lo.shape[0]
        device = lo.device
        rows = torch.arange(num_rows, device=device).repeat_interleave(num_blocks)
        low, high = self.block_action_bounds(tensordict[rows], lo.repeat(num_rows, 1),
                                             hi.repeat(num_rows, 1))
        shape = (num_rows, num_blocks, low.shape[-1])
        return low.reshape(shape), high.reshape(shape)

    def grid_action_box(
        self, tensordict: TensorDictBase, action_dim: int
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Float64 bounds ``[K, action_dim]`` that hold every candidate's action at the states of
        ``tensordict`` (batch ``[K]``), or ``None`` where the grid cannot bound them. Default:
        the whole grid as one block of :meth:`block_action_bounds`."""
        if not self.supports_action_bounds:
            return None
        num_rows = tensordict.batch_size[0]
        # the device of the data, not tensordict.device (None for a TensorDict made without one)
        device = tensordict.get(self.in_keys[0]).device
        lo = torch.zeros(num_rows, self.num_axes, dtype=torch.long, device=device)
        return self.block_action_bounds(tensordict, lo, torch.full_like(lo, self.points_per_axis))

    def grid_action_boxes(
        self, tensordict: TensorDictBase, action_dim: int, splits: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Float64 boxes ``[K, m, action_dim]`` whose union holds every candidate's action at
        the states of ``tensordict`` (batch ``[K]``), or ``None``; the filter proves a state
        infeasible when ``d`` is bounded above ``-b`` on every box. ``splits``: one of
        :meth:`precheck_box_levels`. Default: the single box of :meth:`grid_action_box`."""
        box = self.grid_action_box(tensordict, action_dim)
        return None if box is None else (box[0].unsqueeze(-2), box[1].unsqueeze(-2))

    def precheck_box_levels(self) -> tuple[int | None, ...]:
        """The ``splits`` arguments of :meth:`grid_action_boxes` that the infeasibility proof
        tries in turn, coarse to fine, each on the states the one before left (default: one
        level)."""
        return (None,)

    def box_membership(self, splits: int | None, dtype: torch.dtype,
                       device: torch.device) -> torch.Tensor | None:
        """Bool ``[m, n]``: the candidates whose action lies in each box of
        :meth:`grid_action_boxes` at ``splits``, or ``None`` (default) where the grid cannot
        tell; a box proven unsafe then rules out its candidates."""
        return None

    # ------------------------------------------------------------------ derived quantities
    def _batch_shape(self, tensordict: TensorDictBase) -> torch.Size:
        return tensordict.batch_size

    def _expanded(self, tensor: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        batch = self._batch_shape(tensordict)
        return tensor.expand(*batch, *tensor.shape[-2:])

    def _index_powers(self, device: torch.device) -> torch.Tensor:
        """``[P^(D-1), ..., P, 1]`` (int64), cached per device: the row-major strides."""
        cache = self.__dict__.setdefault("_index_powers_cache", {})
        key = (self.num_axes, self.points_per_axis, str(device))
        powers = cache.get(key)
        if powers is None:
            powers = self.points_per_axis ** torch.arange(
                self.num_axes - 1, -1, -1, device=device
            )
            cache[key] = powers
        return powers

    def __getstate__(self) -> dict:
        state = dict(super().__getstate__())
        for cache in ("_index_powers_cache", "_axis_index_cache"):  # rebuilt on first use
            state.pop(cache, None)
        return state

    def flat_to_axis_index(self, index: torch.Tensor) -> torch.Tensor:
        """Row-major flat candidate index ``[..., k]`` -> per-axis index ``[..., k, D]``;
        ``index`` must lie in ``[0, num_candidates)`` (out of range: an ``IndexError`` for grids
        with a table, undefined for larger ones)."""
        table = self._axis_index_table(index.device)
        if table is not None:  # one gather instead of an int64 division and a remainder
            return table.index_select(0, index.reshape(-1)).reshape(*index.shape, self.num_axes)
        powers = self._index_powers(index.device)
        return torch.div(index.unsqueeze(-1), powers, rounding_mode="floor") % self.points_per_axis

    def _axis_index_table(self, device: torch.device) -> torch.Tensor | None:
        """Every candidate's per-axis index ``[n, D]`` (int64), cached per device; ``None``
        for grids of more than ``2 ** 20`` index entries (then computed per call)."""
        if self.num_candidates * self.num_axes > 2**20:
            return None
        cache = self.__dict__.setdefault("_axis_index_cache", {})
        key = (self.num_axes, self.points_per_axis, str(device))
        table = cache.get(key)
        if table is None:
            flat = torch.arange(self.num_candidates, device=device).unsqueeze(-1)
            powers = self._index_powers(device)
            table = torch.div(flat, powers, rounding_mode="floor") % self.points_per_axis
            cache[key] = table
        return table

    def axis_to_flat_index(self, axis_index: torch.Tensor) -> torch.Tensor:
        """Per-axis index ``[..., k, D]`` -> row-major flat index ``[..., k]``."""
        return (axis_index * self._index_powers(axis_index.device)).sum(-1)

    def _outer_sum(self, per_axis: torch.Tensor) -> torch.Tensor:
        """``[*B, D, P] -> [*B, P ** D]`` with entry ``sum_d per_axis[d, i_d]`` (row-major)."""
        total = per_axis[..., 0, :]
        for axis in range(1, self.num_axes):
            total = (total.unsqueeze(-1) + per_axis[..., axis, :].unsqueeze(-2)).flatten(-2)
        return total

    def _check_mass(self, axis_log_mass: torch.Tensor) -> None:
        inside_log = torch.logsumexp(axis_log_mass, dim=-1).sum(-1)  # [*B]
        bad = ~(inside_log > float("-inf"))  # zero mass, or NaN
        if bool(bad.any()):
            first = tuple(int(i) for i in bad.nonzero()[0]) if bad.ndim else ()
            value = float(inside_log[first].exp()) if bad.ndim else float(inside_log.exp())
            raise ValueError(
                f"{type(self).__name__}: the candidate grid holds zero base-policy mass "
                f"(total cell mass {value!r}, grid_outside_mass 1.0) at batch index {first}; "
                "the grid is far too narrow for the policy's spread (or its inputs are not "
                "finite), so no candidate can represent the base policy"
            )

    def checked_axis_log_mass(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Validate the inputs and the grid's mass; return the per-axis log masses ``[*B, D, P]``.

        Callers that query a grid several times for the same states (the filter) compute this
        once and pass it as ``axis_log_mass=`` to the methods below.
        """
        return self.checked_axis_log_mass_and_outside(tensordict)[0]

    def checked_axis_log_mass_and_outside(
        self, tensordict: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`checked_axis_log_mass` and :meth:`grid_outside_mass` (``[*B, 1]``) from one
        log-sum-exp over the cells."""
        fine = self.inputs_fine(tensordict)
        if fine is None or fine is False:  # no cheap test, or one that failed on shapes
            self.validate_inputs(tensordict)
        axis_log_mass = self._expanded(self.axis_log_mass(tensordict), tensordict)
        inside_log = torch.logsumexp(axis_log_mass, dim=-1).sum(-1)
        ok = (inside_log > float("-inf")).all()  # False for zero mass or NaN
        if fine is not None:
            ok = ok & fine
        if not bool(ok):  # one host sync when all is well; the checks name the problem
            if fine is not None:  # (without a cheap test the inputs were validated above)
                self.validate_inputs(tensordict)
            self._check_mass(axis_log_mass)
        return axis_log_mass, self._outside_mass(inside_log.unsqueeze(-1))

    def inputs_fine(self, tensordict: TensorDictBase) -> torch.Tensor | bool | None:
        """A bool tensor, ``True`` iff :meth:`validate_inputs` would pass, computed without a
        host sync; ``False`` where a shape is wrong; ``None`` (the default) where the grid has
        no such test. In the last two cases :meth:`checked_axis_log_mass` calls
        ``validate_inputs`` first."""
        return None

    def candidate_log_mass(
        self, tensordict: TensorDictBase, axis_log_mass: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Log base mass of every candidate, float64 ``[*B, n]``; validates the inputs."""
        if axis_log_mass is None:
            axis_log_mass = self.checked_axis_log_mass(tensordict)
        return self._outer_sum(axis_log_mass)

    def grid_outside_mass(
        self, tensordict: TensorDictBase, axis_log_mass: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``alpha = 1 - (mass of the grid's cells)``, float64 ``[*B, 1]``.

        Computed as ``-expm1(sum_d log(mass of axis d's cells))``, accurate for small alpha.
        """
        if axis_log_mass is None:
            axis_log_mass = self._expanded(self.axis_log_mass(tensordict), tensordict)
        return self._outside_mass(torch.logsumexp(axis_log_mass, dim=-1).sum(-1, keepdim=True))

    @staticmethod
    def _outside_mass(inside_log: torch.Tensor) -> torch.Tensor:
        return (-torch.expm1(inside_log)).clamp(0.0, 1.0) + 0.0  # + 0.0: no negative zero

    def candidate_points(
        self, tensordict: TensorDictBase, index: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Grid coordinates of all candidates ``[*B, n, D]`` or of ``index`` ``[*B, k, D]``."""
        points = self._expanded(self.axis_points(tensordict), tensordict)  # [*B, D, P]
        batch = points.shape[:-2]
        if index is None:
            grids = []
            for axis in range(self.num_axes):
                shape = [1] * self.num_axes
                shape[axis] = self.points_per_axis
                grid = points[..., axis, :].reshape(*batch, *shape)
                grids.append(grid.expand(*batch, *([self.points_per_axis] * self.num_axes)))
            return torch.stack(grids, dim=-1).reshape(*batch, self.num_candidates, self.num_axes)
        axis_index = self.flat_to_axis_index(index)  # [*B, k, D]
        # each axis' points gathered by its indices: [*B, D, k], then candidates first
        chosen = torch.gather(points, -1, axis_index.transpose(-1, -2))
        return chosen.transpose(-1, -2).contiguous()

    def candidate_actions(
        self, tensordict: TensorDictBase, index: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Actions of all candidates ``[*B, n, action_dim]`` or of ``index`` ``[*B, k]``."""
        return self.points_to_actions(tensordict, self.candidate_points(tensordict, index))

    def sample_candidate_index(
        self,
        tensordict: TensorDictBase,
        num_samples: int,
        axis_log_mass: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``num_samples`` i.i.d. flat indices ``[*B, num_samples]`` from the grid's base mass.

        The mass of a candidate is the product of its axis cells' masses, so drawing each axis
        index independently from its normalised cell masses draws the flat index from the
        normalised candidate masses exactly.
        """
        if axis_log_mass is None:
            axis_log_mass = self.checked_axis_log_mass(tensordict)
        batch = axis_log_mass.shape[:-2]
        probs = torch.softmax(axis_log_mass, dim=-1).reshape(-1, self.points_per_axis)
        draws = torch.multinomial(probs, num_samples, replacement=True)  # [prod(B) * D, k]
        axis_index = draws.reshape(*batch, self.num_axes, num_samples).transpose(-1, -2)
        return self.axis_to_flat_index(axis_index)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the full candidate set, its masses and ``alpha`` (float32)."""
        axis_log_mass = self.checked_axis_log_mass(tensordict)
        log_mass = self.candidate_log_mass(tensordict, axis_log_mass)
        alpha = self.grid_outside_mass(tensordict, axis_log_mass)
        actions = self.candidate_actions(tensordict)
        tensordict.set(CANDIDATES_KEY, actions.to(torch.float32))
        tensordict.set(CANDIDATE_MASS_KEY, log_mass.exp().to(torch.float32))
        tensordict.set(GRID_OUTSIDE_MASS_KEY, alpha.to(torch.float32))
        return tensordict


def check_finite_entry(tensor: torch.Tensor, name: str, owner: str) -> None:
    """Raise a ``ValueError`` naming ``name`` and the first bad value if ``tensor`` is not finite.

    Examples:
        >>> import torch
        >>> check_finite_entry(torch.zeros(2), "loc", "Grid")
    """
    bad = ~torch.isfinite(tensor)
    if bool(bad.any()):
        where = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(
            f"{owner}: {name!r} must be finite, got {tensor[where].item()!r} at index {where} "
            f"({int(bad.sum())} non-finite entries of {tensor.numel()})"
        )


__all__ = [
    "CANDIDATES_KEY",
    "CANDIDATE_MASS_KEY",
    "GRID_OUTSIDE_MASS_KEY",
    "ProductCandidateGrid",
    "check_finite_entry",
    "log_normal_cell_mass",
]
