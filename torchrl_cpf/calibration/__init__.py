"""The conservative-posterior calibration of the paper's Section IV-C, as pure tensor functions.

Examples:
    >>> import torch
    >>> from torchrl_cpf.calibration import calibrate_bias
    >>> cert = calibrate_bias(torch.tensor([-1.0, -0.5, 1.0]), torch.tensor([0, 0, 1]),
    ...                       delta=0.2, w_bar=1.0, xi=0.1)
    >>> cert.feasible, cert.n_accept
    (True, 2)
"""
from __future__ import annotations

from torchrl_cpf.calibration.calibrate_bias import calibrate_bias
from torchrl_cpf.calibration.calibration_certificate import CalibrationCertificate
from torchrl_cpf.calibration.conservative_counts import ConservativeCounts
from torchrl_cpf.calibration.reject_all_warning import RejectAllWarning
from torchrl_cpf.calibration.smoothed_conservative_posterior import (
    SmoothedPosterior,
    smoothed_conservative_posterior,
)

__all__ = [
    "CalibrationCertificate",
    "ConservativeCounts",
    "RejectAllWarning",
    "SmoothedPosterior",
    "calibrate_bias",
    "smoothed_conservative_posterior",
]
