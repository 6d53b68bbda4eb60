"""One-shot exact calibration of the estimator's logit bias (paper Section IV-C.3)."""
from __future__ import annotations

from collections.abc import Sequence

import torch

from torchrl_cpf.calibration.calibration_certificate import CalibrationCertificate
from torchrl_cpf.calibration.conservative_counts import ConservativeCounts
from torchrl_cpf.calibration.input_checks import (
    check_delta_epsilon,
    check_real_number,
    resolve_prior,
)

__all__ = ["calibrate_bias"]


def calibrate_bias(
    margins: torch.Tensor,
    costs: torch.Tensor,
    delta: float = 0.02,
    epsilon: float = 0.0,
    w_bar: float = 5.0,
    xi: float = 0.1,
    prior: float | Sequence[float] | torch.Tensor | None = None,
) -> CalibrationCertificate:
    """The bias ``b`` maximising ``P_Doff[c_hat=0]`` subject to eq. (8), found exactly.

    ``c_hat = 1`` (predicted unsafe) iff ``d + b > 0``. The conservative posterior uses the
    closed xi-ball of the logits ``[0, d]``, in which ``d + b`` moves by at most
    ``r = sqrt(2) * xi``. All counts change only at the breakpoints ``-d_i`` and ``-d_i ± r``;
    one sort decides every interval between them, and the returned bias is an interior point
    (float32-representable, never a breakpoint). See :class:`ConservativeCounts` for the exact
    rules; build one yourself to calibrate many ``delta`` values on the same margins.

    Args:
        margins: 1-D tensor of raw margins ``d_i`` (``"unsafe_logit"`` without bias), finite.
        costs: 1-D tensor of the same length with values in {0, 1}; both present.
        delta: the chance-constraint threshold, ``epsilon < delta < 1``.
        epsilon: the bound on the default-action term of eq. (4), ``>= 0``.
        w_bar: ``W_bar`` itself (``> 0``), e.g. ``0.10 / P_Doff[c=1]`` for Goal1 tasks.
        xi: radius of the closed L2 ball in the 2-logit space, ``>= 0``.
        prior: ``None`` (empirical class frequencies), ``prior(c=1)``, or
            ``(prior(c=0), prior(c=1))``.

    Returns:
        A :class:`CalibrationCertificate`; ``cert.bias`` is ``math.inf`` (with a
        :class:`RejectAllWarning`) when only rejecting everything is feasible.

    Examples:
        >>> import torch
        >>> margins = torch.tensor([-2.0, -1.5, -1.0, -0.2, 0.5, 1.0])
        >>> costs = torch.tensor([0, 0, 0, 1, 1, 1])
        >>> cert = calibrate_bias(margins, costs, delta=0.2, w_bar=1.0, xi=0.1)
        >>> cert.feasible, cert.n_accept, cert.bound <= 0.2
        (True, 4, True)
        >>> cert.interval[0] < cert.bias < cert.interval[1]
        True
    """
    # cheap checks first, so that a bad scalar fails before the sort
    check_delta_epsilon(delta, epsilon)
    check_real_number("w_bar", w_bar, minimum=0.0, minimum_inclusive=False)
    check_real_number("xi", xi, minimum=0.0)
    if prior is not None:
        resolve_prior(prior, 1, 1)
    table = ConservativeCounts(margins, costs, xi=xi)
    return table.calibrate(delta=delta, epsilon=epsilon, w_bar=w_bar, prior=prior)
