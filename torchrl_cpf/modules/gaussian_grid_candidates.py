"""BEAR's candidate actions: a grid around the actor's pre-squash Gaussian mean (paper V-B).

The BEAR actor outputs a Gaussian ``N(loc, diag(scale^2))`` in pre-squash space and the action
``tanh(x)``. The candidates are the grid ``loc + {-w, -w + step, ..., w}^D`` (``w`` = half width;
the paper's ``w = 2``, ``step = 0.04``: ``101 x 101 = 10,201`` candidates for ``D = 2``), each
point ``x`` owns the cell ``[x - step/2, x + step/2]`` per axis, its base mass is the Gaussian mass
of that cell (a product over axes of normal-CDF differences), and its action is ``tanh(x)``.
The cells cover ``[loc - w - step/2, loc + w + step/2]``; the Gaussian mass outside that box is
``alpha`` (``("cpf", "grid_outside_mass")``).

Because the mass of a cell only depends on its offset from ``loc`` and on ``scale``, the per-axis
masses are ``P`` numbers per axis and the ``P ** D`` candidate masses are their outer product: the
grid costs ``O(D * P)`` normal-CDF evaluations, not ``O(P ** D)``.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
    >>> grid = GaussianGridCandidates(action_dim=2)
    >>> grid.num_candidates
    10201
    >>> td = TensorDict({"loc": torch.zeros(3, 2), "scale": torch.full((3, 2), 0.5)}, [3])
    >>> td = grid(td)
    >>> td["cpf", "candidates"].shape, td["cpf", "candidate_mass"].shape
    (torch.Size([3, 10201, 2]), torch.Size([3, 10201]))
    >>> mass = td["cpf", "candidate_mass"].double().sum(-1) + td["cpf", "grid_outside_mass"][:, 0]
    >>> bool(torch.allclose(mass, torch.ones(3, dtype=torch.float64), atol=1e-5))
    True
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_cpf.modules.interval_bounds import elementwise_error, widen
from torchrl_cpf.modules.product_candidate_grid import (
    ProductCandidateGrid,
    check_finite_entry,
    log_normal_cell_mass,
)
from torchrl_cpf.utils.argument_checks import check_positive_int


class GaussianGridCandidates(ProductCandidateGrid):
    """Grid of candidate actions around a (pre-squash) diagonal Gaussian policy.

    Args:
        action_dim: ``D``, the width of ``loc``/``scale`` and of the actions.

    Keyword Args:
        half_width: ``w``, the grid spans ``loc +- w`` per axis (paper: 2.0).
        step: grid interval (paper: 0.04). ``2 * half_width / step`` must be an integer.
        loc_key, scale_key: where the actor writes the pre-squash mean and standard deviation.
        squash: ``"tanh"`` (BEAR's tanh-Gaussian, the default) or ``None`` (identity, for a
            plain Gaussian policy).

    Reads ``loc``/``scale`` ``[*B, D]``; see :class:`ProductCandidateGrid` for the outputs and the
    interface the filter uses. With ``D = 2`` and the defaults the flat index of the candidate at
    axis indices ``(i, j)`` is ``101 * i + j``.
    """

    def __init__(
        self,
        action_dim: int,
        *,
        half_width: float = 2.0,
        step: float = 0.04,
        loc_key: NestedKey = "loc",
        scale_key: NestedKey = "scale",
        squash: str | None = "tanh",
    ) -> None:
        super().__init__()
        check_positive_int("action_dim", action_dim)
        for name, value in (("half_width", half_width), ("step", step)):
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        intervals = 2.0 * half_width / step
        if abs(intervals - round(intervals)) > 1e-6 * max(1.0, intervals):
            raise ValueError(
                f"2 * half_width / step must be an integer so that the grid is symmetric around "
                f"loc, got half_width={half_width!r}, step={step!r} (ratio {intervals!r})"
            )
        if squash not in ("tanh", None):
            raise ValueError(f"squash must be 'tanh' or None, got {squash!r}")
        self.action_dim = action_dim
        self.num_axes = action_dim
        self.points_per_axis = int(round(intervals)) + 1
        self.half_width = float(half_width)
        self.step = float(step)
        self.squash = squash
        self.loc_key = loc_key
        self.scale_key = scale_key
        self.in_keys = [loc_key, scale_key]
        offsets = torch.linspace(-half_width, half_width, self.points_per_axis, dtype=torch.float64)
        self.register_buffer("offsets", offsets, persistent=False)

    def _loc_scale(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        loc = tensordict.get(self.loc_key, None)
        scale = tensordict.get(self.scale_key, None)
        for key, value in ((self.loc_key, loc), (self.scale_key, scale)):
            if value is None:
                raise KeyError(
                    f"{type(self).__name__} reads {key!r} (the actor's pre-squash Gaussian), "
                    f"which the tensordict lacks; it holds "
                    f"{sorted(map(str, tensordict.keys(True, True)))}"
                )
        return loc, scale

    def inputs_fine(self, tensordict: TensorDictBase) -> torch.Tensor | bool:
        """``loc`` and ``scale`` of width ``action_dim``, finite, and ``scale > 0``: a bool
        tensor (no host sync), or ``False`` for a wrong width."""
        loc, scale = self._loc_scale(tensordict)
        if loc.shape[-1:] != (self.action_dim,) or scale.shape[-1:] != (self.action_dim,):
            return False
        # loc * 0 == 0 is isfinite(loc) (inf * 0 and NaN are NaN) in two cheap kernels instead
        # of isfinite's five; 0 < scale < inf also rejects a NaN scale
        return (loc * 0 == 0).all() & ((scale > 0) & (scale < math.inf)).all()

    def validate_inputs(self, tensordict: TensorDictBase) -> None:
        """``loc``/``scale`` must have width ``action_dim``, be finite, and ``scale > 0``."""
        owner = type(self).__name__
        loc, scale = self._loc_scale(tensordict)
        # one host sync when the values are fine; the checks below name the first bad entry
        fine = bool(self.inputs_fine(tensordict))
        for name, value in ((self.loc_key, loc), (self.scale_key, scale)):
            if value.shape[-1:] != (self.action_dim,):
                raise ValueError(
                    f"{owner}: {name!r} must have last dimension action_dim={self.action_dim}, "
                    f"got shape {tuple(value.shape)}"
                )
            if not fine:
                check_finite_entry(value, str(name), owner)
        if not fine and bool((scale <= 0).any()):
            raise ValueError(
                f"{owner}: {self.scale_key!r} must be positive, got min {scale.min().item()!r}"
            )

    def axis_log_mass(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Log Gaussian mass of each axis cell, ``[*B, D, P]`` float64."""
        return self.axis_log_mass_of_scale(self._loc_scale(tensordict)[1])

    def axis_log_mass_of_scale(self, scale: torch.Tensor) -> torch.Tensor:
        """:meth:`axis_log_mass` from the ``scale`` tensor ``[*B, D]`` itself."""
        sigma = scale.to(torch.float64).unsqueeze(-1)  # [*B, D, 1]
        half = 0.5 * self.step
        return log_normal_cell_mass((self.offsets - half) / sigma, (self.offsets + half) / sigma)

    def axis_points(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Pre-squash coordinates ``loc + offset`` of the grid points, ``[*B, D, P]``."""
        return self.axis_points_of_loc(self._loc_scale(tensordict)[0])

    def axis_points_of_loc(self, loc: torch.Tensor) -> torch.Tensor:
        """:meth:`axis_points` from the ``loc`` tensor ``[*B, D]`` itself."""
        return loc.unsqueeze(-1) + self.offsets.to(loc.dtype)

    def points_to_actions(self, tensordict: TensorDictBase, points: torch.Tensor) -> torch.Tensor:
        """Squash the pre-squash grid points: ``tanh(x)`` (or ``x`` when ``squash=None``)."""
        return self.squashed(points)

    def squashed(self, points: torch.Tensor) -> torch.Tensor:
        """:meth:`points_to_actions` of a points tensor: ``tanh`` or the identity."""
        return torch.tanh(points) if self.squash == "tanh" else points

    @property
    def supports_action_bounds(self) -> bool:
        """Always: action ``k`` is a non-decreasing function of axis ``k``'s point alone."""
        return True

    def block_action_bounds(
        self, tensordict: TensorDictBase, lo: torch.Tensor, hi: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The actions at the blocks' first and last points (the squash is monotone), widened
        by the squash's float32 rounding (:func:`~torchrl_cpf.modules.interval_bounds.elementwise_error`)."""
        points = self._expanded(self.axis_points(tensordict), tensordict)  # [K, D, P]
        first = points.gather(-1, lo.unsqueeze(-1)).squeeze(-1)  # [K, D]
        last = points.gather(-1, (hi - 1).unsqueeze(-1)).squeeze(-1)
        return self._squashed_bounds(tensordict, first, last)

    def shared_block_action_bounds(
        self, tensordict: TensorDictBase, lo: torch.Tensor, hi: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`block_action_bounds` of the same blocks ``[K, D]`` at every state (batch
        ``[R]``): ``[R, K, D]``, gathered from the axis points without copying the states."""
        points = self._expanded(self.axis_points(tensordict), tensordict)  # [R, D, P]
        axes = torch.arange(lo.shape[-1], device=lo.device).expand_as(lo)  # [K, D]
        return self._squashed_bounds(tensordict, points[:, axes, lo], points[:, axes, hi - 1])

    def _squashed_bounds(self, tensordict: TensorDictBase, first: torch.Tensor,
                         last: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Float64 actions at the blocks' first and last grid points, widened by the squash's
        float32 rounding."""
        dtype = first.dtype
        low = self.points_to_actions(tensordict, first.to(torch.float64))
        high = self.points_to_actions(tensordict, last.to(torch.float64))
        return widen(low, high, elementwise_error(low, high, dtype))

    def extra_repr(self) -> str:
        return (
            f"action_dim={self.action_dim}, half_width={self.half_width}, step={self.step}, "
            f"num_candidates={self.num_candidates}, squash={self.squash!r}"
        )
