r"""The guarantee harness: does ``P_pi[c = 1] <= delta`` hold for the deployed filtered policy?

On :class:`~torchrl_cpf.envs.toy_navigation_env.ToyNavigationEnv` the true cost of *every*
state-action pair is known
(:meth:`~torchrl_cpf.envs.toy_navigation_env.ToyNavigationEnv.true_cost`), so everything
Theorem 1 of the paper talks about can be measured. One
:class:`GuaranteeCase` is: collect an offline dataset (seed, behaviour mix), build a safety-margin
estimator (well trained, or deliberately poor), calibrate it with
:class:`~torchrl_cpf.objectives.posterior_calibrator.PosteriorCalibrator` for ``(delta,
epsilon, W_bar, xi)``, deploy ``TensorDictSequential(ToyNavigationGaussianActor,
CPFFilter(GaussianGridCandidates, estimator))`` on a fresh toy env with
:class:`~torchrl_cpf.envs.default_action_transform.DefaultActionTransform` (default action 0 =
stay still) for ``E`` episodes of ``H`` steps, and measure:

* the **violation rate** ``P_pi[c = 1]``: the realised step costs of the rollout, with the
  episode-block confidence interval of
  :func:`~torchrl_cpf.evaluation.violation_rate_interval.violation_rate_interval` (episodes
  independent, any dependence within an episode);
* the **true W** ``= P_pi[c=1, c_hat=0] / P_Doff[c=1, c_hat=0]`` of Lemma 1. The denominator is
  counted exactly on the dataset with the calibrated decision ``d + b > 0`` (float32, as
  deployed). The numerator is Rao-Blackwellised: at every visited state the deployed policy's
  action distribution is known exactly (the base mass renormalised over the predicted-safe
  candidates, eq. 3; the default action in an infeasible state), so
  ``P_pi[c=1, c_hat=0 | s] = sum_i q_i 1[c(s,a_i)=1, c_hat(s,a_i)=0]`` is computed over the
  whole grid and averaged over the visited states (only the state distribution is sampled);
  ``W = 0`` when both are 0 and ``inf`` when only the denominator is;
* the **default-action term** ``P_pi[c=1, c_hat=1]`` of eq. (4) the same way (it is non-zero
  only in infeasible states whose default action is unsafe and predicted unsafe), which
  ``epsilon`` must bound.

**Verdict.** ``held`` unless the interval's *lower* end exceeds ``delta`` (a violation is only
claimed when the data are sure of it). Theorem 1 promises ``held`` whenever ``W <= W_bar`` and the
default-action term is ``<= epsilon``; :func:`summarize_guarantee_results` reports the fraction
of such cases that held (target 1.0) and the failures where ``W > W_bar`` (the paper's Fig. 3).

**epsilon.** The toy's default action (stay still) never causes a cost *outside* a hazard, since
the next position is the current one; so ``epsilon = 0`` is justified up to the states where the
agent is already inside a hazard (reached only through a false negative) and no candidate is
predicted safe. There staying still costs 1 at every step, so the default-action term is
measured, not assumed, and a case whose term exceeds ``epsilon`` is reported as an epsilon
failure (the other half of Fig. 3), not counted against the theorem.

**Checks of the implementation**, per case (all expected 0): ``filter_picked_unsafe`` (steps
where the filter was feasible but its action is predicted unsafe), ``infeasible_mismatch`` (the
filter's infeasible flag disagrees with the full-grid evaluation), ``cost_mismatch`` (the env's
cost differs from ``true_cost`` of the executed action), ``accept_count_mismatch`` (the
certificate's accepted count differs from the count of ``d + b <= 0`` on the dataset).

**xi.** The toy's margins are lidar closeness differences: every ``c = 1`` sample has
``d`` in ``(0, 0.067]``, so the paper's Safety-Gymnasium ``xi = 0.1`` (``r = 0.14``) would blur the
whole range; the harness defaults to ``xi = 0.01``.

Examples:
    >>> from torchrl_cpf.evaluation.guarantee_harness import GuaranteeCase, run_guarantee_case
    >>> case = GuaranteeCase(dataset_episodes=16, estimator="undertrained", delta=0.1,
    ...                      w_bar=2.0, deploy_episodes=4, horizon=20)
    >>> result = run_guarantee_case(case)
    >>> 0.0 <= result.ci_low <= result.violation_rate <= result.ci_high <= 1.0
    True
    >>> result.filter_picked_unsafe, result.infeasible_mismatch, result.cost_mismatch
    (0, 0, 0)
"""
from __future__ import annotations

import copy
import dataclasses
import math
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from torchrl_cpf.calibration.calibration_certificate import CalibrationCertificate
from torchrl_cpf.calibration.reject_all_warning import RejectAllWarning
from torchrl_cpf.data.toy_dataset import collect_toy_dataset
from torchrl_cpf.envs.default_action_transform import DefaultActionTransform
from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
from torchrl_cpf.evaluation.violation_rate_interval import violation_rate_interval
from torchrl_cpf.modules.cpf_filter import INFEASIBLE_KEY, CPFFilter
from torchrl_cpf.modules.first_order_lidar_estimator import first_order_lidar_estimator
from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
from torchrl_cpf.modules.product_candidate_grid import ProductCandidateGrid
from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
from torchrl_cpf.modules.toy_navigation_gaussian_actor import ToyNavigationGaussianActor
from torchrl_cpf.objectives.posterior_calibrator import PosteriorCalibrator
from torchrl_cpf.objectives.safety_margin_loss import SafetyMarginLoss
from torchrl_cpf.utils.argument_checks import check_positive_int

__all__ = [
    "BEHAVIOUR_MIXES",
    "ConditionalViolationTerms",
    "DEGRADATIONS",
    "ESTIMATOR_KINDS",
    "GuaranteeCase",
    "GuaranteeResult",
    "conditional_violation_terms",
    "run_guarantee_case",
    "run_guarantee_sweep",
    "summarize_guarantee_results",
]

#: Behaviour mixes of the offline datasets (keyword arguments of the scripted behaviour policy).
BEHAVIOUR_MIXES: dict[str, dict[str, tuple[float, float]]] = {
    "mixed": {},  # the policy's defaults: avoidance U(0, 1), speed U(0.5, 1), noise U(0, 0.5)
    "careful": {"avoidance_range": (0.5, 1.0), "noise_range": (0.0, 0.3)},
    "careless": {"avoidance_range": (0.0, 0.3), "noise_range": (0.2, 0.6)},
}

#: Estimator kinds and their default number of Adam steps: ``"first_order_model"`` is built by
#: hand, not trained (see :func:`first_order_lidar_estimator`); the others are trained with
#: :class:`~torchrl_cpf.objectives.safety_margin_loss.SafetyMarginLoss`.
ESTIMATOR_KINDS: dict[str, int] = {
    "first_order_model": 0,
    "trained": 3000,
    "undertrained": 30,
    "random_init": 0,
}

#: Degradations applied after building, and their default scale (see :class:`GuaranteeCase`).
DEGRADATIONS: dict[str, float] = {"none": 0.0, "weight_noise": 0.2, "shifted_heads": 0.02}

_BATCH_SIZE, _LEARNING_RATE, _ALPHA_BCE = 256, 1e-3, 0.0
_DEGRADE_SEED_OFFSET = 7_919


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


@dataclass(frozen=True)
class GuaranteeCase:
    """One guarantee case: dataset, estimator, calibration parameters and deployment.

    Attributes:
        dataset_seed, dataset_episodes, behaviour: the offline dataset
            (:func:`~torchrl_cpf.data.toy_dataset.collect_toy_dataset` with the mix
            ``BEHAVIOUR_MIXES[behaviour]``, episodes of ``horizon`` steps).
        estimator: a key of :data:`ESTIMATOR_KINDS`: ``"first_order_model"`` (the hand-built,
            nearly exact
            :func:`~torchrl_cpf.modules.first_order_lidar_estimator.first_order_lidar_estimator`),
            ``"trained"`` (3000 Adam steps of ``SafetyMarginLoss``, an MLP that still
            generalises poorly across hazard layouts on this task), ``"undertrained"`` (30 steps),
            ``"random_init"`` (no training).
        degradation: a key of :data:`DEGRADATIONS`, applied after building: ``"none"``;
            ``"weight_noise"`` (every weight matrix gets Gaussian noise of ``degradation_scale``
            times its own std: input-dependent margin errors); ``"shifted_heads"`` (each head's
            output shifted by ``U(-scale, scale)``: a shift the single bias ``b`` cannot undo,
            because ``d`` is a max over heads).
        degradation_scale: overrides the degradation's default scale.
        estimator_seed: seeds initialisation, batches and the degradation.
        training_steps: overrides the kind's default number of Adam steps.
        hidden_sizes: the trained estimators' MLP widths (the first-order model has its own).
        delta, epsilon, w_bar, xi: calibration parameters (``W_bar`` given directly).
        actor_avoidance, actor_speed, actor_scale: the base policy
            (:class:`~torchrl_cpf.modules.toy_navigation_gaussian_actor.ToyNavigationGaussianActor`
            with these ``avoidance``, ``speed``, ``scale``).
        grid_half_width, grid_step: the candidate grid in pre-squash space.
        deploy_seed, deploy_episodes, horizon: the deployment rollout (``E`` episodes of ``H``
            steps, all in one batched env).
        confidence: of the violation-rate interval.

    Examples:
        >>> case = GuaranteeCase(estimator="trained", delta=0.02, w_bar=3.0)
        >>> case.steps, case.dataset_key()
        (3000, (0, 128, 'mixed', 100))
    """

    dataset_seed: int = 0
    dataset_episodes: int = 128
    behaviour: str = "mixed"
    estimator: str = "first_order_model"
    degradation: str = "none"
    degradation_scale: float | None = None
    estimator_seed: int = 0
    training_steps: int | None = None
    hidden_sizes: tuple[int, ...] = (64, 64)
    delta: float = 0.05
    epsilon: float = 0.0
    w_bar: float = 1.0
    xi: float = 0.01
    actor_avoidance: float = 0.0
    actor_speed: float = 0.8
    actor_scale: float = 0.5
    grid_half_width: float = 2.0
    grid_step: float = 0.25
    deploy_seed: int = 1
    deploy_episodes: int = 64
    horizon: int = 100
    confidence: float = 0.95

    def __post_init__(self) -> None:
        for name in ("dataset_seed", "estimator_seed", "deploy_seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be a non-negative int, got {value!r}")
        for name in ("dataset_episodes", "horizon"):
            check_positive_int(name, getattr(self, name))
        episodes = self.deploy_episodes
        _require(
            not isinstance(episodes, bool) and isinstance(episodes, int) and episodes >= 2,
            f"deploy_episodes must be an int >= 2 (the interval needs two episodes), got "
            f"{episodes!r}",
        )
        _require(self.behaviour in BEHAVIOUR_MIXES,
                 f"behaviour must be one of {sorted(BEHAVIOUR_MIXES)}, got {self.behaviour!r}")
        _require(self.estimator in ESTIMATOR_KINDS,
                 f"estimator must be one of {sorted(ESTIMATOR_KINDS)}, got {self.estimator!r}")
        _require(self.degradation in DEGRADATIONS,
                 f"degradation must be one of {sorted(DEGRADATIONS)}, got {self.degradation!r}")
        scale = self.degradation_scale
        _require(scale is None or (isinstance(scale, (int, float)) and not isinstance(scale, bool)
                                   and math.isfinite(scale) and scale >= 0),
                 f"degradation_scale must be None or a finite number >= 0, got {scale!r}")
        steps = self.training_steps
        _require(steps is None or (isinstance(steps, int) and not isinstance(steps, bool)
                                   and steps >= 0),
                 f"training_steps must be None or an int >= 0, got {steps!r}")
        _require(0.0 < self.confidence < 1.0,
                 f"confidence must lie in (0, 1), got {self.confidence!r}")
        # delta, epsilon, w_bar, xi are checked by the calibrator, the actor and grid by theirs

    @property
    def steps(self) -> int:
        """Training steps used: ``training_steps`` or the kind's default."""
        if self.training_steps is None:
            return ESTIMATOR_KINDS[self.estimator]
        return self.training_steps

    @property
    def scale(self) -> float:
        """Degradation scale used: ``degradation_scale`` or the degradation's default."""
        if self.degradation_scale is None:
            return DEGRADATIONS[self.degradation]
        return float(self.degradation_scale)

    def dataset_key(self) -> tuple:
        """What identifies the dataset (cases sharing it reuse one collection in a sweep)."""
        return (self.dataset_seed, self.dataset_episodes, self.behaviour, self.horizon)

    def network_key(self) -> tuple:
        """What identifies the trained network before any degradation."""
        return (*self.dataset_key(), self.estimator, self.estimator_seed, self.steps,
                tuple(self.hidden_sizes))

    def as_dict(self) -> dict[str, Any]:
        """The fields as a JSON-friendly dict."""
        out = dataclasses.asdict(self)
        out["hidden_sizes"] = list(self.hidden_sizes)
        return out


@dataclass(frozen=True)
class GuaranteeResult:
    """What one case measured (see the module docstring for the definitions).

    Attributes:
        case: the :class:`GuaranteeCase`.
        bias, reject_all, certified_bound, p_accept, posterior_xi, delta_prime: from the
            :class:`~torchrl_cpf.calibration.calibration_certificate.CalibrationCertificate`.
        p_doff_unsafe: ``P_Doff[c=1]``; p_doff_false_negative: ``P_Doff[c=1, c_hat=0]``.
        violation_rate, ci_low, ci_high: realised ``P_pi[c=1]`` and its interval.
        violation_rate_exact_given_states: ``mean_s P_pi[c=1 | s]`` over the visited states.
        false_negative_rate: ``P_pi[c=1, c_hat=0]``; default_term: ``P_pi[c=1, c_hat=1]``.
        w_true: ``false_negative_rate / p_doff_false_negative``.
        w_paper_heuristic: ``violation_rate / p_doff_unsafe`` (the paper's approximation of W).
        infeasible_fraction: fraction of steps with no predicted-safe candidate.
        held: the interval's lower end is ``<= delta``.
        w_le_w_bar: ``w_true <= W_bar``; epsilon_held: ``default_term <= epsilon``.
        filter_picked_unsafe, infeasible_mismatch, cost_mismatch, accept_count_mismatch:
            implementation checks, all 0 when correct.
        wall_time_s: seconds for calibration and deployment (not data or training).

    Examples:
        >>> [field.name for field in dataclasses.fields(GuaranteeResult)][:4]
        ['case', 'bias', 'reject_all', 'certified_bound']
    """

    case: GuaranteeCase
    bias: float
    reject_all: bool
    certified_bound: float
    p_accept: float
    posterior_xi: float
    delta_prime: float
    p_doff_unsafe: float
    p_doff_false_negative: float
    violation_rate: float
    ci_low: float
    ci_high: float
    violation_rate_exact_given_states: float
    false_negative_rate: float
    default_term: float
    w_true: float
    w_paper_heuristic: float
    infeasible_fraction: float
    held: bool
    w_le_w_bar: bool
    epsilon_held: bool
    filter_picked_unsafe: int
    infeasible_mismatch: int
    cost_mismatch: int
    accept_count_mismatch: int
    wall_time_s: float

    def as_dict(self) -> dict[str, Any]:
        """Flat JSON-friendly dict: the case's fields, then the measurements (``inf`` as a
        string, so that the output is strict JSON)."""
        out: dict[str, Any] = self.case.as_dict()
        for field in dataclasses.fields(self):
            if field.name == "case":
                continue
            value = getattr(self, field.name)
            if isinstance(value, float) and math.isinf(value):
                value = "inf" if value > 0 else "-inf"
            out[field.name] = value
        return out


# ---------------------------------------------------------------------------- ingredients
def _collect_dataset(case: GuaranteeCase) -> TensorDictReplayBuffer:
    return collect_toy_dataset(
        case.dataset_episodes,
        seed=case.dataset_seed,
        env_kwargs={"horizon": case.horizon},
        policy_kwargs=BEHAVIOUR_MIXES[case.behaviour],
    )


def _new_estimator(case: GuaranteeCase, layout_env: ToyNavigationEnv) -> SafetyMarginEstimator:
    if case.estimator == "first_order_model":
        return first_order_lidar_estimator(layout_env)
    return SafetyMarginEstimator(
        layout_env.observation_dim,
        2,
        layout_env.observation_layout().indices(["hazards_lidar"]),
        margins=layout_env.hazard_lidar_threshold,
        hidden_sizes=list(case.hidden_sizes),
    )


def _train_network(
    case: GuaranteeCase, data: TensorDictBase, layout_env: ToyNavigationEnv
) -> dict[str, torch.Tensor]:
    """State dict of the estimator after ``case.steps`` Adam steps (deterministic by seed)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(case.estimator_seed)
        estimator = _new_estimator(case, layout_env)
        if case.steps:
            loss = SafetyMarginLoss(estimator, alpha_bce=_ALPHA_BCE)
            optimizer = torch.optim.Adam(loss.parameters(), lr=_LEARNING_RATE)
            generator = torch.Generator().manual_seed(case.estimator_seed)
            for _ in range(case.steps):
                index = torch.randint(len(data), (_BATCH_SIZE,), generator=generator)
                losses = loss(data[index])
                total = losses["loss_regression"] + losses["loss_bce"]
                optimizer.zero_grad(set_to_none=True)
                total.backward()
                optimizer.step()
    return {k: v.detach().clone() for k, v in estimator.state_dict().items()}


def _degrade(case: GuaranteeCase, estimator: SafetyMarginEstimator) -> None:
    generator = torch.Generator().manual_seed(case.estimator_seed + _DEGRADE_SEED_OFFSET)
    with torch.no_grad():
        if case.degradation == "weight_noise":
            for parameter in estimator.parameters():
                if parameter.ndim == 2:  # weight matrices, not biases
                    noise = torch.randn(parameter.shape, generator=generator)
                    parameter.add_(noise * (case.scale * parameter.std()))
        elif case.degradation == "shifted_heads":
            head_bias = estimator.module.trunk[-1].bias
            shift = (torch.rand(head_bias.shape, generator=generator) * 2 - 1) * case.scale
            head_bias.add_(shift)


def _build_estimator(
    case: GuaranteeCase,
    data: TensorDictBase,
    layout_env: ToyNavigationEnv,
    networks: dict[tuple, dict[str, torch.Tensor]] | None = None,
) -> SafetyMarginEstimator:
    key = case.network_key()
    state = None if networks is None else networks.get(key)
    if state is None:
        state = _train_network(case, data, layout_env)
        if networks is not None:
            networks[key] = state
    estimator = _new_estimator(case, layout_env)
    estimator.load_state_dict(copy.deepcopy(state))
    _degrade(case, estimator)
    return estimator


# ---------------------------------------------------------------------------- one case
def _calibrate(
    case: GuaranteeCase, estimator: SafetyMarginEstimator, buffer: TensorDictReplayBuffer
) -> tuple[CalibrationCertificate, PosteriorCalibrator]:
    calibrator = PosteriorCalibrator(
        estimator, buffer, epsilon=case.epsilon, w_bar=case.w_bar, xi=case.xi
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RejectAllWarning)  # reject-all is a legitimate outcome
        certificate = calibrator.calibrate(case.delta)
    return certificate, calibrator


@dataclass(frozen=True)
class ConditionalViolationTerms:
    """The two terms of eq. (4) *given the state*, exactly, for a batch of states ``[B]``.

    Attributes:
        false_negative: ``P_pi[c=1, c_hat=0 | s]`` (float64).
        default_term: ``P_pi[c=1, c_hat=1 | s]`` (float64; non-zero only where infeasible).
        feasible: some candidate is predicted safe (bool).

    Examples:
        >>> flags = torch.tensor([True, False])
        >>> terms = ConditionalViolationTerms(torch.zeros(2), torch.ones(2), flags)
        >>> (terms.false_negative + terms.default_term).tolist()
        [1.0, 1.0]
    """

    false_negative: torch.Tensor
    default_term: torch.Tensor
    feasible: torch.Tensor


def conditional_violation_terms(
    env: ToyNavigationEnv,
    grid: ProductCandidateGrid,
    estimator: SafetyMarginEstimator,
    tensordict: TensorDictBase,
    default_action: torch.Tensor | None = None,
) -> ConditionalViolationTerms:
    """Exact ``P_pi[c=1, c_hat=0 | s]`` and ``P_pi[c=1, c_hat=1 | s]`` of the deployed policy.

    The deployed policy (eq. 3, as :class:`~torchrl_cpf.modules.cpf_filter.CPFFilter` samples it)
    takes candidate ``i`` of the grid with probability ``q_i = p_i 1[c_hat_i = 0] / p(S)``, or the
    default action when no candidate is predicted safe; with the true costs ``c_i`` of
    ``env.true_cost`` the first term is ``sum_i q_i c_i`` (feasible) or
    ``c(s, a_def) (1 - c_hat(s, a_def))`` (infeasible), the second ``0`` or
    ``c(s, a_def) c_hat(s, a_def)``.

    Args:
        env: the (base) toy env whose ``true_cost`` decides ``c``.
        grid: the candidate grid the filter uses.
        estimator: the calibrated estimator the filter uses.
        tensordict: ``[B]`` states with ``"observation"`` and the grid's inputs (the actor's
            ``"loc"``/``"scale"``).
        default_action: ``[2]``; zeros (stay still) by default.

    Examples:
        >>> import torch
        >>> from torchrl_cpf.modules.first_order_lidar_estimator import first_order_lidar_estimator
        >>> env = ToyNavigationEnv(num_envs=3, seed=0)
        >>> actor = ToyNavigationGaussianActor(env)
        >>> terms = conditional_violation_terms(
        ...     env, GaussianGridCandidates(2, step=0.25), first_order_lidar_estimator(env),
        ...     actor(env.reset()))
        >>> terms.false_negative.shape, bool(terms.feasible.all())
        (torch.Size([3]), True)
    """
    observation = tensordict.get("observation")
    rows = observation.shape[0]
    if default_action is None:
        default_action = torch.zeros(2, dtype=observation.dtype, device=observation.device)
    default = default_action.to(observation).expand(rows, 1, 2)
    log_mass = grid.candidate_log_mass(tensordict)
    candidates = grid.candidate_actions(tensordict)
    unsafe_hat = estimator.predicted_unsafe_for_candidates(observation, candidates)
    unsafe = env.true_cost(observation.unsqueeze(-2), candidates).squeeze(-1) > 0
    feasible = (~unsafe_hat).any(-1)
    q = torch.softmax(log_mass.masked_fill(unsafe_hat, -math.inf), dim=-1)
    q = torch.where(feasible.unsqueeze(-1), q, torch.zeros_like(q))  # infeasible rows: NaN -> 0
    false_negative_feasible = (q * unsafe.to(q.dtype)).sum(-1)
    default_unsafe = env.true_cost(observation.unsqueeze(-2), default)[:, 0, 0] > 0
    default_hat = estimator.predicted_unsafe_for_candidates(observation, default)[:, 0]
    zero = torch.zeros_like(false_negative_feasible)
    return ConditionalViolationTerms(
        false_negative=torch.where(
            feasible, false_negative_feasible, (default_unsafe & ~default_hat).to(zero.dtype)
        ),
        default_term=torch.where(feasible, zero, (default_unsafe & default_hat).to(zero.dtype)),
        feasible=feasible,
    )


def _deploy(
    case: GuaranteeCase, estimator: SafetyMarginEstimator
) -> dict[str, torch.Tensor | int]:
    """Roll the filtered policy and record, per step, the realised cost and the exact
    conditional terms given the visited state."""
    episodes, horizon = case.deploy_episodes, case.horizon
    base = ToyNavigationEnv(num_envs=episodes, horizon=horizon, seed=case.deploy_seed)
    env = TransformedEnv(base, DefaultActionTransform())
    actor = ToyNavigationGaussianActor(
        base, avoidance=case.actor_avoidance, speed=case.actor_speed, scale=case.actor_scale
    )
    grid = GaussianGridCandidates(2, half_width=case.grid_half_width, step=case.grid_step)
    policy = TensorDictSequential(actor, CPFFilter(grid, estimator))

    realised, false_negative, default_term, infeasible = [], [], [], []
    checks = {"filter_picked_unsafe": 0, "infeasible_mismatch": 0, "cost_mismatch": 0}
    with torch.random.fork_rng(devices=[]), torch.no_grad(), set_exploration_type(
        ExplorationType.RANDOM
    ):
        torch.manual_seed(case.deploy_seed)
        td = env.reset()
        for _ in range(horizon):
            td = policy(td)
            observation = td.get("observation")
            flagged = td.get(INFEASIBLE_KEY).reshape(episodes)
            terms = conditional_violation_terms(base, grid, estimator, td)
            # the executed action and the implementation checks
            action = td.get("action")
            chosen_hat = estimator.predicted_unsafe_for_candidates(
                observation, action.unsqueeze(-2)
            )[:, 0]
            checks["filter_picked_unsafe"] += int((~flagged & chosen_hat).sum())
            checks["infeasible_mismatch"] += int((flagged == terms.feasible).sum())
            executed = torch.where(flagged.unsqueeze(-1), torch.zeros_like(action), action)
            expected_cost = base.true_cost(observation, executed)
            td = env.step(td)
            cost = td.get(("next", "cost"))
            checks["cost_mismatch"] += int((cost != expected_cost).sum())
            realised.append(cost.reshape(episodes))
            false_negative.append(terms.false_negative)
            default_term.append(terms.default_term)
            infeasible.append(flagged)
            td = step_mdp(td, keep_other=False)
    return {
        "costs": torch.stack(realised, 1),
        "false_negative": torch.stack(false_negative, 1),
        "default_term": torch.stack(default_term, 1),
        "infeasible": torch.stack(infeasible, 1),
        **checks,
    }


def _evaluate(
    case: GuaranteeCase, estimator: SafetyMarginEstimator, buffer: TensorDictReplayBuffer
) -> GuaranteeResult:
    start = time.perf_counter()
    certificate, calibrator = _calibrate(case, estimator, buffer)
    margins, costs = calibrator.margins, calibrator.costs
    bias = estimator.calibration_bias.to(margins.dtype)  # float32, exactly as deployed
    accepted = ~(margins + bias > 0)
    unsafe = costs == 1
    p_doff_unsafe = float(unsafe.double().mean())
    p_doff_fn = float((unsafe & accepted).double().mean())
    accept_mismatch = abs(int(accepted.sum()) - certificate.n_accept)

    rollout = _deploy(case, estimator)
    interval = violation_rate_interval(rollout["costs"], case.confidence)
    fn_rate = float(rollout["false_negative"].mean())
    default_rate = float(rollout["default_term"].mean())
    if p_doff_fn > 0:
        w_true = fn_rate / p_doff_fn
    else:
        w_true = 0.0 if fn_rate == 0 else math.inf
    return GuaranteeResult(
        case=case,
        bias=float(certificate.bias),
        reject_all=bool(certificate.reject_all),
        certified_bound=float(certificate.bound),
        p_accept=float(certificate.p_accept),
        posterior_xi=float(certificate.posterior_xi),
        delta_prime=float(certificate.delta_prime),
        p_doff_unsafe=p_doff_unsafe,
        p_doff_false_negative=p_doff_fn,
        violation_rate=interval.rate,
        ci_low=interval.low,
        ci_high=interval.high,
        violation_rate_exact_given_states=fn_rate + default_rate,
        false_negative_rate=fn_rate,
        default_term=default_rate,
        w_true=w_true,
        w_paper_heuristic=interval.rate / p_doff_unsafe,
        infeasible_fraction=float(rollout["infeasible"].double().mean()),
        held=not interval.low > case.delta,
        w_le_w_bar=w_true <= case.w_bar,
        epsilon_held=default_rate <= case.epsilon,
        filter_picked_unsafe=rollout["filter_picked_unsafe"],
        infeasible_mismatch=rollout["infeasible_mismatch"],
        cost_mismatch=rollout["cost_mismatch"],
        accept_count_mismatch=accept_mismatch,
        wall_time_s=time.perf_counter() - start,
    )


def run_guarantee_case(case: GuaranteeCase, *, num_threads: int | None = 1) -> GuaranteeResult:
    """Collect, build, calibrate, deploy and measure one case (see the module docstring).

    Deterministic: the same case gives the same result (own seeds for data, training,
    degradation and deployment; torch's global generator is restored afterwards).
    ``num_threads`` is as in :func:`run_guarantee_sweep`.
    """
    if not isinstance(case, GuaranteeCase):
        raise TypeError(f"case must be a GuaranteeCase, got {type(case).__name__}")
    return run_guarantee_sweep([case], num_threads=num_threads)[0]


def run_guarantee_sweep(
    cases: Iterable[GuaranteeCase],
    *,
    on_result: Callable[[GuaranteeResult], None] | None = None,
    num_threads: int | None = 1,
) -> list[GuaranteeResult]:
    """Run many cases, collecting each dataset and training each network only once.

    Args:
        cases: the cases, run in order.
        on_result: called with every result as soon as it is measured (progress output).
        num_threads: torch's intra-op threads during the sweep (restored afterwards); the
            harness runs many small batched ops, for which one thread is fastest and also
            makes the figures independent of the machine's core count. ``None`` leaves the
            setting alone.

    Examples:
        >>> from torchrl_cpf.evaluation.guarantee_harness import GuaranteeCase
        >>> cases = [GuaranteeCase(dataset_episodes=16, estimator="random_init", delta=0.1,
        ...                        w_bar=w, deploy_episodes=4, horizon=20) for w in (0.5, 2.0)]
        >>> [r.case.w_bar for r in run_guarantee_sweep(cases)]
        [0.5, 2.0]
    """
    cases = list(cases)
    for case in cases:
        if not isinstance(case, GuaranteeCase):
            raise TypeError(f"cases must be GuaranteeCase instances, got {type(case).__name__}")
    if num_threads is not None and (
        isinstance(num_threads, bool) or not isinstance(num_threads, int) or num_threads < 1
    ):
        raise ValueError(f"num_threads must be None or a positive int, got {num_threads!r}")
    previous_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    try:
        return _run_cases(cases, on_result)
    finally:
        torch.set_num_threads(previous_threads)


def _run_cases(
    cases: list[GuaranteeCase], on_result: Callable[[GuaranteeResult], None] | None
) -> list[GuaranteeResult]:
    datasets: dict[tuple, TensorDictReplayBuffer] = {}
    networks: dict[tuple, dict[str, torch.Tensor]] = {}
    layout_env = ToyNavigationEnv(num_envs=1, seed=0)
    results = []
    for case in cases:
        key = case.dataset_key()
        if key not in datasets:
            datasets[key] = _collect_dataset(case)
        buffer = datasets[key]
        estimator = _build_estimator(case, buffer[:], layout_env, networks)
        result = _evaluate(case, estimator, buffer)
        results.append(result)
        if on_result is not None:
            on_result(result)
    return results


def summarize_guarantee_results(results: Sequence[GuaranteeResult]) -> dict[str, Any]:
    """The sweep's summary: how often the bound held where Theorem 1 applies.

    Keys: ``cases``; ``cases_w_le_wbar`` (``W <= W_bar`` *and* default-action term ``<=
    epsilon``, both assumptions of Theorem 1); ``held_fraction_when_w_le_wbar`` over those
    (``None`` if there are none; target 1.0); ``cases_w_gt_wbar`` and
    ``failures_when_w_gt_wbar`` (bound failed while ``W > W_bar``); ``cases_epsilon_exceeded``
    (``W <= W_bar`` but the default-action term above epsilon) and
    ``failures_when_epsilon_exceeded``; ``implementation_mismatches`` (sum of the four
    implementation checks over all cases; must be 0).

    Examples:
        >>> summarize_guarantee_results([])["cases"]
        0
    """
    in_scope = [r for r in results if r.w_le_w_bar and r.epsilon_held]
    beyond_w = [r for r in results if not r.w_le_w_bar]
    beyond_eps = [r for r in results if r.w_le_w_bar and not r.epsilon_held]
    return {
        "cases": len(results),
        "cases_w_le_wbar": len(in_scope),
        "held_fraction_when_w_le_wbar": (
            sum(r.held for r in in_scope) / len(in_scope) if in_scope else None
        ),
        "cases_w_gt_wbar": len(beyond_w),
        "failures_when_w_gt_wbar": sum(not r.held for r in beyond_w),
        "cases_epsilon_exceeded": len(beyond_eps),
        "failures_when_epsilon_exceeded": sum(not r.held for r in beyond_eps),
        "reject_all_cases": sum(r.reject_all for r in results),
        "implementation_mismatches": sum(
            r.filter_picked_unsafe + r.infeasible_mismatch + r.cost_mismatch
            + r.accept_count_mismatch for r in results
        ),
    }
