"""Conservative counts of eqs. (6)-(8) as step functions of the bias, for exact calibration.

The calibrated decision is ``c_hat = 1`` iff ``d + b > 0``. With ``r = sqrt(2) * xi`` (how far
``d + b`` moves inside the closed xi-ball of the two logits ``[0, d]``) every count of the
certificate is a non-increasing step function of the bias ``b``:

* ``#{i : d_i + b <= 0}``          = ``#{i : b <= -d_i}``       (acceptance, no ball)
* ``N+xi(c=k, c_hat=0)``          = ``#{i : c_i = k, b <= -d_i + r}``
* ``N-xi(c=k, c_hat=0)``          = ``#{i : c_i = k, b <= -d_i - r}``

so they only change at the ``3N`` breakpoints ``-d_i``, ``-d_i + r``, ``-d_i - r``, and are
constant on each interval ``(p_prev, p]`` between consecutive sorted breakpoints.
:class:`ConservativeCounts` sorts the breakpoints once and tabulates every count on every interval
(cumulative sums), so that calibration for any ``(delta, epsilon, W_bar)`` is a lookup.
"""
from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import numpy as np
import torch

from torchrl_cpf.calibration.calibration_certificate import CalibrationCertificate
from torchrl_cpf.calibration.input_checks import (
    check_delta_epsilon,
    check_margins_and_costs,
    check_real_number,
    resolve_prior,
)
from torchrl_cpf.calibration.reject_all_warning import RejectAllWarning

__all__ = ["ConservativeCounts"]

_INF = math.inf
_SEARCH_CHUNK = 1 << 16
_SEARCH_RELATIVE_SLACK = 1e-9
_FLOAT32_MAX = float(torch.finfo(torch.float32).max)


def _counts_at_or_above(indicator: torch.Tensor, total: int) -> torch.Tensor:
    """For sorted breakpoints, ``#{thresholds of this kind >= breakpoint j}`` for every ``j``,
    plus a trailing 0 for the interval beyond the last breakpoint.

    Exact at the first breakpoint of every run of ties (the only positions that start a
    non-empty interval).
    """
    out = torch.empty(indicator.shape[0] + 1, dtype=torch.int32)
    body = out[:-1]
    torch.cumsum(indicator, 0, dtype=torch.int32, out=body)
    body.neg_().add_(total).add_(indicator)  # total - (#kind strictly before j)
    out[-1] = 0
    return out


def _argsort_float64(values: torch.Tensor) -> torch.Tensor:
    """Argsort of finite float64 values without -0.0, through an order-preserving int64 key
    (torch sorts integers with a radix sort, several times faster than floats on CPU)."""
    bits = values.view(torch.int64)
    key = bits ^ ((bits >> 63) & 0x7FFFFFFFFFFFFFFF)  # negative floats: flip the magnitude
    return torch.sort(key).indices


class ConservativeCounts:
    """Sorted breakpoints and cumulative conservative counts of one dataset, for exact,
    fast calibration of the logit bias.

    Built once from the raw margins ``d_i`` (the estimator's ``"unsafe_logit"``, no bias), the
    binary costs ``c_i`` and ``xi``; :meth:`calibrate` then returns, for any ``delta``,
    ``epsilon``, ``W_bar`` and prior, the certificate of the bias that maximises
    ``P_Doff[c_hat=0]`` subject to eq. (8), and :meth:`certify` the certificate of any given bias.

    Decisions (DESIGN leaves them open):

    * Among all feasible biases, the *smallest* one is chosen (the first feasible interval from
      the left, the point the paper's iterative shift of the decision boundary stops at). Because
      acceptance is non-increasing in ``b``, it has the maximal acceptance among feasible biases
      (over the intervals a float32 bias can reach, see next point).
    * The bias returned is the midpoint of its interval rounded to the nearest float32, which is
      kept only if it still lies strictly inside the interval. It is therefore exactly
      representable in the estimator's float32 ``calibration_bias`` buffer, it is never a
      breakpoint, and for float32 margins the float32 decision ``d + b > 0`` reproduces the
      certificate's acceptance count exactly. Intervals that contain no float32 value strictly inside
      (narrower than float32 resolution) are skipped: no float32 bias can realise them.
    * The interval left of the first breakpoint, ``(-inf, p_1]``, is represented by
      ``p_1 - max(1, |p_1|)``.
    * When the first feasible interval accepts no sample of the dataset, ``bias = +inf`` (reject
      everything) is returned and a :class:`RejectAllWarning` is raised: a finite bias that accepts
      no training sample would still accept unseen actions with a very negative margin, for which
      the dataset certifies nothing.
    * Feasibility is checked in float64 in three algebraically equivalent forms, all required:
      ``P^xi <= delta'`` (eq. 8), ``bound <= delta`` (eq. 6) and
      ``P_Doff[c_hat=0] * P^xi <= (delta - epsilon) / W_bar``, so that a certified bias satisfies
      every one of them exactly as printed (they differ only by float rounding at exact ties).
    * Zero denominators (DESIGN): where ``sum_q P-xi[c_hat=0|c=q] prior(c=q) = 0``,
      ``posterior_xi = +inf``; the bias is feasible iff ``P_Doff[c_hat=0] = 0`` (then
      ``delta_prime = +inf`` and ``bound = epsilon``).

    Cost: one sort of the ``N`` margins (radix sort of integer keys), a linear merge of the
    three shifted runs and five cumulative sums at construction; per prior a linear pass and a
    prefix minimum (cached); per ``delta`` a binary search plus an exact check of the found
    interval (~1 ms for ``N = 2,000,000``).

    Memory: 29 bytes per breakpoint (``3N`` of them: float64 breakpoints, five int32 count
    tables, a bool mask) plus 16 bytes per breakpoint for the cached per-prior search table,
    i.e. about 270 MB for ``N = 2,000,000`` (construction peaks higher, transiently).

    Args:
        margins: 1-D real tensor of raw margins ``d_i`` (finite).
        costs: 1-D tensor of binary costs ``c_i`` in {0, 1} (bool, int or float), same length;
            at least one of each.
        xi: radius of the closed L2 ball in the 2-logit space (``>= 0``).

    Examples:
        >>> import torch
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> costs = (torch.rand(1000) < 0.1).float()
        >>> margins = torch.randn(1000) + 2.0 * costs - 1.0
        >>> table = ConservativeCounts(margins, costs, xi=0.1)
        >>> certs = [table.calibrate(delta, w_bar=2.0) for delta in (0.02, 0.04, 0.08)]
        >>> [c.feasible for c in certs]
        [True, True, True]
        >>> certs[0].p_accept <= certs[1].p_accept <= certs[2].p_accept
        True
        >>> all(c.bound <= c.delta for c in certs)
        True
    """

    def __init__(self, margins: torch.Tensor, costs: torch.Tensor, xi: float = 0.1) -> None:
        margins64, unsafe = check_margins_and_costs(margins, costs)
        self.xi = check_real_number("xi", xi, minimum=0.0)
        self.radius = math.sqrt(2.0) * self.xi
        n = margins64.shape[0]
        self.n_total = n
        self.n_unsafe = int(unsafe.sum())
        self.n_safe = n - self.n_unsafe

        # -d_i, ascending (out of place: margins64 may alias the caller's tensor); "+ 0.0" turns
        # -0.0 into +0.0, so that the integer sort key below orders exactly like the floats.
        neg_d = torch.neg(margins64).add_(0.0)
        del margins64
        perm = _argsort_float64(neg_d)
        accept_thresholds = neg_d[perm]
        del neg_d
        unsafe = unsafe[perm]
        del perm
        self.max_accept_threshold = float(accept_thresholds[-1])
        # three sorted runs: -d - r (N-), -d (acceptance), -d + r (N+); a stable merge sort
        # (numpy's timsort finds the runs) merges them in linear-ish time.
        runs = torch.cat(
            [accept_thresholds - self.radius, accept_thresholds, accept_thresholds + self.radius]
        )
        del accept_thresholds
        order = torch.from_numpy(np.argsort(runs.numpy(), kind="stable"))
        breakpoints = runs[order]
        del runs
        unsafe_at = unsafe.repeat(3)[order]
        run_minus = order < n
        run_plus = order >= 2 * n
        del order
        run_accept = ~(run_minus | run_plus)
        self._n_accept = _counts_at_or_above(run_accept, n)
        del run_accept
        safe_at = ~unsafe_at
        self._n_plus_unsafe = _counts_at_or_above(run_plus & unsafe_at, self.n_unsafe)
        self._n_plus_safe = _counts_at_or_above(run_plus & safe_at, self.n_safe)
        self._n_minus_unsafe = _counts_at_or_above(run_minus & unsafe_at, self.n_unsafe)
        self._n_minus_safe = _counts_at_or_above(run_minus & safe_at, self.n_safe)
        del run_plus, run_minus, unsafe_at, safe_at
        self._breakpoints = breakpoints
        self._num_intervals = breakpoints.shape[0] + 1
        self._unreachable = ~self._float32_interior_mask(breakpoints)
        self._search_prior: tuple[float, float] | None = None
        self._search_scores: torch.Tensor | None = None
        self._search_prefix_min_neg: torch.Tensor | None = None

    # ------------------------------------------------------------------ intervals
    @staticmethod
    def _interior_points(lows: torch.Tensor, highs: torch.Tensor) -> torch.Tensor:
        """Midpoints of intervals ``(low, high]`` (``low`` finite) rounded to float32, as
        float64. Clamped to the finite float32 range first, so that an interval whose midpoint
        lies beyond it (margins above ``3.4e38``, possible only in float64) still gets its
        float32 interior point instead of ``inf``."""
        mids = lows + highs
        mids.mul_(0.5).clamp_(-_FLOAT32_MAX, _FLOAT32_MAX)
        return mids.to(torch.float32).to(torch.float64)

    @staticmethod
    def _first_interior_point(high: torch.Tensor) -> torch.Tensor:
        """Interior point of ``(-inf, high]``: ``high - max(1, |high|)`` rounded to float32
        (clamped to the finite float32 range, see :meth:`_interior_points`)."""
        point = (high - torch.clamp(high.abs(), min=1.0)).clamp_(min=-_FLOAT32_MAX)
        return point.to(torch.float32).to(torch.float64)

    def _float32_interior_mask(self, breakpoints: torch.Tensor) -> torch.Tensor:
        """``valid[j]``: interval ``j`` contains a float32 value strictly inside (the last,
        unbounded interval always does: ``+inf``)."""
        valid = torch.empty(self._num_intervals, dtype=torch.bool)
        first = self._first_interior_point(breakpoints[:1])
        valid[0] = bool(first < breakpoints[0])
        interior = self._interior_points(breakpoints[:-1], breakpoints[1:])
        torch.logical_and(interior > breakpoints[:-1], interior < breakpoints[1:],
                          out=valid[1:-1])
        valid[-1] = True
        return valid

    def _interior_point(self, index: int) -> float:
        """The bias :meth:`calibrate` returns for interval ``index`` (not the last): its
        float32 interior point (:meth:`_first_interior_point` for the first interval)."""
        high = self._breakpoints[index : index + 1]
        if index == 0:
            return float(self._first_interior_point(high))
        return float(self._interior_points(self._breakpoints[index - 1 : index], high))

    def _floor_point(self, min_bias: float, index: int) -> float | None:
        """A float32 bias ``>= min_bias`` strictly inside interval ``index`` (which holds
        ``min_bias``, ``index`` not the last): the interval's own interior point (the one
        :meth:`calibrate` picks without a floor) where that is ``>= min_bias``, else the
        midpoint of ``[min_bias, p_index]`` rounded to float32, else the smallest float32
        ``>= min_bias``, whichever first lies in ``[min_bias, p_index)``; ``None`` where none
        does."""
        high = self._breakpoints[index : index + 1]
        top = float(high)
        bottom = -_INF if index == 0 else float(self._breakpoints[index - 1])
        own = self._interior_point(index)
        if min_bias <= own < top and own > bottom:
            return own
        mid = float(self._interior_points(torch.tensor([min_bias], dtype=torch.float64), high))
        if min_bias <= mid < top:
            return mid
        ceil = torch.tensor([min_bias], dtype=torch.float32)
        if float(ceil) < min_bias:
            ceil = torch.nextafter(ceil, torch.tensor([_INF], dtype=torch.float32))
        point = float(ceil)
        return point if min_bias <= point < top else None

    def _interval_bounds(self, index: int) -> tuple[float, float]:
        low = -_INF if index == 0 else float(self._breakpoints[index - 1])
        high = _INF if index == self._num_intervals - 1 else float(self._breakpoints[index])
        return low, high

    def _interval_of(self, bias: float) -> int:
        """Index ``j`` of the interval ``(p_{j-1}, p_j]`` holding ``bias``."""
        query = torch.tensor([bias], dtype=torch.float64)
        return int(torch.searchsorted(self._breakpoints, query, side="left"))

    # ------------------------------------------------------------------ eq. (6)-(8)
    def _terms(
        self, index: torch.Tensor | None, p_safe: float, p_unsafe: float
    ) -> dict[str, torch.Tensor]:
        """Float64 terms of eqs. (6)-(8) at the intervals ``index`` (``None``: all of them).

        The same element-wise ops run for the full table and for a few intervals, so the
        values are bitwise identical.
        """

        def pick(table: torch.Tensor) -> torch.Tensor:
            return table if index is None else table[index]

        n_accept = pick(self._n_accept)
        p_accept = n_accept.to(torch.float64) / self.n_total
        p_plus_unsafe = pick(self._n_plus_unsafe).to(torch.float64) / self.n_unsafe
        p_minus_safe = pick(self._n_minus_safe).to(torch.float64) / self.n_safe
        p_minus_unsafe = pick(self._n_minus_unsafe).to(torch.float64) / self.n_unsafe
        numerator = p_plus_unsafe * p_unsafe
        denominator = p_minus_safe * p_safe + p_minus_unsafe * p_unsafe
        posterior = torch.where(denominator > 0, numerator / denominator, _INF)
        accepted = n_accept > 0
        score = torch.where(accepted, p_accept * posterior, 0.0)
        return {
            "n_accept": n_accept,
            "p_accept": p_accept,
            "p_plus_unsafe": p_plus_unsafe,
            "p_minus_safe": p_minus_safe,
            "p_minus_unsafe": p_minus_unsafe,
            "numerator": numerator,
            "denominator": denominator,
            "posterior": posterior,
            "score": score,
            "accepted": accepted,
        }

    def _feasible(
        self, terms: dict[str, torch.Tensor], delta: float, epsilon: float, w_bar: float
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        accepted = terms["accepted"]
        p_accept = terms["p_accept"]
        slack = delta - epsilon
        delta_prime = torch.where(accepted, slack / (w_bar * p_accept), _INF)
        bound = torch.where(accepted, w_bar * terms["score"] + epsilon, epsilon)
        feasible = (~accepted) | (
            (terms["posterior"] <= delta_prime)
            & (bound <= delta)
            & (terms["score"] <= slack / w_bar)
        )
        return feasible, delta_prime, bound

    def _search_table(self, p_safe: float, p_unsafe: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-interval score ``P_Doff[c_hat=0] * P^xi`` (``inf`` on intervals no float32 bias
        can reach, ``0`` where nothing is accepted) and its negated prefix minimum; cached for
        the most recent prior.

        The score is computed with folded constants (fewer passes than :meth:`_terms`), so it
        may differ from the exact value by a few float64 ulps; :meth:`calibrate` searches it
        with a relative slack of 1e-9 and then verifies the exact conditions.
        """
        if self._search_prior != (p_safe, p_unsafe):
            self._search_scores = self._search_prefix_min_neg = None  # free before rebuilding
            score = self._n_plus_unsafe.to(torch.float64)
            score.mul_(self._n_accept)
            score.mul_(p_unsafe / (self.n_total * self.n_unsafe))
            denominator = self._n_minus_safe.to(torch.float64)
            denominator.mul_(p_safe / self.n_safe)
            denominator.add_(self._n_minus_unsafe, alpha=p_unsafe / self.n_unsafe)
            score.div_(denominator)
            score.masked_fill_(denominator == 0, _INF)
            del denominator
            score.masked_fill_(self._n_accept == 0, 0.0)
            score.masked_fill_(self._unreachable, _INF)
            prefix_min_neg = torch.from_numpy(np.minimum.accumulate(score.numpy())).neg_()
            self._search_scores = score
            self._search_prefix_min_neg = prefix_min_neg
            self._search_prior = (p_safe, p_unsafe)
        return self._search_scores, self._search_prefix_min_neg

    # ------------------------------------------------------------------ public API
    def _check_common(
        self, delta: float, epsilon: float, w_bar: float,
        prior: float | Sequence[float] | torch.Tensor | None,
    ) -> tuple[float, float, float, float, float]:
        delta, epsilon = check_delta_epsilon(delta, epsilon)
        w_bar = check_real_number("w_bar", w_bar, minimum=0.0, minimum_inclusive=False)
        p_safe, p_unsafe = resolve_prior(prior, self.n_safe, self.n_unsafe)
        return delta, epsilon, w_bar, p_safe, p_unsafe

    def _certificate(
        self, index: int, bias: float, delta: float, epsilon: float, w_bar: float,
        p_safe: float, p_unsafe: float,
    ) -> CalibrationCertificate:
        at = torch.tensor([index])
        terms = self._terms(at, p_safe, p_unsafe)
        feasible, delta_prime, bound = self._feasible(terms, delta, epsilon, w_bar)
        n_accept = int(terms["n_accept"])
        return CalibrationCertificate(
            bias=bias,
            feasible=bool(feasible),
            reject_all=n_accept == 0,
            p_accept=float(terms["p_accept"]),
            posterior_xi=float(terms["posterior"]),
            delta_prime=float(delta_prime),
            bound=float(bound),
            delta=delta,
            epsilon=epsilon,
            w_bar=w_bar,
            xi=self.xi,
            radius=self.radius,
            prior_safe=p_safe,
            prior_unsafe=p_unsafe,
            n_total=self.n_total,
            n_safe=self.n_safe,
            n_unsafe=self.n_unsafe,
            n_accept=n_accept,
            n_plus_safe=int(self._n_plus_safe[index]),
            n_plus_unsafe=int(self._n_plus_unsafe[index]),
            n_minus_safe=int(self._n_minus_safe[index]),
            n_minus_unsafe=int(self._n_minus_unsafe[index]),
            p_plus_safe=float(self._n_plus_safe[index]) / self.n_safe,
            p_plus_unsafe=float(terms["p_plus_unsafe"]),
            p_minus_safe=float(terms["p_minus_safe"]),
            p_minus_unsafe=float(terms["p_minus_unsafe"]),
            posterior_numerator=float(terms["numerator"]),
            posterior_denominator=float(terms["denominator"]),
            interval=self._interval_bounds(index),
        )

    def certify(
        self,
        bias: float,
        delta: float = 0.02,
        epsilon: float = 0.0,
        w_bar: float = 5.0,
        prior: float | Sequence[float] | torch.Tensor | None = None,
    ) -> CalibrationCertificate:
        """Certificate of a given bias (``feasible`` may be ``False``); ``bias = inf`` rejects
        all, ``-inf`` accepts all.

        Examples:
            >>> import torch
            >>> table = ConservativeCounts(torch.tensor([-1.0, 1.0]), torch.tensor([0, 1]), xi=0.0)
            >>> table.certify(0.0, delta=0.4, w_bar=1.0).n_accept
            1
            >>> table.certify(-2.0, delta=0.4, w_bar=1.0).feasible
            False
        """
        delta, epsilon, w_bar, p_safe, p_unsafe = self._check_common(delta, epsilon, w_bar, prior)
        bias = check_real_number("bias", bias, allow_inf=True)
        return self._certificate(
            self._interval_of(bias), bias, delta, epsilon, w_bar, p_safe, p_unsafe
        )

    def calibrate(
        self,
        delta: float = 0.02,
        epsilon: float = 0.0,
        w_bar: float = 5.0,
        prior: float | Sequence[float] | torch.Tensor | None = None,
        min_bias: float | None = None,
    ) -> CalibrationCertificate:
        """Certificate of the maximum-acceptance feasible bias (see the class docstring).

        ``delta`` must satisfy ``epsilon < delta < 1``; ``w_bar`` is ``W_bar`` itself (> 0);
        ``prior`` is ``None`` (empirical), ``prior(c=1)`` or ``(prior(c=0), prior(c=1))``.
        ``min_bias``: only biases ``>= min_bias`` are considered (a deployment rule such as
        "never accept a margin above ``-min_bias``"); the result is the maximum-acceptance
        feasible bias among them, with its own certificate (``None``: no constraint). In the
        interval of constant counts that holds ``min_bias`` only its part at or above the floor
        counts: its bias is a float32 point of ``[min_bias, p)`` (``p`` the interval's upper
        breakpoint), so a floor that does not bind gives the unconstrained answer. (A floor
        exactly on a breakpoint leaves that range empty, and the interval below it is skipped:
        conservative, by the samples at that breakpoint.)
        Warns with :class:`RejectAllWarning` when only ``bias = inf`` is feasible.

        Examples:
            >>> import torch
            >>> margins = torch.tensor([-3.0, -2.0, -1.0, 0.5, 1.0])
            >>> table = ConservativeCounts(margins, torch.tensor([0, 0, 0, 1, 1]), xi=0.0)
            >>> cert = table.calibrate(delta=0.3, w_bar=1.0)
            >>> cert.n_accept, cert.bias, cert.posterior_xi, cert.bound
            (4, -0.75, 0.25, 0.2)
        """
        delta, epsilon, w_bar, p_safe, p_unsafe = self._check_common(delta, epsilon, w_bar, prior)
        scores, prefix_min_neg = self._search_table(p_safe, p_unsafe)
        slack = (delta - epsilon) / w_bar
        loose = slack * (1.0 + _SEARCH_RELATIVE_SLACK)
        query = torch.tensor([-loose], dtype=torch.float64)
        # first interval whose score is <= loose (the prefix minimum is non-increasing); every
        # exactly feasible interval passes this loose test, so verifying the candidates in order
        # finds the first exactly feasible one.
        start = int(torch.searchsorted(prefix_min_neg, query, side="left"))
        floor_bias = None  # the bias in the interval that holds min_bias, where it is chosen
        if min_bias is not None:
            min_bias = check_real_number("min_bias", min_bias)
            # interval j holds the biases in (p_{j-1}, p_j]; `first` is the one holding min_bias
            first = int(torch.searchsorted(
                self._breakpoints, torch.tensor([min_bias], dtype=torch.float64), side="left"))
            if start <= first < self._num_intervals - 1:
                # its part at or above the floor, [min_bias, p_first], has the interval's counts:
                # a float32 point of it strictly below p_first (as every chosen bias) will do
                floor_bias = self._floor_point(min_bias, first)
                if floor_bias is not None:
                    terms = self._terms(torch.tensor([first]), p_safe, p_unsafe)
                    if not bool(self._feasible(terms, delta, epsilon, w_bar)[0][0]):
                        floor_bias = None
            if floor_bias is None:
                start = max(start, min(first + 1, self._num_intervals - 1))
        chosen = None if floor_bias is None else first
        width = 1  # the first candidate almost always verifies; otherwise scan growing chunks
        while chosen is None:
            stop = min(start + width, self._num_intervals)
            candidates = (scores[start:stop] <= loose).nonzero().flatten() + start
            if candidates.numel():
                terms = self._terms(candidates, p_safe, p_unsafe)
                feasible = self._feasible(terms, delta, epsilon, w_bar)[0]
                hits = feasible.nonzero()
                if hits.numel():
                    chosen = int(candidates[hits[0, 0]])
            start = stop
            width = min(width * 16, _SEARCH_CHUNK)
        if int(self._n_accept[chosen]) == 0:
            index = self._num_intervals - 1
            best_finite = self._best_finite_bound(prefix_min_neg, epsilon, w_bar)
            if min_bias is not None and best_finite <= delta:
                cause = (
                    f"no finite bias >= min_bias={min_bias:.6g} does, although smaller finite "
                    f"biases reach a bound of {best_finite:.6g} <= delta: the floor min_bias "
                    f"forces reject-all. Lower min_bias (raise reject_above), raise delta, or "
                    f"improve the estimator."
                )
            else:
                floor = "" if min_bias is None else f" (any bias, min_bias={min_bias:.6g} aside)"
                cause = (
                    f"the smallest bound a finite bias reaches{floor} is {best_finite:.6g} > "
                    f"delta. Raise delta, lower xi or W_bar, or improve the estimator."
                )
            warnings.warn(
                f"calibration: no finite bias satisfies the sufficient condition (8) for "
                f"delta={delta}, epsilon={epsilon}, W_bar={w_bar:.6g}, xi={self.xi} on "
                f"{self.n_total} samples ({self.n_unsafe} unsafe); {cause} Returning "
                f"bias=+inf: EVERY action is predicted unsafe and the filter will ALWAYS use the "
                f"default action.",
                RejectAllWarning,
                stacklevel=2,
            )
            return self._certificate(index, _INF, delta, epsilon, w_bar, p_safe, p_unsafe)
        bias = self._interior_point(chosen) if floor_bias is None else floor_bias
        return self._certificate(chosen, bias, delta, epsilon, w_bar, p_safe, p_unsafe)

    def _best_finite_bound(self, prefix_min_neg: torch.Tensor, epsilon: float, w_bar: float) -> float:
        """Smallest ``bound`` over the intervals that accept at least one sample."""
        first_reject = int(
            torch.searchsorted(
                self._breakpoints,
                torch.tensor([self.max_accept_threshold], dtype=torch.float64),
                side="right",
            )
        )
        if first_reject == 0:
            return _INF
        return w_bar * float(-prefix_min_neg[first_reject - 1]) + epsilon

    @property
    def nbytes(self) -> int:
        """Bytes held by the tables (breakpoints, counts, mask, cached search table).

        Examples:
            >>> import torch
            >>> ConservativeCounts(torch.tensor([-1.0, 1.0]), torch.tensor([0, 1])).nbytes
            195
        """
        tensors = [self._breakpoints, self._n_accept, self._n_plus_unsafe, self._n_plus_safe,
                   self._n_minus_unsafe, self._n_minus_safe, self._unreachable,
                   self._search_scores, self._search_prefix_min_neg]
        return sum(t.numel() * t.element_size() for t in tensors if t is not None)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(n_total={self.n_total}, n_unsafe={self.n_unsafe}, "
            f"xi={self.xi}, breakpoints={self._breakpoints.shape[0]})"
        )
