"""Losses: BCQ/BEAR (+ Lagrangian), CDT, CAPS, the safety-margin loss, the posterior calibrator."""
from __future__ import annotations

from torchrl_cpf.objectives.bcq_loss import BCQLoss
from torchrl_cpf.objectives.bear_loss import BEARLoss
from torchrl_cpf.objectives.caps_loss import CAPSLoss
from torchrl_cpf.objectives.cdt_loss import CDTLoss
from torchrl_cpf.objectives.filter_finetune_loss import FilterFinetuneLoss
from torchrl_cpf.objectives.pid_lagrangian import PIDLagrangian
from torchrl_cpf.objectives.posterior_calibrator import PosteriorCalibrator
from torchrl_cpf.objectives.safety_margin_loss import SafetyMarginLoss

__all__ = [
    "BCQLoss",
    "BEARLoss",
    "CAPSLoss",
    "CDTLoss",
    "FilterFinetuneLoss",
    "PIDLagrangian",
    "PosteriorCalibrator",
    "SafetyMarginLoss",
]
