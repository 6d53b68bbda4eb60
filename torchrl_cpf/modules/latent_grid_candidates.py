"""BCQ's candidate actions: a grid over the VAE's clipped latent box, decoded and perturbed.

BCQ draws an action by sampling ``z ~ N(0, I)`` clipped to ``[-c, c]^L`` (``c = latent_clip``,
``L = latent_dim``), decoding ``a = vae.decode(s, z)`` and perturbing it,
``perturbation(s, a)``. Following the paper (Section V-B) the latent box is discretised instead
of the action space: ``P`` points per axis, ``linspace(-c, c, P)``, each owning the cell between
the midpoints to its neighbours, and the mass of a candidate is the latent prior's mass of its cell
(a product over axes of normal-CDF differences).

Which prior (a decision the paper leaves open, documented in docs/decisions.md):

* ``fold_tails=True`` (default): the *clipped* prior BCQ actually samples from. Clipping moves
  the prior's mass outside the box onto its faces, so the outermost cells extend to infinity and
  the grid carries all the mass: ``alpha = 0`` up to the discretisation.
* ``fold_tails=False``: the un-clipped ``N(0, I)`` restricted to the box (cells clipped to
  ``[-c, c]``); ``alpha = 1 - (Phi(c) - Phi(-c))^L`` (0.978 for ``c = 0.5, L = 4``).

Default resolution: ``points_per_axis = 9`` (``9^4 = 6,561`` candidates for BCQ's
``L = 2 * action_dim = 4``; spacing ``0.125`` for ``c = 0.5``). Every candidate costs a decoder and
a perturbation forward pass on top of the estimator, so the latent grid is kept below BEAR's
10,201 candidates; ``points_per_axis = 11`` gives 14,641.

The masses do not depend on the state, so they are computed once (a buffer); the decoder only runs
on the candidates the filter asks for (:meth:`candidate_actions` with an ``index``). With
``broadcast_observation=True`` (default) ``decode`` and ``perturbation`` get the observation as
``[*B, 1, obs_dim]`` against latents/actions ``[*B, k, .]``, so networks whose first layer is a
:class:`~torchrl_cpf.modules.split_input_linear.SplitInputLinear` (the project's
``ConditionalVAE`` and ``BCQPerturbation``) compute the state's part once per state; pass
``False`` for networks that need equal batch shapes (the observation is then expanded).

Examples:
    >>> import torch
    >>> from torch import nn
    >>> from tensordict import TensorDict
    >>> from torchrl_cpf.modules.latent_grid_candidates import LatentGridCandidates
    >>> class TinyVAE(nn.Module):
    ...     latent_dim, latent_clip = 4, 0.5
    ...     def decode(self, observation, z):  # broadcasts [*B, 1, D] against [*B, k, L]
    ...         return torch.tanh(observation[..., :2] + z[..., :2] - z[..., 2:])
    >>> class TinyBCQActor(nn.Module):
    ...     def __init__(self):
    ...         super().__init__()
    ...         self.vae = TinyVAE()
    ...     def perturbation(self, observation, action):
    ...         return (action + 0.05 * observation[..., :2]).clamp(-1, 1)
    >>> grid = LatentGridCandidates(TinyBCQActor(), points_per_axis=5)
    >>> td = grid(TensorDict({"observation": torch.zeros(3, 6)}, [3]))
    >>> td["cpf", "candidates"].shape
    torch.Size([3, 625, 2])
    >>> round(td["cpf", "candidate_mass"][0].sum().item(), 5)
    1.0
    >>> td["cpf", "grid_outside_mass"][0].item()
    0.0
"""
from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_cpf.modules.product_candidate_grid import (
    ProductCandidateGrid,
    check_finite_entry,
    log_normal_cell_mass,
)
from torchrl_cpf.utils.argument_checks import check_optional_positive_int, check_positive_int


class LatentGridCandidates(ProductCandidateGrid):
    """Grid over a BCQ actor's clipped latent box (see the module docstring).

    Its candidates cost a decoder and a perturbation pass each, far more than a bound over
    the whole latent box, so the filter tries its infeasibility proof right after the first
    round of draws (:attr:`precheck_before_rounds`).

    Args:
        actor: the BCQ actor; must expose ``vae`` (with ``decode(observation, z)``,
            ``latent_dim: int`` and ``latent_clip: float``) and ``perturbation``
            (``(observation, action) -> action``).

    Keyword Args:
        points_per_axis: grid points per latent axis (default 9).
        fold_tails: use the clipped prior (default) or the truncated one (see above).
        observation_key: where the state is read.
        action_dim: width of the decoded actions; inferred by decoding one latent point at the
            first call when not given.
        broadcast_observation: call the networks with a broadcast (``[*B, 1, obs_dim]``) or an
            expanded (``[*B, k, obs_dim]``) observation (see the module docstring).
        interval_bounds: give the filter interval bounds of blocks of candidates
            (:meth:`block_action_bounds`; default ``False``, see :attr:`supports_action_bounds`).
        box_splits: :meth:`grid_action_boxes` bounds the decoded, perturbed actions over the
            ``box_splits ** L`` equal sub-boxes of the latent box (default 2: 16 boxes for
            ``L = 4``); 0 gives the perturbation's action range ``[-max_action, max_action]``
            only (see :meth:`grid_action_boxes`).
        native: compute the candidates' actions by the native kernel where it applies
            (default; :meth:`points_to_actions`): the same networks in float32, within the
            last bits of their PyTorch forward, and independent of the other candidates of a
            call; and the proof's boxes (:meth:`grid_action_boxes`) in one native call
            (:func:`~torchrl_cpf.modules.native_latent_action_boxes.native_latent_action_boxes`:
            the same boxes). ``False``: always the networks' own forward and methods.
    """

    precheck_before_rounds = True

    def __init__(
        self,
        actor: Any,
        *,
        points_per_axis: int = 9,
        fold_tails: bool = True,
        observation_key: NestedKey = "observation",
        action_dim: int | None = None,
        broadcast_observation: bool = True,
        interval_bounds: bool = False,
        box_splits: int = 2,
        native: bool = True,
    ) -> None:
        super().__init__()
        vae = getattr(actor, "vae", None)
        perturbation = getattr(actor, "perturbation", None)
        if vae is None or not callable(getattr(vae, "decode", None)):
            raise TypeError(
                f"LatentGridCandidates needs a BCQ actor with a `vae` exposing "
                f"`decode(observation, z)`, got {type(actor).__name__} (vae={vae!r})"
            )
        if not callable(perturbation):
            raise TypeError(
                f"LatentGridCandidates needs a BCQ actor with a callable `perturbation`, "
                f"got {type(actor).__name__}.perturbation={perturbation!r}"
            )
        latent_dim = getattr(vae, "latent_dim", None)
        latent_clip = getattr(vae, "latent_clip", None)
        check_positive_int("vae.latent_dim", latent_dim)
        if (
            not isinstance(latent_clip, (int, float))
            or not math.isfinite(latent_clip)
            or latent_clip <= 0
        ):
            raise ValueError(
                f"vae.latent_clip must be a positive finite number, got {latent_clip!r}"
            )
        check_positive_int("points_per_axis", points_per_axis)
        if isinstance(box_splits, bool) or not isinstance(box_splits, int) or box_splits < 0:
            raise ValueError(f"box_splits must be a non-negative int, got {box_splits!r}")
        self.box_splits = box_splits
        if not isinstance(native, bool):
            raise TypeError(f"native must be a bool, got {native!r}")
        self.native = native
        check_optional_positive_int("action_dim", action_dim)
        # Registered as submodules when they are modules (so .to(device) follows the actor).
        self.vae = vae
        self.perturbation = perturbation
        self.interval_bounds = bool(interval_bounds)
        self.latent_dim = latent_dim
        self.latent_clip = float(latent_clip)
        self.num_axes = latent_dim
        self.points_per_axis = points_per_axis
        self.fold_tails = bool(fold_tails)
        self.observation_key = observation_key
        self.in_keys = [observation_key]
        self._action_dim = action_dim
        self.broadcast_observation = bool(broadcast_observation)

        clip = self.latent_clip
        points = torch.linspace(-clip, clip, points_per_axis, dtype=torch.float64)
        if points_per_axis == 1:
            points = torch.zeros(1, dtype=torch.float64)
        edges = torch.empty(points_per_axis + 1, dtype=torch.float64)
        edges[1:-1] = 0.5 * (points[1:] + points[:-1])
        outer = math.inf if self.fold_tails else self.latent_clip
        edges[0], edges[-1] = -outer, outer
        axis_log_mass = log_normal_cell_mass(edges[:-1], edges[1:])
        self.register_buffer("latent_points", points, persistent=False)
        self.register_buffer("cell_log_mass", axis_log_mass, persistent=False)

    @property
    def action_dim(self) -> int:  # type: ignore[override]
        if self._action_dim is None:
            raise AttributeError(
                "LatentGridCandidates.action_dim is known after the first call "
                "(or pass action_dim=)"
            )
        return self._action_dim

    def validate_inputs(self, tensordict: TensorDictBase) -> None:
        """The observation must be present, finite and have the tensordict's batch shape."""
        observation = tensordict.get(self.observation_key, None)
        if observation is None:
            raise KeyError(
                f"LatentGridCandidates reads {self.observation_key!r}, which the tensordict "
                f"lacks; it holds {sorted(map(str, tensordict.keys(True, True)))}"
            )
        if observation.shape[:-1] != tensordict.batch_size:
            raise ValueError(
                f"LatentGridCandidates: {self.observation_key!r} has shape "
                f"{tuple(observation.shape)}, expected batch shape {tuple(tensordict.batch_size)} "
                "followed by the observation width"
            )
        check_finite_entry(observation, str(self.observation_key), type(self).__name__)

    def axis_log_mass(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The latent prior's log mass of each axis cell, ``[D, P]`` (state independent)."""
        return self.cell_log_mass.expand(self.num_axes, self.points_per_axis)

    def axis_points(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Latent grid coordinates per axis, ``[D, P]`` (state independent)."""
        observation = tensordict.get(self.observation_key)
        points = self.latent_points.to(observation.dtype)
        return points.expand(self.num_axes, self.points_per_axis)

    def points_to_actions(self, tensordict: TensorDictBase, points: torch.Tensor) -> torch.Tensor:
        """Decode the latent points ``[*B, k, L]`` at the state and perturb the result: by
        the native kernel where it applies (``native=True``, a float32 ``ConditionalVAE`` and
        ``BCQPerturbation`` on the CPU, one batch dimension, no autograd;
        :func:`~torchrl_cpf.modules.native_bcq_candidates.native_candidate_actions`), else by
        the networks' own forward."""
        if self.native and self.broadcast_observation:
            from torchrl_cpf.modules.native_bcq_candidates import native_candidate_actions

            actions = native_candidate_actions(self.vae, self.perturbation,
                                               tensordict.get(self.observation_key), points)
            if actions is not None:
                if self._action_dim is None:
                    self._action_dim = int(actions.shape[-1])
                return actions
        observation = tensordict.get(self.observation_key).unsqueeze(-2)
        if not self.broadcast_observation:
            observation = observation.expand(*points.shape[:-1], observation.shape[-1])
        hint = (
            "pass broadcast_observation=False if the networks do not broadcast the observation"
        )
        try:
            actions = self.perturbation(observation, self.vae.decode(observation, points))
        except RuntimeError as err:
            if not self.broadcast_observation:
                raise
            raise ValueError(
                f"LatentGridCandidates: decoding latents {tuple(points.shape)} with a broadcast "
                f"observation {tuple(observation.shape)} failed ({err}); {hint}"
            ) from err
        if actions.shape[:-1] != points.shape[:-1]:
            raise ValueError(
                f"LatentGridCandidates: decoding latents of shape {tuple(points.shape)} gave "
                f"actions of shape {tuple(actions.shape)}; expected {tuple(points.shape[:-1])} "
                f"followed by the action width ({hint})"
            )
        if self._action_dim is None:
            self._action_dim = int(actions.shape[-1])
        return actions

    @property
    def supports_action_bounds(self) -> bool:
        """With ``interval_bounds=True``, when the VAE and the perturbation give interval bounds
        (``decode_bounds``, ``bounds``; full-precision products). Off by default: measured on
        infeasible PointGoal1 states with a trained BCQ, the bounds through the 400-wide decoder
        are too loose to prune much and pruning was 5.7x slower than the full grid
        (``docs/decisions.md``)."""
        vae, perturbation = self.vae, self.perturbation
        return bool(
            self.interval_bounds
            and getattr(vae, "supports_interval_bounds", False)
            and getattr(perturbation, "supports_interval_bounds", False)
        )

    def block_action_bounds(
        self, tensordict: TensorDictBase, lo: torch.Tensor, hi: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Bounds of the decoded, perturbed actions over the latent box spanned by the blocks'
        first and last points (interval arithmetic through both networks)."""
        points = self.axis_points(tensordict).to(torch.float64)  # [D, P], the same every state
        z_low = points[torch.arange(self.num_axes, device=lo.device), lo]  # [K, D]
        z_high = points[torch.arange(self.num_axes, device=lo.device), hi - 1]
        observation = tensordict.get(self.observation_key).unsqueeze(-2)  # [K, 1, obs]
        low, high = self.vae.decode_bounds(observation, z_low.unsqueeze(-2), z_high.unsqueeze(-2))
        low, high = self.perturbation.bounds(observation, low, high)
        return low.squeeze(-2), high.squeeze(-2)

    def grid_action_box(
        self, tensordict: TensorDictBase, action_dim: int
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The latent-grid bounds with ``interval_bounds=True``; otherwise the perturbation's
        action range ``[-max_action, max_action]`` (its output is clamped to it), if it has
        one."""
        if self.supports_action_bounds:
            return super().grid_action_box(tensordict, action_dim)
        max_action = getattr(self.perturbation, "max_action", None)
        if max_action is None:
            return None
        high = torch.full(
            (tensordict.batch_size[0], action_dim), float(max_action), dtype=torch.float64,
            device=tensordict.get(self.observation_key).device,  # tensordict.device may be None
        )
        return -high, high

    def _decoder_bounds_apply(self) -> bool:
        """The VAE and the perturbation both give sound bounds (full-precision products)."""
        vae, perturbation = self.vae, self.perturbation
        return bool(
            getattr(vae, "supports_interval_bounds", False)
            and callable(getattr(vae, "decode_bounds", None))
            and getattr(perturbation, "supports_interval_bounds", False)
            and callable(getattr(perturbation, "bounds", None))
        )

    def grid_action_boxes(
        self, tensordict: TensorDictBase, action_dim: int, splits: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Action boxes ``[K, splits ** L, A]`` that hold every candidate (``splits``: default
        ``box_splits``): every latent grid point lies in ``[-c, c]^L``, so in one of its
        ``splits ** L`` equal closed sub-boxes (:meth:`box_membership`), and its action in that
        sub-box's bounds through the decoder (linear relaxation,
        :meth:`ConditionalVAE.decode_bounds`) and the perturbation (``a`` moves by at most
        ``phi * max_action``, then the clamp). Both include the float32 networks' rounding, so
        the boxes hold the candidates the filter evaluates. On the trained PointGoal1 BCQ these
        boxes prove 91 of 100 infeasible states of its filtered rollouts infeasible, against 11
        for ``[-1, 1]^2``, at ~12 ms per state instead of a ~70 ms decode of the whole grid
        (``docs/decisions.md``). Falls back to :meth:`grid_action_box` with ``splits = 0``
        or networks without bounds."""
        splits = self.box_splits if splits is None else splits
        if splits == 0 or not self._decoder_bounds_apply():
            return super().grid_action_boxes(tensordict, action_dim)
        observation = tensordict.get(self.observation_key)
        z_low, z_high = self._latent_sub_boxes(splits, observation.dtype, observation.device)
        lows, highs = [], []
        for start in range(0, observation.shape[0], 64):  # bounds memory: [2, r, m, L+1, width]
            if self.native:  # both methods' native kernels in one call, where they apply
                from torchrl_cpf.modules.native_latent_action_boxes import (
                    native_latent_action_boxes)

                boxes = native_latent_action_boxes(self.vae, self.perturbation,
                                                   observation[start : start + 64], z_low, z_high)
                if boxes is not None:
                    lows.append(boxes[0])
                    highs.append(boxes[1])
                    continue
            obs = observation[start : start + 64].unsqueeze(-2)
            shape = (obs.shape[0], *z_low.shape)
            low, high = self.vae.decode_bounds(obs, z_low.expand(shape), z_high.expand(shape))
            low, high = self.perturbation.bounds(obs, low, high)
            lows.append(low)
            highs.append(high)
        return torch.cat(lows), torch.cat(highs)

    def precheck_box_levels(self) -> tuple[int | None, ...]:
        """The ``splits`` of :meth:`grid_action_boxes` the filter's infeasibility proof tries,
        coarse to fine: the whole latent box first (one bound; on the trained PointGoal1 BCQ it
        proves most infeasible states at a third of the 16 sub-boxes' cost), then the
        ``box_splits ** L`` sub-boxes for the states it leaves (``docs/decisions.md``)."""
        if self.box_splits > 1 and self._decoder_bounds_apply():
            return (1, self.box_splits)
        return (self.box_splits,)

    def box_membership(self, splits: int | None, dtype: torch.dtype,
                       device: torch.device) -> torch.Tensor | None:
        """Bool ``[splits ** L, n]``: which candidates' latent points (in ``dtype``, as the
        decoder sees them) lie in each closed sub-box of :meth:`grid_action_boxes`, so that a
        box proven unsafe rules out its candidates without decoding them (points on an inner
        edge lie in both boxes); ``None`` where the boxes are not latent sub-boxes."""
        splits = self.box_splits if splits is None else splits
        if splits == 0 or not self._decoder_bounds_apply():
            return None
        key = (splits, dtype, str(device))
        cached = getattr(self, "_membership_cache", None)
        if cached is None or cached[0] != key:
            z_low, z_high = self._latent_sub_boxes(splits, dtype, device)  # [m, L]
            points = self.latent_points.to(device=device, dtype=dtype).to(torch.float64)  # [P]
            inside = ((points >= z_low.unsqueeze(-1)) & (points <= z_high.unsqueeze(-1)))  # [m, L, P]
            axis_index = self.flat_to_axis_index(
                torch.arange(self.num_candidates, device=device))  # [n, L]
            axes = torch.arange(self.num_axes, device=device)
            member = inside[:, axes, axis_index].all(-1)  # [m, n]
            cached = (key, member)
            self._membership_cache = cached
        return cached[1]

    def _latent_sub_boxes(self, splits: int, dtype: torch.dtype,
                          device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """Float64 corners ``(z_low, z_high)`` ``[splits ** L, L]`` of the equal sub-boxes of
        the latent box, in ``cartesian_prod`` order; the outer ends widened to hold the points
        rounded to ``dtype`` (float32(c) can exceed c by an ulp); the inner edges only split
        the box. Cached per ``(splits, dtype, device)`` (the latent box does not change)."""
        key = (splits, dtype, str(device))
        cache = self.__dict__.setdefault("_sub_box_cache", {})
        if key not in cache:
            cache[key] = self._make_latent_sub_boxes(splits, dtype, device)
        return cache[key]

    def _make_latent_sub_boxes(self, splits: int, dtype: torch.dtype,
                               device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        f64 = torch.float64
        edges = torch.linspace(-self.latent_clip, self.latent_clip, splits + 1, dtype=f64,
                               device=device)
        points = self.latent_points.to(device=device, dtype=dtype).to(f64)
        edges[0] = torch.minimum(edges[0], points.min())
        edges[-1] = torch.maximum(edges[-1], points.max())
        cells = torch.cartesian_prod(*[torch.arange(splits, device=device)]
                                     * self.latent_dim).reshape(-1, self.latent_dim)
        return edges[cells], edges[cells + 1]

    def extra_repr(self) -> str:
        return (
            f"latent_dim={self.latent_dim}, latent_clip={self.latent_clip}, "
            f"points_per_axis={self.points_per_axis}, num_candidates={self.num_candidates}, "
            f"fold_tails={self.fold_tails}, box_splits={self.box_splits}, native={self.native}"
        )

