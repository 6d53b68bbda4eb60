"""Modules: base-policy actors and critics, the safety-margin estimator, candidates, the filter."""
from __future__ import annotations

from torchrl_cpf.modules.bcq_actor import BCQActor
from torchrl_cpf.modules.bcq_perturbation import BCQPerturbation
from torchrl_cpf.modules.bear_actor import BEARActor
from torchrl_cpf.modules.caps_actor import CAPSPolicy, MultiHeadActor
from torchrl_cpf.modules.cdt_actor import CDTActor
from torchrl_cpf.modules.conditional_vae import ConditionalVAE
from torchrl_cpf.modules.constrained_decision_transformer import ConstrainedDecisionTransformer
from torchrl_cpf.modules.cpf_filter import CPFFilter
from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
from torchrl_cpf.modules.gaussian_policy_net import GaussianPolicyNet
from torchrl_cpf.modules.hazard_retreat_action import HazardRetreatAction
from torchrl_cpf.modules.interval_safe_set import interval_safe_mask
from torchrl_cpf.modules.latent_grid_candidates import LatentGridCandidates
from torchrl_cpf.modules.product_candidate_grid import ProductCandidateGrid
from torchrl_cpf.modules.q_value_ensemble import QValueEnsemble
from torchrl_cpf.modules.safety_margin_estimator import HAZARD_ENTRY_CLOSENESS, SafetyMarginEstimator

__all__ = [
    "HAZARD_ENTRY_CLOSENESS",
    "BCQActor",
    "BCQPerturbation",
    "BEARActor",
    "CAPSPolicy",
    "CDTActor",
    "CPFFilter",
    "ConditionalVAE",
    "ConstrainedDecisionTransformer",
    "GaussianGridCandidates",
    "GaussianPolicyNet",
    "HazardRetreatAction",
    "MultiHeadActor",
    "interval_safe_mask",
    "LatentGridCandidates",
    "ProductCandidateGrid",
    "QValueEnsemble",
    "SafetyMarginEstimator",
]
