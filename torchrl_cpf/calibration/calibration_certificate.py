"""The certificate of a calibrated bias: every term of the paper's eqs. (6)-(8)."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

__all__ = ["CalibrationCertificate"]


@dataclass(frozen=True)
class CalibrationCertificate:
    """Every term of the sufficient condition (8) at one bias ``b``.

    The decision is ``c_hat = 1`` (predicted unsafe) iff ``d + b > 0``; ``r = sqrt(2) * xi`` is how
    far ``d + b`` moves inside the closed xi-ball of the two logits ``[0, d]``.

    Attributes:
        bias: the bias ``b`` (a float; ``math.inf`` rejects everything).
        feasible: whether (8) holds, ``posterior_xi <= delta_prime`` (and, equivalently,
            ``bound <= delta``; both are checked in float64).
        reject_all: ``True`` when no sample of the dataset is accepted (``calibrate`` then
            returns ``bias = inf``; ``certify`` of a large finite bias can give it too).
        p_accept: ``P_Doff[c_hat=0] = n_accept / n_total`` (no ball).
        posterior_xi: ``P^xi[c=1 | c_hat=0]`` of eq. (7), ``+inf`` where its denominator is 0.
        delta_prime: ``(delta - epsilon) / (w_bar * p_accept)``, ``+inf`` when ``p_accept = 0``.
        bound: ``w_bar * p_accept * posterior_xi + epsilon`` (eq. 6 with the conservative
            posterior); ``epsilon`` when ``p_accept = 0``. ``<= delta`` whenever feasible.
        delta, epsilon, w_bar, xi: the inputs; ``radius = sqrt(2) * xi``.
        prior_safe, prior_unsafe: ``prior(c=0)``, ``prior(c=1)``.
        n_total, n_safe, n_unsafe: ``N``, ``N(c=0)``, ``N(c=1)``.
        n_accept: ``#{i : d_i + b <= 0}``.
        n_plus_safe, n_plus_unsafe: ``N+xi(c=0, c_hat=0)``, ``N+xi(c=1, c_hat=0)``.
        n_minus_safe, n_minus_unsafe: ``N-xi(c=0, c_hat=0)``, ``N-xi(c=1, c_hat=0)``.
        p_plus_safe, p_plus_unsafe, p_minus_safe, p_minus_unsafe: ``P±xi[c_hat=0 | c=q]``.
        posterior_numerator: ``P+xi[c_hat=0|c=1] * prior(c=1)``.
        posterior_denominator: ``sum_q P-xi[c_hat=0|c=q] * prior(c=q)``.
        interval: ``(low, high)``: every count above is constant for biases in ``(low, high]``;
            a finite ``bias`` that ``calibrate`` returns lies strictly inside (``certify``'s
            may be ``high`` itself).

    Examples:
        >>> import torch
        >>> from torchrl_cpf.calibration.calibrate_bias import calibrate_bias
        >>> margins = torch.tensor([-2.0, -1.5, -1.0, 0.5, 1.0])
        >>> costs = torch.tensor([0.0, 0.0, 0.0, 1.0, 1.0])
        >>> cert = calibrate_bias(margins, costs, delta=0.1, w_bar=1.0, xi=0.1)
        >>> cert.feasible, cert.n_accept, round(cert.bias, 4), cert.bound <= cert.delta
        (True, 3, 0.25, True)
        >>> cert.interval[0] < cert.bias < cert.interval[1]
        True
    """

    bias: float
    feasible: bool
    reject_all: bool
    p_accept: float
    posterior_xi: float
    delta_prime: float
    bound: float
    delta: float
    epsilon: float
    w_bar: float
    xi: float
    radius: float
    prior_safe: float
    prior_unsafe: float
    n_total: int
    n_safe: int
    n_unsafe: int
    n_accept: int
    n_plus_safe: int
    n_plus_unsafe: int
    n_minus_safe: int
    n_minus_unsafe: int
    p_plus_safe: float
    p_plus_unsafe: float
    p_minus_safe: float
    p_minus_unsafe: float
    posterior_numerator: float
    posterior_denominator: float
    interval: tuple[float, float]

    def as_dict(self) -> dict[str, float | int | bool]:
        """Flat dictionary of every field (``interval`` split into ``interval_low/high``), for
        logging.

        Examples:
            >>> import torch
            >>> from torchrl_cpf.calibration.calibrate_bias import calibrate_bias
            >>> cert = calibrate_bias(torch.tensor([-1.0, 1.0]), torch.tensor([0, 1]),
            ...                       delta=0.3, w_bar=1.0)
            >>> cert.as_dict()["n_accept"]
            1
        """
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        low, high = out.pop("interval")
        out["interval_low"], out["interval_high"] = low, high
        return out

    def __str__(self) -> str:
        bias = "inf (reject all)" if math.isinf(self.bias) else f"{self.bias:.6g}"
        return (
            f"CalibrationCertificate(delta={self.delta:g}, bias={bias}, feasible={self.feasible}, "
            f"P[c_hat=0]={self.p_accept:.4f} ({self.n_accept}/{self.n_total}), "
            f"P^xi[c=1|c_hat=0]={self.posterior_xi:.4g} <= delta'={self.delta_prime:.4g}, "
            f"bound={self.bound:.4g}, W_bar={self.w_bar:.4g}, epsilon={self.epsilon:g}, "
            f"xi={self.xi:g}, N+/-(c=1)={self.n_plus_unsafe}/{self.n_minus_unsafe}, "
            f"N+/-(c=0)={self.n_plus_safe}/{self.n_minus_safe})"
        )
