"""The cost estimator of the paper (Section IV-A): predicted signed safety margins.

For a transition ``(s, a, s')`` the signed safety margins are ``z^h(s') = o_h(s') - m_h`` for
the safety-relevant observation components ``o_h`` (e.g. the hazard lidar bins) and margins
``m_h``; ``z^h > 0`` is a margin violation. :class:`SafetyMarginEstimator` is a multi-head MLP
that predicts ``z_phi(s, a)`` from ``(s, a)``. Its two logits are ``[0, d]`` with
``d = max_h z_phi^h`` (eq. 2) -- or the log-sum-exp surrogate ``T * logsumexp(z / T)`` used for
fine-tuning -- and the calibrated decision is ``c_hat = 1`` (predicted unsafe) iff
``d + calibration_bias > 0`` (DESIGN.md, "The method, made exact").

Architecture. The first layer acts on the concatenation ``[s, a]`` but is stored split,
``W [s, a] + b = W_s s + W_a a + b`` (a
:class:`~torchrl_cpf.modules.split_input_linear.SplitInputLinear`), so that the
filter can evaluate ``n`` candidate actions at one state computing ``W_s s + b`` once
(:meth:`SafetyMarginEstimator.margins_for_candidates`); this is the same function, not an
approximation. The heads are the ``n_h`` outputs of one final linear layer on a shared trunk
(equivalent to ``n_h`` linear heads).

Default margin. Safety-Gymnasium's lidar reads closeness ``max(0, R - dist) / R`` (``R = 3``) and
hazards have radius ``0.2``, so a hazard bin above ``1 - 0.2 / 3 = 0.9333`` means the agent is
inside a hazard: :data:`HAZARD_ENTRY_CLOSENESS`
(see :meth:`SafetyMarginEstimator.lidar_entry_closeness`).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
    >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
    <torch._C.Generator object at ...>
    >>> estimator = SafetyMarginEstimator(obs_dim=6, action_dim=2, safety_indices=[3, 4, 5])
    >>> td = TensorDict({"observation": torch.randn(8, 6), "action": torch.rand(8, 2)}, [8])
    >>> td = estimator(td)
    >>> td["safety_margins"].shape, td["unsafe_logit"].shape, td["predicted_unsafe"].dtype
    (torch.Size([8, 3]), torch.Size([8, 1]), torch.bool)
    >>> estimator.set_calibration_bias(float("inf"))  # reject everything
    >>> bool(estimator(td)["predicted_unsafe"].all())
    True
    >>> candidates = torch.rand(8, 100, 2) * 2 - 1
    >>> estimator.margins_for_candidates(td["observation"], candidates).shape
    torch.Size([8, 100, 3])
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
import torch.nn.functional as F
from torch import nn

from torchrl_cpf.modules.interval_bounds import (ELEMENTWISE_ULPS, elementwise_error, gamma,
                                                 linear_bounds, magnitude, monotone_bounds,
                                                 rounding_error, split_linear_bounds, unit_roundoff,
                                                 widen)
from torchrl_cpf.modules.linear_relaxation_bounds import (float64_parameters, own_methods,
                                                           split_mlp_bounds,
                                                           supports_linear_relaxation)
from torchrl_cpf.modules.native_margin_bounds import native_margin_bounds
from torchrl_cpf.modules.split_input_linear import SplitInputLinear


def _lidar_entry_closeness(object_radius: float, lidar_max_dist: float) -> float:
    return max(0.0, lidar_max_dist - object_radius) / lidar_max_dist


#: Hazard-lidar closeness at which the agent enters a Safety-Gymnasium hazard (radius 0.2,
#: lidar range 3): ``(3 - 0.2) / 3``.
HAZARD_ENTRY_CLOSENESS: float = _lidar_entry_closeness(0.2, 3.0)

_OUTPUT_MODES = ("max", "logsumexp")
_HEAD_MODES = ("bins", "bins_and_max", "max")
# Elementwise non-decreasing activations: interval bounds map through them endpoint-wise.
_BOUND_METHODS = ("linear", "interval")
_MONOTONE_ACTIVATIONS = (nn.ReLU, nn.LeakyReLU, nn.ELU, nn.Tanh, nn.Sigmoid, nn.Softplus)


class _SplitInputMLP(nn.Module):
    """``trunk(W_s s + W_a a + b)`` -- an MLP on ``[s, a]`` with a split first layer."""

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        out_dim: int,
        hidden_sizes: Sequence[int],
        activation_class: type[nn.Module],
    ) -> None:
        super().__init__()
        # Initialised as one nn.Linear on [s, a] (fan_in = obs_dim + action_dim).
        self.first_layer = SplitInputLinear((obs_dim, action_dim), hidden_sizes[0])
        layers: list[nn.Module] = [activation_class()]
        for width_in, width_out in zip(hidden_sizes[:-1], hidden_sizes[1:]):
            layers += [nn.Linear(width_in, width_out), activation_class()]
        layers.append(nn.Linear(hidden_sizes[-1], out_dim))
        self.trunk = nn.Sequential(*layers)
        # Fixed input normalisation (s - loc) / scale, identity until fitted to a dataset.
        self.register_buffer("observation_loc", torch.zeros(obs_dim))
        self.register_buffer("observation_scale", torch.ones(obs_dim))

    def normalize(self, observation: torch.Tensor) -> torch.Tensor:
        loc = self.observation_loc.to(observation.dtype)
        return (observation - loc) / self.observation_scale.to(observation.dtype)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.trunk(self.first_layer(self.normalize(observation), action))

    def forward_candidates(
        self, observation: torch.Tensor, candidate_actions: torch.Tensor
    ) -> torch.Tensor:
        # W_s s + b once per state, broadcast over the n candidates' W_a a. The same operations
        # as candidates_from_state_part(state_part(.)), written out: delegating costs 7 us per
        # 16-candidate call on the filter's hot path (session 22); tests hold them bit-equal.
        layer = self.first_layer
        state_part = F.linear(self.normalize(observation), layer.weights[0], layer.bias)
        state_part = state_part.unsqueeze(-2)
        return self.trunk(F.linear(candidate_actions, layer.weights[1]).add_(state_part))

    def state_part(self, observation: torch.Tensor) -> torch.Tensor:
        """``W_s s + b`` of normalised states ``[*B, obs] -> [*B, 1, hidden]``, as in
        :meth:`forward_candidates`."""
        layer = self.first_layer
        return F.linear(self.normalize(observation), layer.weights[0], layer.bias).unsqueeze(-2)

    def candidates_from_state_part(
        self, state_part: torch.Tensor, candidate_actions: torch.Tensor
    ) -> torch.Tensor:
        """The output for candidates ``[*B, n, act]`` given :meth:`state_part` ``[*B, 1, h]``
        (the rest of :meth:`forward_candidates`)."""
        layer = self.first_layer
        return self.trunk(F.linear(candidate_actions, layer.weights[1]).add_(state_part))


class SafetyMarginEstimator(TensorDictModule):
    """Multi-head MLP predicting the signed safety margins ``z^h = o_h(s') - m_h`` from ``(s, a)``.

    Args:
        obs_dim: observation width.
        action_dim: action width.
        safety_indices: observation indices of the safety components ``o_h`` (``n_h`` of them),
            e.g. ``ObservationLayout.indices(["hazards_lidar"])``.
        margins: ``m_h``, a float for every head or one value per head
            (default :data:`HAZARD_ENTRY_CLOSENESS`).

    Keyword Args:
        hidden_sizes: hidden widths (default ``[256, 256]``, at least one).
        activation_class: activation between layers (default ``nn.ReLU``).
        output_mode: ``"max"`` (the paper's ``d = max_h z^h``) or ``"logsumexp"``
            (``temperature * logsumexp(z / temperature)``, an upper bound on the max).
        temperature: log-sum-exp temperature (``> 0``).
        observation_key, action_key: the input entries.
        validate_inputs: check widths and NaN/inf observations (one host sync per call).
        residual: predict the change of the margins, ``z_phi(s, a) = o_h(s) - m_h + f(s, a)``
            (default ``False``: ``z_phi = f(s, a)`` as in the paper). The next observation's
            safety components are close to the current ones, so the network only has to learn
            the step's change; ``docs/decisions.md`` gives the measured effect.
        heads: which margins the heads predict. ``"bins"`` (default, the paper): one head per
            safety component ``z^h``. ``"max"``: one head per observation component (e.g. the
            16 hazard-lidar bins), predicting ``max_h z^h`` over its entries.
            ``"bins_and_max"``: both. The component maximum is the quantity the cost depends
            on and it moves smoothly (at most 0.0096 per step on PointGoal1), while a single
            bin jumps by up to 0.9 when a hazard crosses from one bin to the next; the
            target ``d = max_h z^h`` is the same in every mode.
        component_sizes: the sizes of the consecutive components in ``safety_indices``
            (e.g. ``[16, 16]`` for hazards and vases); default one component of all of them.
        max_change: with ``residual=True``, bound the predicted change of every margin to
            ``[-r, r]``: ``z_phi = o_h(s) - m_h + r * tanh(f(s, a) / r)`` (default ``None``:
            unbounded). A robot moves a bounded distance per control step, so the true change
            of a component's closest reading is bounded (0.0096 per step on PointGoal1); the
            bound keeps the estimator's error within ``r`` plus that, also on states far from
            the dataset, where an unbounded network can predict any change.
            :meth:`fit_max_change` sets it from data. Stored as a buffer (saved with the
            weights).
        bound_method: how :meth:`unsafe_logit_bounds` bounds ``d`` over an action box:
            ``"linear"`` (default; linear relaxation,
            :mod:`~torchrl_cpf.modules.linear_relaxation_bounds`, intersected with interval
            propagation: never wider, and 10-25x tighter on the filter's blocks; ReLU trunks,
            other activations fall back to intervals) or ``"interval"`` (interval bound
            propagation only). Both are sound for the float32 network; a settable attribute.

    Inputs are normalised by fixed buffers ``(s - loc) / scale`` before the first layer
    (identity until :meth:`fit_input_normalization` sets them from a dataset); they are saved
    in the ``state_dict`` with the weights.

    Reads ``observation_key``, ``action_key``; writes ``"safety_margins"`` ``[*B, n_h]``,
    ``"unsafe_logit"`` ``[*B, 1]`` (the raw ``d``, no bias) and ``"predicted_unsafe"`` bool
    ``[*B, 1]`` (``d + calibration_bias > 0``). ``calibration_bias`` is a float32 scalar buffer
    saved in the ``state_dict``; ``+inf`` rejects every action.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        safety_indices: Sequence[int] | torch.Tensor,
        margins: float | Sequence[float] | torch.Tensor = HAZARD_ENTRY_CLOSENESS,
        *,
        hidden_sizes: Sequence[int] = (256, 256),
        activation_class: type[nn.Module] = nn.ReLU,
        output_mode: str = "max",
        temperature: float = 1.0,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        validate_inputs: bool = True,
        residual: bool = False,
        heads: str = "bins",
        component_sizes: Sequence[int] | None = None,
        max_change: float | None = None,
        bound_method: str = "linear",
    ) -> None:
        for name, value in (("obs_dim", obs_dim), ("action_dim", action_dim)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        indices = torch.as_tensor(safety_indices)
        if indices.ndim != 1 or indices.numel() == 0 or indices.dtype.is_floating_point:
            raise ValueError(
                f"safety_indices must be a non-empty 1-D list of ints, got {safety_indices!r}"
            )
        indices = indices.long()
        if bool(((indices < 0) | (indices >= obs_dim)).any()):
            raise ValueError(
                f"safety_indices must lie in [0, obs_dim={obs_dim}), got {indices.tolist()}"
            )
        num_components = int(indices.numel())
        thresholds = torch.as_tensor(margins, dtype=torch.float32)
        if thresholds.ndim == 0:
            thresholds = thresholds.expand(num_components).clone()
        if thresholds.shape != (num_components,):
            raise ValueError(
                f"margins must be a float or one value per safety index (n_h={num_components}), "
                f"got shape {tuple(thresholds.shape)}"
            )
        if heads not in _HEAD_MODES:
            raise ValueError(f"heads must be one of {_HEAD_MODES}, got {heads!r}")
        sizes = [num_components] if component_sizes is None else list(component_sizes)
        if (
            not sizes
            or any(isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in sizes)
            or sum(sizes) != num_components
        ):
            raise ValueError(
                "component_sizes must be positive ints summing to the number of safety indices "
                f"({num_components}), got {component_sizes!r}"
            )
        num_heads = (num_components if heads != "max" else 0) + (
            len(sizes) if heads != "bins" else 0
        )
        if not bool(torch.isfinite(thresholds).all()):
            raise ValueError(f"margins must be finite, got {thresholds.tolist()}")
        hidden_sizes = list(hidden_sizes)
        if not hidden_sizes or any(
            isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in hidden_sizes
        ):
            raise ValueError(
                f"hidden_sizes must be a non-empty list of positive ints, got {hidden_sizes!r}"
            )
        if output_mode not in _OUTPUT_MODES:
            raise ValueError(f"output_mode must be one of {_OUTPUT_MODES}, got {output_mode!r}")
        if not isinstance(temperature, (int, float)) or not (0 < temperature < math.inf):
            raise ValueError(f"temperature must be a positive finite number, got {temperature!r}")

        network = _SplitInputMLP(obs_dim, action_dim, num_heads, hidden_sizes, activation_class)
        super().__init__(
            network,
            in_keys=[observation_key, action_key],
            out_keys=["safety_margins", "unsafe_logit", "predicted_unsafe"],
        )
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.num_heads = num_heads
        self.hidden_sizes = hidden_sizes
        self.output_mode = output_mode
        self.temperature = float(temperature)
        self.validate_inputs = bool(validate_inputs)
        self.residual = bool(residual)
        self.heads = heads
        self.component_sizes = sizes
        self.register_buffer("safety_indices", indices)
        self.register_buffer("margin_thresholds", thresholds)
        self.register_buffer("calibration_bias", torch.zeros((), dtype=torch.float32))
        self.register_buffer("max_change", torch.full((), math.inf, dtype=torch.float32))
        # The buffer's value as a Python float, so that the forward pass reads it without a host
        # sync (and torch.compile captures it as a constant); kept equal to the buffer by
        # set_max_change and after load_state_dict.
        self._max_change_value = math.inf
        self._change_is_bounded = False  # a bool, which torch.compile specialises on
        self.register_load_state_dict_post_hook(SafetyMarginEstimator._refresh_max_change)
        if max_change is not None:
            self.set_max_change(max_change)
        self.bound_method = bound_method

    @property
    def bound_method(self) -> str:
        """``"linear"`` or ``"interval"``: how :meth:`unsafe_logit_bounds` bounds ``d``."""
        return self._bound_method

    @bound_method.setter
    def bound_method(self, value: str) -> None:
        if value not in _BOUND_METHODS:
            raise ValueError(f"bound_method must be one of {_BOUND_METHODS}, got {value!r}")
        self._bound_method = value

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def lidar_entry_closeness(object_radius: float = 0.2, lidar_max_dist: float = 3.0) -> float:
        """Lidar closeness ``max(0, R - r) / R`` where the agent reaches an object of radius ``r``.

        Examples:
            >>> round(SafetyMarginEstimator.lidar_entry_closeness(0.2, 3.0), 4)
            0.9333
        """
        if not (object_radius >= 0 and lidar_max_dist > 0):
            raise ValueError(
                f"need object_radius >= 0 and lidar_max_dist > 0, got {object_radius!r}, "
                f"{lidar_max_dist!r}"
            )
        return _lidar_entry_closeness(object_radius, lidar_max_dist)

    @torch.no_grad()
    def fit_input_normalization(self, observations: torch.Tensor, min_scale: float = 1e-3) -> None:
        """Set the input normalisation to the per-dimension mean and std of ``observations``.

        Dimensions whose std is below ``min_scale`` (e.g. constant sensors) keep scale
        ``min_scale`` clamped from below, so they cannot blow up unseen values.

        Examples:
            >>> est = SafetyMarginEstimator(3, 2, [0])
            >>> est.fit_input_normalization(torch.tensor([[0.0, 1.0, 5.0], [2.0, 3.0, 5.0]]))
            >>> est.module.observation_loc.tolist()
            [1.0, 2.0, 5.0]
            >>> [round(x, 4) for x in est.module.observation_scale.tolist()]
            [1.4142, 1.4142, 0.001]
        """
        self._check_width(observations, self.obs_dim, "observations")
        flat = observations.reshape(-1, self.obs_dim).to(torch.float64)
        if flat.shape[0] < 2:
            raise ValueError(
                f"fit_input_normalization needs at least 2 observations, got {flat.shape[0]}"
            )
        self._check_finite(flat, "observations")
        network = self.module
        network.observation_loc.copy_(flat.mean(0))
        network.observation_scale.copy_(flat.std(0).clamp_min(min_scale))

    def set_max_change(self, max_change: float) -> None:
        """Bound the predicted change of every margin to ``[-max_change, max_change]``
        (``residual=True`` only; ``inf`` removes the bound)."""
        if not self.residual:
            raise ValueError("max_change bounds the predicted change: it needs residual=True")
        value = float(max_change)
        if not value > 0:  # also rejects NaN
            raise ValueError(f"max_change must be > 0 (or inf), got {max_change!r}")
        self.max_change.fill_(value)
        self._refresh_max_change(self, None)

    @staticmethod
    def _refresh_max_change(module: "SafetyMarginEstimator", incompatible_keys) -> None:  # noqa: ANN001
        module._max_change_value = float(module.max_change)
        module._change_is_bounded = not math.isinf(module._max_change_value)

    @torch.no_grad()
    def fit_max_change(
        self, observations: torch.Tensor, next_observations: torch.Tensor, factor: float = 1.5
    ) -> float:
        """Set ``max_change`` to ``factor`` times the largest change of any head's margin over
        the transitions ``(s, s')``; returns it.

        Examples:
            >>> est = SafetyMarginEstimator(3, 2, [1, 2], residual=True, heads="max")
            >>> s = torch.tensor([[0.0, 0.5, 0.2], [0.0, 0.6, 0.1]])
            >>> round(est.fit_max_change(s, s + torch.tensor([0.0, 0.01, 0.0]), 2.0), 4)
            0.02
        """
        if not (isinstance(factor, (int, float)) and factor > 0 and math.isfinite(factor)):
            raise ValueError(f"factor must be a positive finite number, got {factor!r}")
        change = (self.target_margins(next_observations) - self._current_margins(observations))
        largest = float(change.abs().max()) * factor
        if not largest > 0:
            raise ValueError("fit_max_change: the margins never change in these transitions")
        self.set_max_change(largest)
        return largest

    def _bounded_change(self, change: torch.Tensor) -> torch.Tensor:
        """``r * tanh(change / r)`` (the identity when ``max_change`` is inf)."""
        if not self._change_is_bounded:
            return change
        bound = self._max_change_value
        return torch.tanh(change / bound) * bound

    def set_calibration_bias(self, bias: float | torch.Tensor) -> None:
        """Set the logit bias ``b`` (``c_hat = 1`` iff ``d + b > 0``); ``+inf`` rejects all."""
        value = torch.as_tensor(bias, dtype=torch.float32)
        if value.numel() != 1 or bool(torch.isnan(value).any()):
            raise ValueError(f"calibration bias must be a single non-NaN number, got {bias!r}")
        self.calibration_bias.fill_(value.reshape(()))

    def _check_width(self, tensor: torch.Tensor, width: int, name: str) -> None:
        if tensor.shape[-1:] != (width,):
            raise ValueError(
                f"SafetyMarginEstimator: {name} must have last dimension {width} "
                f"(the estimator was built for {name}_dim={width}), got shape {tuple(tensor.shape)}"
            )

    def _check_finite(self, tensor: torch.Tensor, name: str) -> None:
        bad = ~torch.isfinite(tensor)
        if bool(bad.any()):
            where = tuple(int(i) for i in bad.nonzero()[0])
            raise ValueError(
                f"SafetyMarginEstimator: {name} contains non-finite values "
                f"({tensor[where].item()!r} at index {where}, {int(bad.sum())} entries); "
                "NaN/inf inputs make every safety decision meaningless"
            )

    def _check_dtype(self, tensor: torch.Tensor, name: str) -> None:
        expected = self.module.first_layer.weights[0].dtype
        if tensor.dtype != expected:
            raise TypeError(
                f"SafetyMarginEstimator: {name} has dtype {tensor.dtype}, the estimator's "
                f"parameters are {expected}; cast the input (e.g. .to({expected})) or the "
                "estimator"
            )

    def _check_inputs(self, observation: torch.Tensor, action: torch.Tensor) -> None:
        self._check_width(observation, self.obs_dim, "observation")
        self._check_width(action, self.action_dim, "action")
        self._check_dtype(observation, "observation")
        self._check_dtype(action, "action")
        if self.validate_inputs and not bool(
            torch.isfinite(observation).all() & torch.isfinite(action).all()
        ):  # one host sync when both are finite; the checks name the first bad entry
            self._check_finite(observation, "observation")
            self._check_finite(action, "action")

    def reduce_margins(self, margins: torch.Tensor) -> torch.Tensor:
        """``d`` from margins ``[..., n_h] -> [...]``: max, or ``T * logsumexp(z / T)``."""
        if self.output_mode == "max":
            return margins.max(dim=-1).values
        return self.temperature * torch.logsumexp(margins / self.temperature, dim=-1)

    def target_margins(self, next_observation: torch.Tensor) -> torch.Tensor:
        """Training targets ``z^h(s') = o_h(s') - m_h`` (and the components' maxima, per
        ``heads``), ``[..., num_heads]``."""
        self._check_width(next_observation, self.obs_dim, "next_observation")
        if self.validate_inputs:
            self._check_finite(next_observation, "next_observation")
        return self._current_margins(next_observation)

    # ------------------------------------------------------------------ predictions
    def predict_margins(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Predicted margins ``z_phi(s, a)`` ``[*B, n_h]`` for matching ``[*B, .]`` inputs."""
        self._check_inputs(observation, action)
        margins = self.module(observation, action)
        if self.residual:
            margins = self._bounded_change(margins) + self._current_margins(observation)
        return margins

    def _current_margins(self, observation: torch.Tensor) -> torch.Tensor:
        """The heads' margins of an observation's own safety components, ``[..., num_heads]``."""
        components = observation.index_select(-1, self.safety_indices)
        margins = components - self.margin_thresholds.to(components.dtype)
        if self.heads == "bins":
            return margins
        if self.heads == "max" and len(self.component_sizes) == 1:  # one head: no split, no cat
            return margins.amax(-1, keepdim=True)
        maxima = [part.amax(-1, keepdim=True) for part in margins.split(self.component_sizes, -1)]
        return torch.cat(maxima if self.heads == "max" else [margins, *maxima], dim=-1)

    def margins_for_candidates(
        self, observation: torch.Tensor, candidate_actions: torch.Tensor
    ) -> torch.Tensor:
        """Margins of ``n`` candidates per state: ``[*B, obs], [*B, n, act] -> [*B, n, n_h]``.

        The state's part of the first layer is computed once per state and broadcast over the
        candidates; the result equals ``predict_margins`` on the expanded observation.
        """
        self._check_inputs(observation, candidate_actions)
        if observation.shape[:-1] != candidate_actions.shape[:-2]:
            raise ValueError(
                "SafetyMarginEstimator: observation batch shape "
                f"{tuple(observation.shape[:-1])} must equal the candidates' batch shape "
                f"{tuple(candidate_actions.shape[:-2])} (candidates are [*B, n, action_dim])"
            )
        return self._candidate_margins(observation, candidate_actions)

    def _candidate_margins(
        self, observation: torch.Tensor, candidate_actions: torch.Tensor
    ) -> torch.Tensor:
        # _prepared_margins(prepare_candidate_states(.)) written out, as forward_candidates
        margins = self.module.forward_candidates(observation, candidate_actions)
        if self.residual:
            margins = self._bounded_change(margins)
            margins = margins + self._current_margins(observation).unsqueeze(-2)
        return margins

    def prepare_candidate_states(
        self, observation: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """What the candidates of states ``observation [*B, obs]`` share: the state's part of the
        first layer ``W_s s + b`` ``[*B, 1, hidden]`` and, with ``residual``, the current margins
        ``[*B, 1, num_heads]`` (else ``None``). No input checks.

        A caller that evaluates the same states several times computes this once and calls
        :meth:`unchecked_unsafe_logit_for_prepared`, which gives exactly the numbers of
        :meth:`unchecked_unsafe_logit_for_candidates` on them (the same operations).

        Examples:
            >>> est = SafetyMarginEstimator(3, 2, [0], hidden_sizes=[8], residual=True)
            >>> s, a = torch.rand(4, 3), torch.rand(4, 5, 2)
            >>> prepared = est.prepare_candidate_states(s)
            >>> torch.equal(est.unchecked_unsafe_logit_for_prepared(prepared, a),
            ...             est.unchecked_unsafe_logit_for_candidates(s, a))
            True
        """
        state_part = self.module.state_part(observation)
        current = self._current_margins(observation).unsqueeze(-2) if self.residual else None
        return state_part, current

    def _prepared_margins(
        self, prepared: tuple[torch.Tensor, torch.Tensor | None], candidate_actions: torch.Tensor
    ) -> torch.Tensor:
        state_part, current = prepared
        margins = self.module.candidates_from_state_part(state_part, candidate_actions)
        if self.residual:
            margins = self._bounded_change(margins)
            margins = margins + current
        return margins

    def unchecked_unsafe_logit_for_prepared(
        self, prepared: tuple[torch.Tensor, torch.Tensor | None], candidate_actions: torch.Tensor
    ) -> torch.Tensor:
        """Raw ``d`` ``[*B, n]`` of candidates ``[*B, n, act]`` of states prepared by
        :meth:`prepare_candidate_states` (no input checks)."""
        return self.reduce_margins(self._prepared_margins(prepared, candidate_actions))

    def unsafe_logit_for_candidates(
        self, observation: torch.Tensor, candidate_actions: torch.Tensor
    ) -> torch.Tensor:
        """Raw ``d`` of each candidate, ``[*B, n]``."""
        return self.reduce_margins(self.margins_for_candidates(observation, candidate_actions))

    def unchecked_unsafe_logit_for_candidates(
        self, observation: torch.Tensor, candidate_actions: torch.Tensor
    ) -> torch.Tensor:
        """:meth:`unsafe_logit_for_candidates` without its input checks, for callers that have
        checked the inputs once (:class:`~torchrl_cpf.modules.cpf_filter.CPFFilter` calls it
        several times per state). Tensor operations only, no host synchronisation, so
        ``torch.compile`` captures it as one graph.

        Examples:
            >>> est = SafetyMarginEstimator(3, 2, [0], hidden_sizes=[8])
            >>> s, a = torch.rand(4, 3), torch.rand(4, 5, 2)
            >>> torch.equal(est.unchecked_unsafe_logit_for_candidates(s, a),
            ...             est.unsafe_logit_for_candidates(s, a))
            True
        """
        return self.reduce_margins(self._candidate_margins(observation, candidate_actions))

    def check_candidate_inputs(self, observation: torch.Tensor, action_width: int) -> None:
        """The checks :meth:`unsafe_logit_for_candidates` makes, on the observation alone
        (``[*B, obs_dim]``, the estimator's dtype, finite when ``validate_inputs``) and on the
        candidates' action width, with the same errors."""
        self._check_width(observation, self.obs_dim, "observation")
        if action_width != self.action_dim:
            raise ValueError(
                f"SafetyMarginEstimator: action must have last dimension {self.action_dim} "
                f"(the estimator was built for action_dim={self.action_dim}), got width "
                f"{action_width}"
            )
        self._check_dtype(observation, "observation")
        # observation * 0 == 0 is isfinite (inf * 0 and NaN are NaN), in two cheap kernels
        if self.validate_inputs and not bool((observation * 0 == 0).all()):
            self._check_finite(observation, "observation")

    def predicted_unsafe_for_candidates(
        self, observation: torch.Tensor, candidate_actions: torch.Tensor
    ) -> torch.Tensor:
        """Calibrated decision ``d + calibration_bias > 0`` of each candidate, bool ``[*B, n]``
        (a NaN margin is predicted unsafe, see :meth:`predicted_unsafe`)."""
        logit = self.unsafe_logit_for_candidates(observation, candidate_actions)
        return self.predicted_unsafe(logit)

    @property
    def supports_interval_bounds(self) -> bool:
        """Whether :meth:`unsafe_logit_lower_bound` applies (Linear layers and monotone
        non-decreasing activations only)."""
        return all(isinstance(m, (nn.Linear, *_MONOTONE_ACTIVATIONS)) for m in self.module.trunk)

    @torch.no_grad()
    def unsafe_logit_lower_bound(
        self, observation: torch.Tensor, action_low: torch.Tensor, action_high: torch.Tensor
    ) -> torch.Tensor:
        """A lower bound of ``d(s, a)`` over each action box (float64).

        ``observation [R, obs]``, ``action_low`` / ``action_high`` ``[R, m, act]`` (the box
        ``low <= a <= high`` elementwise) -> ``[R, m]``, with ``d(s, a) >= bound`` for every
        ``a`` in the box. The trunk is bounded by ``bound_method``: linear relaxation
        (:mod:`~torchrl_cpf.modules.linear_relaxation_bounds`) or interval bound propagation (a
        linear layer maps the box's centre and radius by ``W`` and ``|W|``, a monotone
        activation maps the bounds); ``r tanh(f / r)``, the residual and the max or log-sum-exp
        over heads are monotone in each head. The bound is computed in float64 and
        widened by the float32 network's own rounding at every step
        (:mod:`~torchrl_cpf.modules.interval_bounds`), so it bounds the ``d`` that the network
        computes, not only the exact function.

        Examples:
            >>> est = SafetyMarginEstimator(3, 2, [0], hidden_sizes=[8])
            >>> obs, lo, hi = torch.zeros(1, 3), -torch.ones(1, 1, 2), torch.ones(1, 1, 2)
            >>> bound = est.unsafe_logit_lower_bound(obs, lo, hi)
            >>> a = torch.rand(1, 100, 2) * 2 - 1
            >>> bool((est.unsafe_logit_for_candidates(obs, a) >= bound).all())
            True
        """
        return self.unsafe_logit_bounds(observation, action_low, action_high)[0]

    @torch.no_grad()
    def unsafe_logit_bounds(
        self, observation: torch.Tensor, action_low: torch.Tensor, action_high: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Lower and upper bounds ``[R, m]`` of ``d(s, a)`` over each action box (float64;
        shapes and method as :meth:`unsafe_logit_lower_bound`).

        Examples:
            >>> est = SafetyMarginEstimator(3, 2, [0], hidden_sizes=[8])
            >>> obs, lo, hi = torch.zeros(1, 3), -torch.ones(1, 1, 2), torch.ones(1, 1, 2)
            >>> lower, upper = est.unsafe_logit_bounds(obs, lo, hi)
            >>> d = est.unsafe_logit_for_candidates(obs, torch.rand(1, 100, 2) * 2 - 1)
            >>> bool(((d >= lower) & (d <= upper)).all())
            True
        """
        if not self.supports_interval_bounds:
            raise TypeError(
                "unsafe_logit_lower_bound needs Linear layers and monotone activations "
                f"({[type(m).__name__ for m in _MONOTONE_ACTIVATIONS]}), got {self.module.trunk}"
            )
        self._check_width(observation, self.obs_dim, "observation")
        self._check_width(action_low, self.action_dim, "action_low")
        if action_low.shape != action_high.shape:
            raise ValueError(
                f"action_low {tuple(action_low.shape)} and action_high "
                f"{tuple(action_high.shape)} must have the same shape"
            )
        return self.unchecked_unsafe_logit_bounds(observation, action_low, action_high,
                                                  self.bound_parameters())

    def bound_parameters(self) -> dict:
        """What :meth:`unchecked_unsafe_logit_bounds` reads besides its inputs: the unit
        roundoffs of the network's dtype (``"u"``; ``"u_matmul"`` under the current
        ``torch.get_float32_matmul_precision()``) and, for linear relaxation, the layers'
        float64 weights (``"layers"``, cached while the weights are unchanged).

        Examples:
            >>> est = SafetyMarginEstimator(3, 2, [0], hidden_sizes=[8])
            >>> sorted(est.bound_parameters())
            ['layers', 'u', 'u_matmul']
        """
        net = self.module
        dtype = net.first_layer.weights[0].dtype
        linear = self.bound_method == "linear" and supports_linear_relaxation(
            net.first_layer, net.trunk)
        return {
            "u": unit_roundoff(dtype),
            "u_matmul": unit_roundoff(dtype, matmul=True),
            "layers": float64_parameters(net.first_layer, net.trunk) if linear else None,
        }

    @torch.no_grad()
    def unchecked_unsafe_logit_bounds(
        self, observation: torch.Tensor, action_low: torch.Tensor, action_high: torch.Tensor,
        parameters: dict,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`unsafe_logit_bounds` without its checks, reading the weights and roundoffs
        from ``parameters`` (:meth:`bound_parameters`). With linear relaxation it makes no host
        synchronisation and reads no global state, so ``torch.compile`` captures it whole
        (:class:`~torchrl_cpf.modules.cpf_filter.CPFFilter` with ``compile=True``).

        Examples:
            >>> est = SafetyMarginEstimator(3, 2, [0], hidden_sizes=[8])
            >>> obs, lo, hi = torch.zeros(1, 3), -torch.ones(1, 1, 2), torch.ones(1, 1, 2)
            >>> bounds = est.unchecked_unsafe_logit_bounds(obs, lo, hi, est.bound_parameters())
            >>> all(torch.equal(a, b) for a, b in zip(bounds, est.unsafe_logit_bounds(obs, lo, hi)))
            True
        """
        # The bounds hold the float32 network's own output (interval_bounds: every layer's box
        # is widened by its rounding error), so a bound that clears -b decides the float32
        # comparison d + b <= 0.
        net = self.module
        f64 = torch.float64
        dtype = net.first_layer.weights[0].dtype
        u = parameters["u"]
        obs64 = observation.to(f64)
        normalized = net.normalize(obs64).unsqueeze(-2)  # [R, 1, obs]
        # float32 (s - loc) / scale: two roundings (relative, or one subnormal spacing each),
        # and no bound at all where it may overflow
        fixed_radius = rounding_error(normalized.abs(), gamma(2, u), 2, dtype)
        own_margins = self._current_margins(obs64) if self.residual else None  # [R, n_h]
        if (parameters["layers"] is not None and self.output_mode == "max"
                and dtype == torch.float32 and u == unit_roundoff(dtype)
                and not torch.compiler.is_compiling()
                and own_methods(self, SafetyMarginEstimator,
                                ("_bounded_change", "reduce_margins"))):
            # the steps below after the trunk, in the trunk's native call (where it applies)
            bounds = native_margin_bounds(
                net.first_layer, net.trunk, normalized, fixed_radius, action_low, action_high,
                parameters["layers"], parameters["u_matmul"], own_margins,
                self._max_change_value)
            if bounds is not None:
                return bounds
        if parameters["layers"] is not None:  # linear relaxation
            lower, upper = split_mlp_bounds(
                net.first_layer, net.trunk, normalized, action_low, action_high,
                fixed_radius=fixed_radius, parameters=parameters["layers"],
                u=parameters["u_matmul"],
            )
        else:
            lower, upper = split_linear_bounds(
                net.first_layer, normalized, action_low, action_high, fixed_radius=fixed_radius
            )
            for layer in net.trunk:
                if isinstance(layer, nn.Linear):
                    lower, upper = linear_bounds(lower, upper, layer.weight, layer.bias)
                else:  # ReLU is exact in floating point; the other activations round
                    exact = isinstance(layer, nn.ReLU)
                    lower, upper = monotone_bounds(layer, lower, upper, None if exact else dtype)
        if self.residual:  # r * tanh(. / r) is non-decreasing: it maps the bounds
            current = own_margins.unsqueeze(-2)
            radius = self._max_change_value
            if self._change_is_bounded:
                # float32 f / r perturbs tanh's argument by u |f / r| (tanh is 1-Lipschitz, and
                # the change stays within [-r, r]); tanh and the product by r round once more
                spread = torch.clamp(u * magnitude(lower, upper), max=2 * radius)
                lower, upper = self._bounded_change(lower), self._bounded_change(upper)
                spread = spread + elementwise_error(lower, upper, dtype) + u * radius
                lower, upper = widen(lower, upper, spread)
            # o_h(s) - m_h rounds once, and so does the sum with the change
            lower, upper = widen(lower + current, upper + current, u * current.abs())
            lower, upper = widen(lower, upper, elementwise_error(lower, upper, dtype, ulps=1))
        lower, upper = self.reduce_margins(lower), self.reduce_margins(upper)
        if self.output_mode == "logsumexp":  # max is exact; log-sum-exp rounds
            error = (self.num_heads + 4 * ELEMENTWISE_ULPS) * u * (
                magnitude(lower, upper) + self.temperature
            )
            lower, upper = widen(lower, upper, error)
        return lower, upper

    def predicted_unsafe(self, logit: torch.Tensor) -> torch.Tensor:
        """``d + calibration_bias > 0``, computed as ``not (d + b <= 0)`` so that a NaN margin
        (e.g. an overflow inside the network on extreme inputs) is predicted *unsafe*, never
        safe.

        Examples:
            >>> estimator = SafetyMarginEstimator(3, 2, [0])
            >>> estimator.predicted_unsafe(torch.tensor([-1.0, 1.0, float("nan")])).tolist()
            [False, True, True]
        """
        return ~(logit + self.calibration_bias.to(logit.dtype) <= 0)

    def _call_module(self, tensors: Sequence[torch.Tensor], **kwargs) -> tuple[torch.Tensor, ...]:
        observation, action = tensors
        margins = self.predict_margins(observation, action)
        logit = self.reduce_margins(margins).unsqueeze(-1)
        predicted_unsafe = self.predicted_unsafe(logit)
        return margins, logit, predicted_unsafe

    def extra_repr(self) -> str:
        return (
            f"obs_dim={self.obs_dim}, action_dim={self.action_dim}, num_heads={self.num_heads}, "
            f"hidden_sizes={self.hidden_sizes}, output_mode={self.output_mode!r}, "
            f"residual={self.residual}, heads={self.heads!r}, max_change={float(self.max_change):g}"
        )
