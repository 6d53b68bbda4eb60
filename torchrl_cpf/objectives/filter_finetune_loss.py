r"""FilterFinetuneLoss: back-propagation fine-tuning of the safety-margin estimator (paper IV-D).

The paper's loss (9)-(10), ``J`` minimised subject to the posterior constraint (8) relaxed into a
penalty, softened by the softmax output of the estimator and with the max of eq. (2) replaced by
a log-sum-exp. Only the estimator is trained: the base policy (actor, candidate grid) and the
critic are frozen (evaluated under ``torch.no_grad`` with detached parameters; they are not
parameters of this loss, so ``loss.parameters()`` are exactly the estimator's).

For a batch of dataset transitions ``(s_t, a_t, c_t)``:

* **Candidates.** The base policy at ``s_t`` (the actor, e.g. BEAR's, writes ``loc``/``scale``;
  BCQ's latent grid reads the observation itself) gives the grid's candidates ``a_i`` with base
  masses ``m_i`` (:class:`~torchrl_cpf.modules.product_candidate_grid.ProductCandidateGrid`).
* **Soft acceptance** (eq. 10). With the log-sum-exp margin ``d_i = T logsumexp_h(z^h(s, a_i) / T)``
  and the estimator's (fixed) ``calibration_bias`` ``b``, candidate ``i`` is accepted with weight
  ``sigma_i = sigmoid(-(d_i + b) / tau)``; with ``tau = 1`` this is exactly the softmax
  probability ``p(c_hat = 0; [0, d_i + b])`` of eq. (10) for margins that are logits. Margins
  in physical units need ``tau`` on their scale: the pipeline's lidar-closeness margins
  (``|d + b| < 0.3``) use 0.01; with 1 every ``sigma_i`` was 0.47-0.57 and the penalty never
  acted (docs/decisions.md, Fine-tuning).
* **Anchor** (``anchor_weight``, not in the paper): ``lambda * mean_t (d(s_t, a_t) -
  d_ref(s_t, a_t))^2`` against a frozen copy of the starting estimator. The penalty constrains
  only the dataset posterior, which is invariant to moving every margin together (the
  recalibration moves the bias back), so without it fine-tuning can shift the margins' units
  away from under a rule that relies on them.
* **Objective** ``J`` (DESIGN.md, "Fine-tuning (BP)"), ``objective=``:

  - ``"filter_distortion"`` (default): ``J(s) = -log sum_i m_i sigma_i``, the soft version of
    ``-log p(S) = KL(pi || pi_off)`` of the filtered policy (eq. 3) -- the base policy's mass
    the filter throws away;
  - ``"reward_value"``: ``J(s) = -sum_i w_i Q(s, a_i)``, ``w_i = m_i sigma_i / sum_j m_j sigma_j``
    (the soft filtered policy), ``Q = min_k Q_k`` of a frozen reward-critic ensemble.

* **Penalty** (eq. 9): ``beta * max(P^xi_soft[c=1 | c_hat=0] - delta'_soft, 0)`` with the
  sigmoid counts of
  :func:`~torchrl_cpf.calibration.smoothed_conservative_posterior.smoothed_conservative_posterior`
  on the batch's dataset pairs ``(s_t, a_t)``, the calibrator's ``xi``, prior, ``W_bar`` and
  ``epsilon``, and ``delta'_soft = (delta - epsilon) / (W_bar * P_soft[c_hat=0])`` (the formula
  of ``PosteriorCalibrator.forward``, evaluated on this loss's log-sum-exp margin; the gradient
  also flows through ``delta'_soft``).

How (9)-(10) compose here (a decision; the paper's exact J is in its unavailable supplementary)::

    L = mean_t J_soft(s_t)  +  beta * max(P^xi_soft - delta'_soft, 0)
        `- loss_objective -'    `-------- loss_posterior --------'

The expectation of eq. (10) over the softmax output enters twice, as what it is: in ``J`` through
the soft acceptance weights (``J`` is evaluated at the *expected* accepted mass, a mean-field
smoothing; ``-log`` of the expectation is a lower bound of the expected ``-log``, by Jensen), and
in the penalty through the sigmoid counts (each hard count replaced by its expectation). The min
over actions of eq. (9) is the filter itself: ``J`` is a function of the filtered policy over the
candidates. Only ``c_hat = 0`` carries a constraint (Theorem 1), so the penalty term is the
``j = 0`` one; it is a dataset-level quantity and is added once per batch, not per state.

**Candidate subsampling** (``num_candidate_samples``, default 64). The paper's BEAR grid has
10,201 candidates per state, too many to back-propagate through for a batch of states. With
``num_candidate_samples = k`` each state draws ``k`` i.i.d. grid indices from the normalised base
mass (:meth:`ProductCandidateGrid.sample_candidate_index`, exact for a product grid), so every draw
carries the same weight ``p(grid) / k`` and ``p(grid) * mean_j sigma_j`` is an unbiased estimate of
the soft accepted mass (``J`` is its ``-log``, consistent as ``k`` grows); for ``-Q_r`` the weights
are ``sigma_j / sum sigma``. ``None`` uses the whole grid exactly; a coarser grid (e.g.
``GaussianGridCandidates(2, step=0.4)``) with ``None`` is the deterministic alternative. Cost
measured on one CPU thread (256 states, 60-d observations, the default ``[256, 256]`` estimator
with 16 heads, forward + backward + Adam): 0.16 s per step with 64 draws, 0.80 s with 256.

**Margins.** If the estimator is in ``output_mode="logsumexp"`` its own reduction (and
temperature) is used; otherwise pass ``margin_temperature`` (it also overrides the estimator's).
Calibrate the bias for the same margin you fine-tune (set the estimator to ``"logsumexp"``,
``calibrator.refresh_margins()``, ``calibrator.calibrate(delta)``) so that ``b`` and ``d`` match.

.. warning::
   **After fine-tuning, ALWAYS recalibrate with hard counts**: put the estimator in its deployment
   ``output_mode``, call ``calibrator.refresh_margins()`` then ``calibrator.calibrate(delta)``.
   The chance-constraint guarantee comes from that calibration (Theorem 1 with exact counts), not
   from back-propagation: the soft penalty only steers training, it certifies nothing.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    >>> from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
    >>> from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
    >>> from torchrl_cpf.objectives.posterior_calibrator import PosteriorCalibrator
    >>> _ = torch.manual_seed(0)
    >>> class Gaussian(torch.nn.Module):
    ...     def forward(self, observation):
    ...         loc = 0.5 * observation[..., :2]
    ...         return loc, torch.full_like(loc, 0.3)
    >>> actor = TensorDictModule(Gaussian(), ["observation"], ["loc", "scale"])
    >>> estimator = SafetyMarginEstimator(4, 2, safety_indices=[2, 3], margins=0.5,
    ...     hidden_sizes=[16], output_mode="logsumexp", temperature=0.1)
    >>> obs = torch.randn(400, 4)
    >>> data = TensorDict({"observation": obs, "action": torch.rand(400, 2) * 2 - 1,
    ...     ("next", "cost"): (obs[:, 2:3] > 1.0).float()}, [400])
    >>> buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(400))
    >>> _ = buffer.extend(data)
    >>> calibrator = PosteriorCalibrator(estimator, buffer, epsilon=0.0, w_bar=1.0)
    >>> cert = calibrator.calibrate(delta=0.1)
    >>> loss = FilterFinetuneLoss(estimator, GaussianGridCandidates(2, step=0.5), calibrator,
    ...     actor=actor, num_candidate_samples=32, anchor_weight=100.0)
    >>> out = loss(buffer.sample(128))
    >>> sorted(k for k in out.keys() if k.startswith("loss_"))
    ['loss_anchor', 'loss_objective', 'loss_posterior']
    >>> out["loss_anchor"].item()  # nothing has moved from the frozen start yet
    0.0
    >>> (out["loss_objective"] + out["loss_posterior"] + out["loss_anchor"]).backward()
    >>> all(p.grad is not None for p in estimator.parameters())
    True
    >>> _ = calibrator.refresh_margins()  # after fine-tuning: ALWAYS recalibrate (hard counts)
    >>> calibrator.calibrate(delta=0.1).feasible
    True
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule

from torchrl_cpf.calibration.input_checks import check_delta_epsilon, check_real_number
from torchrl_cpf.calibration.smoothed_conservative_posterior import (
    smoothed_conservative_posterior,
)
from torchrl_cpf.modules.product_candidate_grid import ProductCandidateGrid
from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
from torchrl_cpf.objectives.posterior_calibrator import PosteriorCalibrator
from torchrl_cpf.utils.argument_checks import check_optional_positive_int

__all__ = ["FilterFinetuneLoss"]

_OBJECTIVES = ("filter_distortion", "reward_value")


class FilterFinetuneLoss(LossModule):
    """Loss (9)-(10) for fine-tuning a :class:`SafetyMarginEstimator` (see the module docstring).

    Args:
        estimator: the estimator to fine-tune (its parameters are made functional; its
            ``calibration_bias`` must be finite: calibrate before fine-tuning).
        candidates: the base policy's candidate grid (``GaussianGridCandidates`` for BEAR,
            ``LatentGridCandidates`` for BCQ); frozen.
        calibrator: the :class:`PosteriorCalibrator` of ``estimator`` on the offline dataset;
            gives ``xi``, the prior, ``W_bar``, ``epsilon`` and the defaults of ``delta``,
            ``beta`` and ``acceptance_temperature``.

    Keyword Args:
        actor: module run (frozen, ``DETERMINISTIC``) on the observation to write the grid's
            inputs (BEAR's actor writes ``loc``/``scale``); ``None`` when the grid reads the
            observation itself (BCQ's latent grid).
        objective: ``"filter_distortion"`` (default, ``J = -log`` soft accepted mass) or
            ``"reward_value"`` (``J = -`` soft filtered ``Q``; needs ``critic``).
        critic: frozen reward-critic ensemble with the signature of
            :class:`~torchrl_cpf.modules.q_value_ensemble.QValueEnsemble`
            (``(observation [N, 1, D], actions [N, k, A]) -> [K, N, k, 1]``; ``min`` over ``K``).
        delta: target threshold, ``epsilon < delta < 1``; ``None`` (default) uses the
            calibrator's most recently calibrated ``delta``.
        beta: penalty weight ``>= 0``; ``None`` uses ``calibrator.beta``.
        margin_temperature: log-sum-exp temperature ``T > 0`` over the heads; ``None`` uses the
            estimator's own ``"logsumexp"`` reduction (an error if it is in ``"max"`` mode).
        acceptance_temperature: sigmoid temperature ``tau > 0`` of the soft acceptance and of
            the smoothed counts; ``None`` uses ``calibrator.temperature`` (default 1, eq. 10).
        num_candidate_samples: candidates drawn per state (default 64); ``None`` = full grid.
        objective_batch_size: ``J`` is averaged over the first ``M`` states of the batch only
            (default ``None``: all of them) while the penalty uses the whole batch: the penalty
            costs one estimator call per transition and needs both classes (take a large batch),
            ``J`` costs ``k`` per state. A replay-buffer sample is random, so its first ``M``
            states are a random subset.
        anchor_weight: ``lambda >= 0`` of ``loss_anchor = lambda * mean_i (d_i - d_i^ref)^2``
            over the batch's dataset pairs, ``d^ref`` the margins of a frozen copy of the
            estimator as it was when this loss was built (the pre-trained one). Default 0: the
            paper's loss. Eq. (9) only constrains the dataset posterior, so it lets fine-tuning
            move every margin together (the recalibration then moves the bias back); where the
            margins are predictions in physical units (a closest lidar reading) and a deployment
            rule relies on those units (a cap on the predicted reading), the anchor keeps them.
        anchor_reference: the estimator whose margins the anchor keeps (copied and frozen);
            default ``None``: ``estimator`` as passed. A run resumed from a fine-tuning
            checkpoint passes the pre-trained estimator here.

    Outputs: ``loss_objective`` (``mean_t J_soft``), ``loss_posterior``, ``loss_anchor`` (0
    without an anchor) and the detached logs
    ``accepted_mass`` (soft, mean over states), ``accepted_mass_hard`` (``d + b <= 0`` with this
    loss's margin), ``filter_distortion`` (mean ``-log`` soft accepted mass), ``posterior_soft``,
    ``p_accept_soft``, ``delta_prime`` and, with a critic, ``filtered_q_value``.
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the loss (``set_keys``).

        Attributes:
            observation (NestedKey): the dataset state. Defaults to ``"observation"``.
            action (NestedKey): the dataset action (penalty counts). Defaults to ``"action"``.
            cost (NestedKey): the binary cost. Defaults to ``("next", "cost")``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        cost: NestedKey = ("next", "cost")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = [
        "loss_objective",
        "loss_posterior",
        "loss_anchor",
        "accepted_mass",
        "accepted_mass_hard",
        "filter_distortion",
        "posterior_soft",
        "p_accept_soft",
        "delta_prime",
    ]

    estimator_network: SafetyMarginEstimator
    estimator_network_params: TensorDictParams
    target_estimator_network_params: TensorDictParams
    candidate_grid: ProductCandidateGrid
    candidate_grid_params: TensorDictParams
    target_candidate_grid_params: TensorDictParams
    actor_network: TensorDictModuleBase
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    critic_network: nn.Module
    critic_network_params: TensorDictParams
    target_critic_network_params: TensorDictParams
    reference_network: SafetyMarginEstimator
    reference_network_params: TensorDictParams
    target_reference_network_params: TensorDictParams

    def __init__(
        self,
        estimator: SafetyMarginEstimator,
        candidates: ProductCandidateGrid,
        calibrator: PosteriorCalibrator,
        *,
        actor: TensorDictModuleBase | None = None,
        objective: str = "filter_distortion",
        critic: nn.Module | None = None,
        delta: float | None = None,
        beta: float | None = None,
        margin_temperature: float | None = None,
        acceptance_temperature: float | None = None,
        num_candidate_samples: int | None = 64,
        objective_batch_size: int | None = None,
        anchor_weight: float = 0.0,
        anchor_reference: SafetyMarginEstimator | None = None,
    ) -> None:
        if not isinstance(estimator, SafetyMarginEstimator):
            raise TypeError(
                "FilterFinetuneLoss fine-tunes a SafetyMarginEstimator, got "
                f"{type(estimator).__name__}"
            )
        if not isinstance(candidates, ProductCandidateGrid):
            raise TypeError(
                "candidates must be a ProductCandidateGrid (GaussianGridCandidates, "
                f"LatentGridCandidates), got {type(candidates).__name__}"
            )
        if not isinstance(calibrator, PosteriorCalibrator):
            raise TypeError(
                f"calibrator must be a PosteriorCalibrator, got {type(calibrator).__name__}"
            )
        if calibrator.estimator_network is not estimator:
            raise ValueError(
                "calibrator must be the PosteriorCalibrator of this estimator (its bias and the "
                "recalibration after fine-tuning must act on the estimator being fine-tuned)"
            )
        if actor is not None and not isinstance(actor, TensorDictModuleBase):
            raise TypeError(
                f"actor must be a TensorDictModule or None, got {type(actor).__name__}"
            )
        try:
            grid_action_dim = candidates.action_dim
        except AttributeError:  # LatentGridCandidates learns it at its first call
            grid_action_dim = None
        if grid_action_dim is not None and grid_action_dim != estimator.action_dim:
            raise ValueError(
                f"the candidate grid's action_dim ({grid_action_dim}) differs from the "
                f"estimator's ({estimator.action_dim})"
            )
        if objective not in _OBJECTIVES:
            raise ValueError(f"objective must be one of {_OBJECTIVES}, got {objective!r}")
        if objective == "reward_value" and critic is None:
            raise ValueError("objective='reward_value' (J = -Q_r) needs a critic")
        if critic is not None and not isinstance(critic, nn.Module):
            raise TypeError(f"critic must be an nn.Module, got {type(critic).__name__}")
        self.delta = (
            None if delta is None else check_delta_epsilon(delta, calibrator.epsilon)[0]
        )
        self.beta = (
            calibrator.beta if beta is None else check_real_number("beta", beta, minimum=0.0)
        )
        if margin_temperature is None:
            if estimator.output_mode != "logsumexp":
                raise ValueError(
                    f"the estimator's output_mode is {estimator.output_mode!r}: fine-tuning "
                    "replaces the max of eq. (2) by a log-sum-exp, so set "
                    "estimator.output_mode='logsumexp' or pass margin_temperature"
                )
        else:
            margin_temperature = check_real_number(
                "margin_temperature", margin_temperature, minimum=0.0, minimum_inclusive=False
            )
        self.margin_temperature = margin_temperature
        self.acceptance_temperature = (
            calibrator.temperature
            if acceptance_temperature is None
            else check_real_number("acceptance_temperature", acceptance_temperature,
                                   minimum=0.0, minimum_inclusive=False)
        )
        check_optional_positive_int("num_candidate_samples", num_candidate_samples, "full grid")
        self.num_candidate_samples = num_candidate_samples
        check_optional_positive_int("objective_batch_size", objective_batch_size, "every state")
        self.objective_batch_size = objective_batch_size
        self.objective = objective
        self.anchor_weight = check_real_number("anchor_weight", anchor_weight, minimum=0.0)
        if anchor_reference is not None and (
            not isinstance(anchor_reference, SafetyMarginEstimator)
            or anchor_reference.state_dict().keys() != estimator.state_dict().keys()
        ):
            raise ValueError(
                "anchor_reference must be a SafetyMarginEstimator of the estimator's architecture "
                f"(same parameters), got {type(anchor_reference).__name__}"
            )
        reference = None
        if self.anchor_weight > 0:
            reference = copy.deepcopy(estimator if anchor_reference is None else anchor_reference)

        super().__init__()
        self.convert_to_functional(estimator, "estimator_network", create_target_params=False)
        self._register_frozen(candidates, "candidate_grid")
        self.has_actor = actor is not None
        if actor is not None:
            self._register_frozen(actor, "actor_network")
        self.has_critic = critic is not None
        if critic is not None:
            self._register_frozen(critic, "critic_network")
        self.has_reference = reference is not None
        if reference is not None:  # the margins as they were before fine-tuning
            for p in reference.parameters():
                p.requires_grad_(False)
            self._register_frozen(reference, "reference_network")
        # not a submodule: the calibrator holds the replay buffer and the same estimator
        self.__dict__["calibrator"] = calibrator

    def _register_frozen(self, module: nn.Module, name: str) -> None:
        """Functional copy of a frozen network whose parameters are detached buffers (they share
        memory with the module but are not parameters of this loss)."""
        self.convert_to_functional(module, name, create_target_params=False)
        params = getattr(self, f"{name}_params")
        setattr(self, f"{name}_params", TensorDictParams(params.data, no_convert=True))

    # ------------------------------------------------------------------ keys
    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        return [keys.observation, keys.action, keys.cost]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator; in_keys follow the tensor keys

    # ------------------------------------------------------------------ pieces
    def _reduce(self, margins: torch.Tensor) -> torch.Tensor:
        if self.margin_temperature is None:
            return self.estimator_network.reduce_margins(margins)
        temperature = self.margin_temperature
        return temperature * torch.logsumexp(margins / temperature, dim=-1)

    @torch.no_grad()
    def _candidates(
        self, observation: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Candidates ``[N, k, A]``, their log weights ``[N, k]`` and, when subsampled,
        ``log p(grid)`` ``[N]`` (then the weights are the uniform ``log(1 / k)``)."""
        td = TensorDict({self.tensor_keys.observation: observation}, [observation.shape[0]])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            if self.has_actor:
                with self.actor_network_params.to_module(self.actor_network):
                    td = self.actor_network(td)
            grid = self.candidate_grid
            missing = [k for k in grid.in_keys if k not in td.keys(include_nested=True)]
            if missing:
                raise ValueError(
                    f"the candidate grid reads {missing}, which the actor did not write (pass "
                    "the base policy's actor, e.g. BEAR's, which writes 'loc' and 'scale')"
                )
            with self.candidate_grid_params.to_module(grid):
                axis_log_mass = grid.checked_axis_log_mass(td)
                if self.num_candidate_samples is None:
                    log_weight = grid.candidate_log_mass(td, axis_log_mass)
                    actions = grid.candidate_actions(td)
                    log_grid_mass = None
                else:
                    k = self.num_candidate_samples
                    index = grid.sample_candidate_index(td, k, axis_log_mass)
                    actions = grid.candidate_actions(td, index)
                    log_weight = torch.full(index.shape, -math.log(k), dtype=torch.float64,
                                            device=index.device)
                    log_grid_mass = torch.logsumexp(axis_log_mass, dim=-1).sum(-1)
        return actions.to(observation.dtype), log_weight, log_grid_mass

    @torch.no_grad()
    def _candidate_values(self, observation: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        with self.critic_network_params.to_module(self.critic_network):
            values = self.critic_network(observation.unsqueeze(-2), actions)
        expected = (*actions.shape[:-1], 1)
        if values.ndim != 4 or tuple(values.shape[1:]) != expected:
            raise ValueError(
                f"the critic must return [K, N, k, 1] = [K, {expected[0]}, {expected[1]}, 1] for "
                f"observations [N, 1, D] and actions [N, k, A], got {tuple(values.shape)}"
            )
        return values.amin(0).squeeze(-1)

    def _read(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, ...]:
        keys = self.tensor_keys
        present = tensordict.keys(include_nested=True)
        missing = [k for k in (keys.observation, keys.action, keys.cost) if k not in present]
        if missing:
            raise ValueError(
                f"FilterFinetuneLoss: the batch lacks the key(s) {missing}; it holds "
                f"{sorted(map(str, tensordict.keys(include_nested=True, leaves_only=True)))}"
            )
        flat = tensordict.reshape(-1)
        observation = flat.get(keys.observation)
        action = flat.get(keys.action)
        cost = flat.get(keys.cost).reshape(-1)
        if cost.numel() != observation.shape[0]:
            raise ValueError(
                f"{keys.cost!r} must hold one cost per transition, got shape "
                f"{tuple(tensordict.get(keys.cost).shape)} for batch {tuple(tensordict.shape)}"
            )
        return observation, action, cost

    def _current_delta(self) -> float:
        delta = self.delta if self.delta is not None else self.calibrator.delta
        if delta is None:
            raise ValueError(
                "no delta for the posterior penalty: pass delta= to FilterFinetuneLoss or call "
                "calibrator.calibrate(delta) first"
            )
        return delta

    # ------------------------------------------------------------------ loss
    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``loss_objective``, ``loss_posterior`` and the logs (see the class docstring)."""
        observation, action, cost = self._read(tensordict)
        mode = self.estimator_network.output_mode
        if self.margin_temperature is None and mode != "logsumexp":
            raise ValueError(
                f"the estimator's output_mode changed to {mode!r} after this loss was built; "
                "fine-tuning needs 'logsumexp' (or build the loss with margin_temperature)"
            )
        delta = self._current_delta()
        n_unsafe = int((cost == 1).sum())
        if n_unsafe == 0 or n_unsafe == cost.numel():
            raise ValueError(
                f"the batch holds {n_unsafe} unsafe and {cost.numel() - n_unsafe} safe "
                "transitions; the smoothed posterior needs both (sample a larger batch, e.g. "
                "with objective_batch_size to keep J cheap, or a stratified one)"
            )
        calibrator = self.calibrator
        bias = float(self.estimator_network_params["calibration_bias"])
        if not math.isfinite(bias):
            raise ValueError(
                f"the estimator's calibration_bias is {bias} (reject all): the soft filter is "
                "undefined; calibrate with a larger delta or start from a finite bias"
            )
        states = observation[: self.objective_batch_size]  # [M, D], M <= N
        actions, log_weight, log_grid_mass = self._candidates(states)
        tau = self.acceptance_temperature
        with self.estimator_network_params.to_module(self.estimator_network):
            candidate_margin = self._reduce(
                self.estimator_network.margins_for_candidates(states, actions)
            )  # [M, k]
            data_margin = self._reduce(
                self.estimator_network.predict_margins(observation, action)
            )  # [N]
        if self.has_reference:
            with torch.no_grad(), self.reference_network_params.to_module(self.reference_network):
                reference_margin = self._reduce(
                    self.reference_network.predict_margins(observation, action)
                )
            loss_anchor = self.anchor_weight * (data_margin - reference_margin).pow(2).mean()
        else:
            loss_anchor = data_margin.new_zeros(())

        # soft acceptance sigma_i = sigmoid(-(d_i + b) / tau), in log space
        log_accept = F.logsigmoid(-(candidate_margin + bias) / tau)
        log_weighted = log_weight.to(log_accept.dtype) + log_accept
        log_accepted_mass = torch.logsumexp(log_weighted, dim=-1)
        hard = (candidate_margin.detach() + bias <= 0).to(log_weight.dtype)
        accepted_mass_hard = (log_weight.exp() * hard).sum(-1)
        if log_grid_mass is not None:
            log_accepted_mass = log_accepted_mass + log_grid_mass.to(log_accept.dtype)
            accepted_mass_hard = accepted_mass_hard * log_grid_mass.exp()
        distortion = -log_accepted_mass  # [M]
        out: dict[str, torch.Tensor] = {}
        if self.objective == "filter_distortion":
            loss_objective = distortion.mean()
        if self.has_critic:
            values = self._candidate_values(states, actions)  # [M, k]
            weights = torch.softmax(log_weighted, dim=-1)
            filtered_value = (weights * values.to(weights.dtype)).sum(-1)
            if self.objective == "reward_value":
                loss_objective = -filtered_value.mean()
            out["filtered_q_value"] = filtered_value.detach().mean()

        soft = smoothed_conservative_posterior(
            data_margin, cost, bias, xi=calibrator.xi, temperature=tau, prior=calibrator.prior
        )
        delta_prime = (delta - calibrator.epsilon) / (calibrator.w_bar * soft.p_accept)
        loss_posterior = self.beta * torch.relu(soft.posterior - delta_prime)
        out = {
            "loss_objective": loss_objective,
            "loss_posterior": loss_posterior,
            "loss_anchor": loss_anchor,
            "accepted_mass": log_accepted_mass.detach().exp().mean(),
            "accepted_mass_hard": accepted_mass_hard.mean().to(torch.float32),
            "filter_distortion": distortion.detach().mean(),
            "posterior_soft": soft.posterior.detach(),
            "p_accept_soft": soft.p_accept.detach(),
            "delta_prime": delta_prime.detach(),
            **out,
        }
        td_out = TensorDict(out, batch_size=[])
        self._clear_weakrefs(tensordict, td_out, "estimator_network_params")
        return td_out
