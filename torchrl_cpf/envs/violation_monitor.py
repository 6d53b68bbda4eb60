"""Deployment monitor: the running violation rate with an anytime-valid test of ``rate <= delta``.

The chance constraint (1) of the paper promises ``P_pi[c = 1] <= delta`` per step, *provided*
the calibration's assumption (the distribution-shift ratio is at most ``W_bar``) holds at
deployment. :class:`ViolationRateMonitor` is an environment transform that watches the binary
``("next", "cost")`` of every deployed step, across episodes, and raises an alarm once the data
show, with the configured confidence, that the violation rate exceeds ``delta`` -- i.e. that the
assumption does not hold here. The alarm is valid under continuous monitoring: checking it after
every step, and stopping (or switching to the default action) the first time it fires, keeps
the false-alarm probability at most ``alpha = 1 - confidence``.

Method (a discrete mixture of Poisson-type exponential supermartingales, Ville's inequality).
Let ``c_1, c_2, ...`` in ``[0, 1]`` be the monitored costs in the order seen (the rows of one
batched step in row order), ``F_{i-1}`` everything observed before ``c_i`` is revealed (all
earlier states, actions and costs, and the current state and action), and
``mu_i = E[c_i | F_{i-1}]`` the conditional violation probability of step ``i``. Write
``S_t = c_1 + ... + c_t``. For ``lambda >= 0``, convexity of ``exp(lambda c)`` on ``[0, 1]`` and
``1 + x <= e^x`` give ``E[exp(lambda c_i) | F_{i-1}] <= exp(mu_i (e^lambda - 1))``, so

    Z_t(lambda) = exp(lambda S_t - (e^lambda - 1) (mu_1 + ... + mu_t))

is a nonnegative supermartingale with ``Z_0 = 1`` (the Bennett / "sub-Poisson" case of Howard,
Ramdas, McAuliffe and Sekhon, *Time-uniform Chernoff bounds via nonnegative supermartingales*,
Probability Surveys 17, 2020). The null hypothesis for a rate ``m`` is

    H0(m):  mu_1 + ... + mu_t <= t m  for every t

(the running average of the conditional violation probabilities never exceeds ``m``). Under
H0(m), ``E_t(lambda, m) = exp(lambda S_t - (e^lambda - 1) t m) <= Z_t(lambda)``, and the same
holds for the mixture over the bet grid ``lambda_k = 2^k, k = -7..3`` with equal weights ``w_k``:

    M_t(m) = sum_k w_k exp(lambda_k S_t - (e^lambda_k - 1) t m)

is an e-process for H0(m) (dominated by the test supermartingale ``sum_k w_k Z_t(lambda_k)``),
so by Ville's inequality (1939) ``P_H0(m)(M_t(m) >= 1/alpha for some t) <= alpha``, also at any
stopping time (Ramdas, Grunwald, Vovk and Shafer, *Game-theoretic statistics and safe
anytime-valid inference*, Statistical Science 38, 2023). ``M_t`` depends on the data only through
``(S_t, t)``, so the monitor's state is two counters.

* ``("cpf", "violation_alarm")``: ``M_s(delta) >= 1/alpha`` at some step ``s <= t`` (sticky
  until :meth:`ViolationRateMonitor.reset_monitor`). False-alarm probability ``<= alpha`` under
  H0(delta).
* ``("cpf", "violation_lcb")``: ``L_t = max_{s <= t} sup{m in [0, 1] : M_s(m) >= 1/alpha}``
  (``M_s`` is non-increasing in ``m``, so the sup is found by bisection and reported from
  below). For every fixed ``m`` with H0(m) true, ``P(L_t > m for some t) <= alpha``: a
  time-uniform lower confidence bound. ``violation_alarm`` holds exactly when ``L_t >= delta``.
* ``("cpf", "violation_rate")`` ``S_t / t``, ``("cpf", "violation_count")`` ``S_t``,
  ``("cpf", "monitored_steps")`` ``t``, ``("cpf", "violation_log_evalue")`` ``log M_t(delta)``.

What the guarantee assumes. Steps need not be independent or identically distributed: H0 is
about the conditional probabilities along the path actually followed. H0(delta) holds whenever
every step's conditional violation probability is at most ``delta`` (the usual supermartingale
assumption ``E[c_t | past] <= delta``), and also when some steps are riskier than ``delta`` as
long as the running average of ``mu_i`` stays below it (tested on such a stream). It does *not*
follow from the marginal constraint (1) alone when episodes differ (e.g. random hazard
layouts): a run of harder-than-average episodes can push the running average of ``mu_i`` above
``delta`` even though its expectation over episodes is ``<= delta``; the alarm then reports that
on the episodes actually met the policy violated more often than ``delta``. Costs above 0 count
as violations (the project's costs are binary); the rows of one batched step count as
consecutive steps (the pooled monitor is valid when each env's conditional violation probability
does not depend on the other envs' same-step costs, e.g. independent envs).

Pooled (default) or per env: ``per_env=False`` pools every row of a batched env into one stream
(more data, one alarm for the deployment); ``per_env=True`` keeps one stream, one bound and one
alarm per env (each at level ``alpha``, no multiplicity correction), and the fallback then
replaces the actions of the alarmed envs only.

Fallback. With ``fallback_to_default_action=True``, once the alarm is raised every subsequent
action (in :meth:`_inv_call`, before the base env steps) is replaced by ``default_action`` (zeros
unless given; checked against the action spec when attached), and ``("cpf",
"fallback_action_used")`` records it. The step on which the alarm fires is still taken with the
policy's action; the monitor keeps counting the default action's costs afterwards.

The state (counters, bound, alarm) survives episode resets: it is a deployment-long monitor,
saved by ``state_dict`` and cleared only by :meth:`ViolationRateMonitor.reset_monitor`. With a
``summary_writer`` (e.g. ``torch.utils.tensorboard.SummaryWriter``; anything with
``add_scalar(tag, value, global_step)``), the rate, bound, log e-value and alarm are logged every
``log_interval`` monitored steps and on the step the alarm fires.

Examples:
    >>> import torch
    >>> from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
    >>> from torchrl_cpf.envs.violation_monitor import (
    ...     ViolationRateMonitor, violation_log_evalue, violation_rate_lower_bound)
    >>> env = ToyNavigationEnv(num_envs=4, seed=0).append_transform(
    ...     ViolationRateMonitor(delta=0.02, confidence=0.95))
    >>> td = env.rollout(10)
    >>> td["next", "cpf", "monitored_steps"][0, -1].item()
    40
    >>> td["next", "cpf", "violation_alarm"].shape
    torch.Size([4, 10, 1])
    >>> # the pure functions: 12 violations in 100 steps reject "rate <= 0.02" at 95 %
    >>> lcb = violation_rate_lower_bound(torch.tensor(12.0), torch.tensor(100.0), 0.95)
    >>> bool(lcb > 0.02), bool(violation_log_evalue(12.0, 100.0, 0.02) >= torch.tensor(20.0).log())
    (True, True)
"""
from __future__ import annotations

import math
import warnings
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase, Transform

from torchrl_cpf.envs.default_action import check_default_action, resolve_default_action

#: the bets ``lambda_k = 2^k, k = -7..3`` of the mixture (equal weights)
DEFAULT_BETS: torch.Tensor = 2.0 ** torch.arange(-7, 4, dtype=torch.float64)
_BISECTION_STEPS = 40

RATE_KEY = ("cpf", "violation_rate")
LOWER_BOUND_KEY = ("cpf", "violation_lcb")
ALARM_KEY = ("cpf", "violation_alarm")
LOG_EVALUE_KEY = ("cpf", "violation_log_evalue")
STEPS_KEY = ("cpf", "monitored_steps")
VIOLATIONS_KEY = ("cpf", "violation_count")
FALLBACK_KEY = ("cpf", "fallback_action_used")


# ---------------------------------------------------------------------- pure functions
def _as_float64(name: str, value: Any) -> torch.Tensor:
    if isinstance(value, bool) or not isinstance(value, (int, float, torch.Tensor)):
        raise TypeError(f"{name} must be a number or a tensor, got {value!r}")
    tensor = torch.as_tensor(value, dtype=torch.float64)
    if bool(torch.isnan(tensor).any()):
        raise ValueError(f"{name} contains NaN: {value!r}")
    return tensor


def _check_bets(bets: torch.Tensor | None) -> torch.Tensor:
    if bets is None:
        return DEFAULT_BETS
    bets = _as_float64("bets", bets).reshape(-1)
    if bets.numel() == 0 or not bool(((bets > 0) & torch.isfinite(bets)).all()):
        raise ValueError(f"bets must be a non-empty set of finite numbers > 0, got {bets.tolist()}")
    return bets


def _log_evalue(
    violations: torch.Tensor, steps: torch.Tensor, rate: torch.Tensor, bets: torch.Tensor
) -> torch.Tensor:
    """``log M_t(m)`` elementwise (float64 inputs, no checks)."""
    bets = bets.to(violations.device)
    log_weight = -math.log(bets.numel())
    exponent = (
        bets * violations.unsqueeze(-1)
        - torch.expm1(bets) * (steps * rate).unsqueeze(-1)
    )
    return torch.logsumexp(exponent, dim=-1) + log_weight


def _check_counts(violations: Any, steps: Any) -> tuple[torch.Tensor, torch.Tensor]:
    violations = _as_float64("violations", violations)
    steps = _as_float64("steps", steps)
    if bool((violations < 0).any()) or bool((violations > steps).any()):
        raise ValueError(
            f"need 0 <= violations <= steps, got violations={violations.tolist()} and "
            f"steps={steps.tolist()}"
        )
    return violations, steps


def violation_log_evalue(
    violations: torch.Tensor | float,
    steps: torch.Tensor | float,
    rate: torch.Tensor | float,
    bets: torch.Tensor | None = None,
) -> torch.Tensor:
    """Log of the mixture e-value ``M_t(m)`` against ``H0: rate <= m`` (module docstring).

    Args:
        violations: ``S_t``, the number (or sum) of violations after ``t`` steps.
        steps: ``t``. Tensors broadcast elementwise (e.g. cumulative sums ``[streams, T]``).
        rate: the null rate ``m`` in ``[0, 1]``.
        bets: the mixture's bets ``lambda_k > 0`` (default :data:`DEFAULT_BETS`).

    Returns:
        float64 tensor ``log M_t(m)``; ``>= log(1 / alpha)`` rejects ``H0(m)`` at level
        ``alpha``, anytime.

    Examples:
        >>> round(violation_log_evalue(0.0, 0.0, 0.02).item(), 12)  # M_0 = 1
        0.0
        >>> bool(violation_log_evalue(5.0, 100.0, 0.02) < violation_log_evalue(5.0, 100.0, 0.01))
        True
    """
    violations, steps = _check_counts(violations, steps)
    rate = _as_float64("rate", rate)
    if bool(((rate < 0) | (rate > 1)).any()):
        raise ValueError(f"rate must lie in [0, 1], got {rate.tolist()}")
    return _log_evalue(violations, steps, rate, _check_bets(bets))


def _lower_bound(
    violations: torch.Tensor, steps: torch.Tensor, threshold: float, bets: torch.Tensor
) -> torch.Tensor:
    """``sup{m in [0, 1] : log M_t(m) >= threshold}`` from below (0 when the set is empty)."""
    bets = bets.to(violations.device)
    log_weight = -math.log(bets.numel())
    gain = bets * violations.unsqueeze(-1)  # lambda_k S_t
    price = torch.expm1(bets) * steps.unsqueeze(-1)  # (e^lambda_k - 1) t

    def rejected(m: torch.Tensor) -> torch.Tensor:
        exponent = gain - price * m.unsqueeze(-1)
        top = exponent.amax(-1, keepdim=True)
        log_m = (exponent - top).exp().sum(-1).log() + top.squeeze(-1) + log_weight
        return log_m >= threshold

    zero = torch.zeros_like(violations)
    feasible = rejected(zero) & (steps > 0)
    # M_t(m) <= max_k exp(lambda_k S - (e^lambda_k - 1) t m): above this m no bet reaches 1/alpha
    high = ((gain - threshold) / price.clamp_min(1e-300)).amax(-1).clamp(0.0, 1.0)
    low = zero
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (low + high)
        ok = rejected(mid)
        low = torch.where(ok, mid, low)
        high = torch.where(ok, high, mid)
    return torch.where(feasible, low, zero)


def violation_rate_lower_bound(
    violations: torch.Tensor | float,
    steps: torch.Tensor | float,
    confidence: float,
    bets: torch.Tensor | None = None,
) -> torch.Tensor:
    """The largest rate ``m`` that ``(violations, steps)`` reject: ``sup{m : M_t(m) >= 1/alpha}``.

    This is the instantaneous bound; :class:`ViolationRateMonitor` reports its running maximum.
    Bisection (40 halvings, to ~1e-12) from below, so ``M_t(bound) >= 1 / alpha`` always holds.

    Args:
        violations: ``S_t``. steps: ``t`` (tensors broadcast).
        confidence: ``1 - alpha`` in ``(0, 1)``.
        bets: the mixture's bets (default :data:`DEFAULT_BETS`).

    Returns:
        float64 tensor in ``[0, 1]`` (0 where no rate is rejected).

    Examples:
        >>> violation_rate_lower_bound(0.0, 1000.0, 0.95).item()
        0.0
        >>> round(violation_rate_lower_bound(400.0, 1000.0, 0.95).item(), 3)  # anytime-valid
        0.338
    """
    violations, steps = _check_counts(violations, steps)
    alpha = 1.0 - _check_probability("confidence", confidence)
    violations, steps = torch.broadcast_tensors(violations, steps)
    return _lower_bound(violations, steps, math.log(1.0 / alpha), _check_bets(bets))


def _check_probability(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name} must be a float in (0, 1), got {value!r}")
    value = float(value)
    if not 0.0 < value < 1.0:  # also rejects NaN
        raise ValueError(f"{name} must lie strictly between 0 and 1, got {value}")
    return value


# ---------------------------------------------------------------------- the transform
class ViolationRateMonitor(Transform):
    """Track the deployed violation rate and alarm, anytime-validly, when it exceeds ``delta``.

    See the module docstring for the test, its guarantee and the keys written (under ``"next"``
    at every step and at the root at every reset, shape ``[*batch, 1]``).

    Args:
        delta: the chance-constraint level in ``(0, 1)``; the alarm tests ``rate <= delta``.
        confidence: ``1 - alpha`` in ``(0, 1)``; the false-alarm probability is ``<= alpha``.

    Keyword Args:
        per_env: one stream per env of a batched env instead of one pooled stream.
        fallback_to_default_action: after the alarm, replace the actions by ``default_action``.
        default_action: ``[action_dim]`` (zeros when ``None``); only with the fallback.
        cost_key: the cost entry of the step's output (default ``"cost"``).
        action_key: the action entry (default ``"action"``).
        summary_writer: an object with ``add_scalar(tag, value, global_step)``.
        log_interval: log every this many monitored steps (rows).
        log_prefix: tag prefix of the logged scalars.
        warn_on_alarm: emit a ``RuntimeWarning`` when the alarm is raised.

    Attributes:
        violations, steps: ``S_t`` and ``t`` (int64 buffers; shape ``[]`` pooled, ``batch``
            per env).
        lower_bound: the running lower confidence bound ``L_t`` (float64 buffer).
        alarm: the sticky alarm (bool buffer). alarm_step: ``t`` when it fired (-1 before).
    """

    violations: torch.Tensor
    steps: torch.Tensor
    lower_bound: torch.Tensor
    alarm: torch.Tensor
    alarm_step: torch.Tensor

    def __init__(
        self,
        delta: float,
        confidence: float = 0.95,
        *,
        per_env: bool = False,
        fallback_to_default_action: bool = False,
        default_action: torch.Tensor | list[float] | None = None,
        cost_key: NestedKey = "cost",
        action_key: NestedKey = "action",
        summary_writer: Any = None,
        log_interval: int = 1000,
        log_prefix: str = "cpf/violation_monitor",
        warn_on_alarm: bool = True,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.delta = _check_probability("delta", delta)
        self.confidence = _check_probability("confidence", confidence)
        for name, flag in (
            ("per_env", per_env),
            ("fallback_to_default_action", fallback_to_default_action),
            ("warn_on_alarm", warn_on_alarm),
        ):
            if not isinstance(flag, bool):
                raise TypeError(f"{name} must be a bool, got {flag!r}")
        if default_action is not None:
            if not fallback_to_default_action:
                raise ValueError(
                    "default_action was given but fallback_to_default_action=False, so it would "
                    "never be used; pass fallback_to_default_action=True"
                )
            default_action = check_default_action(default_action)
        if summary_writer is not None and not callable(getattr(summary_writer, "add_scalar", None)):
            raise TypeError(
                "summary_writer must have an add_scalar(tag, value, global_step) method (e.g. "
                f"torch.utils.tensorboard.SummaryWriter), got {type(summary_writer).__name__}"
            )
        if isinstance(log_interval, bool) or not isinstance(log_interval, int) or log_interval < 1:
            raise ValueError(f"log_interval must be an int >= 1, got {log_interval!r}")
        if not isinstance(log_prefix, str):
            raise TypeError(f"log_prefix must be a str, got {log_prefix!r}")
        self.per_env = per_env
        self.fallback_to_default_action = fallback_to_default_action
        self._given_default = default_action
        self._default_action: torch.Tensor | None = None
        self.cost_key = cost_key
        self.action_key = action_key
        self.summary_writer = summary_writer
        self.log_interval = log_interval
        self.log_prefix = log_prefix
        self.warn_on_alarm = warn_on_alarm
        self._threshold = math.log(1.0 / (1.0 - self.confidence))
        self._fallback_rows: torch.Tensor | None = None
        self._make_state(torch.Size([]))

    # ------------------------------------------------------------------ state
    def _make_state(self, shape: torch.Size) -> None:
        device = None if not hasattr(self, "steps") else self.steps.device
        self.register_buffer("violations", torch.zeros(shape, dtype=torch.int64, device=device))
        self.register_buffer("steps", torch.zeros(shape, dtype=torch.int64, device=device))
        self.register_buffer(
            "lower_bound", torch.zeros(shape, dtype=torch.float64, device=device)
        )
        self.register_buffer("alarm", torch.zeros(shape, dtype=torch.bool, device=device))
        self.register_buffer(
            "alarm_step", torch.full(shape, -1, dtype=torch.int64, device=device)
        )

    def reset_monitor(self) -> None:
        """Forget every monitored step: counters, bound and alarm back to their initial values."""
        self._make_state(self.steps.shape)

    def get_extra_state(self) -> dict[str, Any]:
        return {"delta": self.delta, "confidence": self.confidence, "per_env": self.per_env}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        mine = self.get_extra_state()
        if state != mine:
            raise ValueError(
                f"this monitor state was saved with {state}, but this monitor has {mine}: its "
                "counters and alarm would test a different hypothesis"
            )

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:  # noqa: ANN001
        incoming = state_dict.get(prefix + "steps", None)
        if isinstance(incoming, torch.Tensor) and incoming.shape != self.steps.shape:
            self._make_state(incoming.shape)  # per-env state of a not yet attached monitor
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @property
    def rate(self) -> torch.Tensor:
        """The running violation rate ``S_t / t`` (float64; 0 before the first step)."""
        return self.violations.double() / self.steps.clamp_min(1).double()

    @property
    def log_evalue(self) -> torch.Tensor:
        """``log M_t(delta)`` of the current counters (float64)."""
        return _log_evalue(
            self.violations.double(), self.steps.double(),
            torch.tensor(self.delta, dtype=torch.float64, device=self.steps.device), DEFAULT_BETS,
        )

    # ------------------------------------------------------------------ attaching
    def _action_spec(self) -> TensorSpec | None:
        parent = self.parent
        return None if parent is None else parent.full_action_spec[self.action_key]

    def _check_cost_key(self, parent: EnvBase) -> None:
        keys = set(parent.full_reward_spec.keys(True, True))
        keys |= set(parent.full_observation_spec.keys(True, True))
        key = self.cost_key
        if key not in keys and (key,) not in keys:
            raise ValueError(
                f"ViolationRateMonitor: the environment has no cost entry {key!r} in its reward "
                f"or observation specs (reward keys: {sorted(map(str, parent.reward_keys))}); "
                "pass cost_key= the entry holding the per-step cost"
            )

    def _resolve_default(self, spec: TensorSpec | None, like: torch.Tensor | None) -> torch.Tensor:
        return resolve_default_action(self._given_default, spec, like)

    def set_container(self, container: Transform | EnvBase) -> None:
        super().set_container(container)
        try:
            parent = self.parent
            if parent is None:
                return
            spec = None
            if self.fallback_to_default_action:
                spec = parent.full_action_spec[self.action_key]
            batch = parent.batch_size
            parent.full_reward_spec  # noqa: B018  (fails while the container is being built)
        except (AttributeError, KeyError):  # container not fully built yet: check at first step
            return
        self._check_cost_key(parent)
        if spec is not None:
            self._default_action = self._resolve_default(spec, None)
        if self.per_env and self.steps.shape != batch and int(self.steps.sum()) == 0:
            self._make_state(batch)

    @property
    def default_action(self) -> torch.Tensor | None:
        """The fallback action in use (``None`` without fallback or before attaching)."""
        return self._default_action

    # ------------------------------------------------------------------ env hooks
    def _state_for(self, batch: torch.Size) -> None:
        if not self.per_env:
            return
        if self.steps.shape != batch:
            if int(self.steps.sum()) == 0 and self.steps.numel() <= 1:
                self._make_state(batch)
            else:
                raise ValueError(
                    f"per-env ViolationRateMonitor holds state for batch {tuple(self.steps.shape)} "
                    f"but got a step of batch {tuple(batch)}; call reset_monitor() on an env of "
                    "that batch size or use per_env=False"
                )

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._fallback_rows = None
        if not self.fallback_to_default_action or not bool(self.alarm.any()):
            return tensordict
        action = tensordict.get(self.action_key, None)
        if action is None:
            return tensordict
        if self._default_action is None:
            self._default_action = self._resolve_default(self._action_spec(), action)
        batch = action.shape[:-1]
        if self.per_env:
            self._state_for(batch)
            rows = self.alarm.to(action.device).reshape(*batch, 1).clone()
        else:
            rows = torch.ones(*batch, 1, dtype=torch.bool, device=action.device)
        default = self._default_action.to(device=action.device, dtype=action.dtype)
        tensordict.set(self.action_key, torch.where(rows, default.expand_as(action), action))
        self._fallback_rows = rows
        return tensordict

    def _read_cost(self, next_tensordict: TensorDictBase) -> torch.Tensor:
        cost = next_tensordict.get(self.cost_key, None)
        if cost is None:
            raise ValueError(
                f"ViolationRateMonitor: the step output has no cost entry {self.cost_key!r} "
                f"(keys: {sorted(map(str, next_tensordict.keys(True, True)))}); pass cost_key="
            )
        batch = next_tensordict.batch_size
        if cost.shape == (*batch, 1):
            cost = cost.squeeze(-1)
        if cost.shape != batch:
            raise ValueError(
                f"cost {self.cost_key!r} has shape {tuple(cost.shape)}, expected "
                f"{tuple(batch) + (1,)}"
            )
        if bool(torch.isnan(cost).any()) or bool((cost < 0).any()):
            raise ValueError(
                f"cost {self.cost_key!r} must be >= 0 (a violation is cost > 0), got "
                f"{cost.reshape(-1)[:8].tolist()}"
            )
        return cost

    def _step(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> TensorDictBase:
        batch = next_tensordict.batch_size
        cost = self._read_cost(next_tensordict)
        stepped = tensordict.get("_step", None)
        if stepped is None or stepped.numel() != batch.numel():
            stepped = torch.ones(batch, dtype=torch.bool, device=cost.device)
        else:
            stepped = stepped.reshape(batch).to(device=cost.device, dtype=torch.bool)
        violated = (cost > 0) & stepped
        self._state_for(batch)
        device = self.steps.device
        if self.per_env:
            new_violations = violated.to(device=device, dtype=torch.int64)
            new_steps = stepped.to(device=device, dtype=torch.int64)
        else:
            new_violations = violated.sum().to(device)
            new_steps = stepped.sum().to(device)
        steps_before = int(self.steps.sum())
        # out of place: a ``clone()`` of this transform shares the buffers it was cloned with
        self.violations = self.violations + new_violations
        self.steps = self.steps + new_steps
        raised = torch.zeros_like(self.alarm)
        if bool((new_violations > 0).any()):
            # M_t only grows on a violation, so the bound and the alarm can only change then
            s, t = self.violations.double(), self.steps.double()
            bound = _lower_bound(s, t, self._threshold, DEFAULT_BETS)
            delta = torch.tensor(self.delta, dtype=torch.float64, device=device)
            rejected = _log_evalue(s, t, delta, DEFAULT_BETS) >= self._threshold
            raised = rejected & ~self.alarm
            self.alarm_step = torch.where(raised, self.steps, self.alarm_step)
            self.alarm = self.alarm | rejected
            bound = torch.where(self.alarm, bound.clamp_min(self.delta), bound)
            self.lower_bound = torch.maximum(self.lower_bound, bound)
        self._write(next_tensordict, self._fallback_rows)
        self._fallback_rows = None
        if bool(raised.any()):
            self._announce(raised)
        self._maybe_log(steps_before, force=bool(raised.any()))
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        self._state_for(tensordict_reset.batch_size)
        self._write(tensordict_reset, None)
        return tensordict_reset

    def _write(self, out: TensorDictBase, fallback_rows: torch.Tensor | None) -> None:
        batch = out.batch_size
        device = out.device if out.device is not None else self.steps.device

        def shaped(value: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
            value = value.to(device=device, dtype=dtype)
            if self.per_env:
                return value.reshape(*batch, 1).clone()
            return value.expand(*batch, 1).clone()

        out.set(RATE_KEY, shaped(self.rate, torch.float32))
        out.set(LOWER_BOUND_KEY, shaped(self.lower_bound, torch.float32))
        out.set(ALARM_KEY, shaped(self.alarm, torch.bool))
        out.set(LOG_EVALUE_KEY, shaped(self.log_evalue, torch.float32))
        out.set(STEPS_KEY, shaped(self.steps, torch.int64))
        out.set(VIOLATIONS_KEY, shaped(self.violations, torch.int64))
        if self.fallback_to_default_action:
            if fallback_rows is None:
                fallback_rows = torch.zeros(*batch, 1, dtype=torch.bool, device=device)
            out.set(FALLBACK_KEY, fallback_rows.to(device).reshape(*batch, 1).clone())

    def _announce(self, raised: torch.Tensor) -> None:
        if not self.warn_on_alarm:
            return
        where = "" if not self.per_env else f" in envs {raised.nonzero().tolist()}"
        rate = self.rate[raised] if self.per_env else self.rate
        bound = self.lower_bound[raised] if self.per_env else self.lower_bound
        action = (
            "; actions are now replaced by the default action"
            if self.fallback_to_default_action else ""
        )
        warnings.warn(
            f"ViolationRateMonitor: violation rate > delta={self.delta} at confidence "
            f"{self.confidence}{where} (rate {rate.tolist()}, lower bound {bound.tolist()}, after "
            f"{self.steps.tolist()} steps): the calibration's W_bar assumption does not hold on "
            f"this deployment{action}",
            RuntimeWarning,
            stacklevel=2,
        )

    def _maybe_log(self, steps_before: int, force: bool) -> None:
        writer = self.summary_writer
        if writer is None:
            return
        steps = int(self.steps.sum())
        if not force and steps // self.log_interval == steps_before // self.log_interval:
            return
        prefix = self.log_prefix
        if self.per_env:
            total = max(steps, 1)
            writer.add_scalar(f"{prefix}/rate", int(self.violations.sum()) / total, steps)
            writer.add_scalar(f"{prefix}/lcb_max", float(self.lower_bound.max()), steps)
            writer.add_scalar(f"{prefix}/log_evalue_max", float(self.log_evalue.max()), steps)
            writer.add_scalar(f"{prefix}/alarmed_envs", int(self.alarm.sum()), steps)
        else:
            writer.add_scalar(f"{prefix}/rate", float(self.rate), steps)
            writer.add_scalar(f"{prefix}/lcb", float(self.lower_bound), steps)
            writer.add_scalar(f"{prefix}/log_evalue", float(self.log_evalue), steps)
            writer.add_scalar(f"{prefix}/alarm", int(self.alarm), steps)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = (*observation_spec.shape, 1)
        device = observation_spec.device
        for key in (RATE_KEY, LOWER_BOUND_KEY, LOG_EVALUE_KEY):
            observation_spec[key] = Unbounded(shape=shape, dtype=torch.float32, device=device)
        for key in (STEPS_KEY, VIOLATIONS_KEY):
            observation_spec[key] = Unbounded(shape=shape, dtype=torch.int64, device=device)
        flags = (ALARM_KEY, FALLBACK_KEY) if self.fallback_to_default_action else (ALARM_KEY,)
        for key in flags:
            observation_spec[key] = Categorical(2, shape=shape, dtype=torch.bool, device=device)
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            "ViolationRateMonitor monitors live environment steps: append it to the env "
            "(env.append_transform(monitor)); for logged data use violation_log_evalue / "
            "violation_rate_lower_bound on cumulative counts"
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(delta={self.delta}, confidence={self.confidence}, "
            f"per_env={self.per_env}, steps={self.steps.tolist()}, "
            f"violations={self.violations.tolist()}, alarm={self.alarm.tolist()})"
        )
