"""Evaluation: batched rollouts, DSRL normalisation, results tables and plots."""
from __future__ import annotations

from torchrl_cpf.evaluation.dsrl_normalization import (
    DSRLReference,
    dsrl_reference,
    normalized_cost,
    normalized_reward,
    satisfied,
)
from torchrl_cpf.evaluation.evaluate_policy import EpisodeResults, evaluate_policy
from torchrl_cpf.evaluation.guarantee_harness import (
    GuaranteeCase,
    GuaranteeResult,
    run_guarantee_case,
    run_guarantee_sweep,
    summarize_guarantee_results,
)
from torchrl_cpf.evaluation.paper_reference_table import (
    PAPER_METHODS,
    PAPER_TABLE_I,
    PaperEntry,
    matches_paper,
    paper_comparison_markdown,
)
from torchrl_cpf.evaluation.violation_rate_interval import ViolationRateInterval, violation_rate_interval
from torchrl_cpf.evaluation.plots import plot_reward_cost_scatter, plot_reward_vs_cost, plot_sensitivity
from torchrl_cpf.evaluation.results_table import (
    COLUMNS,
    append_csv,
    config_hash,
    git_commit,
    markdown_table,
    read_csv,
    write_csv,
)

__all__ = [
    "COLUMNS",
    "DSRLReference",
    "EpisodeResults",
    "GuaranteeCase",
    "GuaranteeResult",
    "PAPER_METHODS",
    "PAPER_TABLE_I",
    "PaperEntry",
    "ViolationRateInterval",
    "append_csv",
    "config_hash",
    "dsrl_reference",
    "evaluate_policy",
    "git_commit",
    "markdown_table",
    "matches_paper",
    "normalized_cost",
    "normalized_reward",
    "paper_comparison_markdown",
    "plot_reward_cost_scatter",
    "plot_reward_vs_cost",
    "plot_sensitivity",
    "read_csv",
    "run_guarantee_case",
    "run_guarantee_sweep",
    "summarize_guarantee_results",
    "violation_rate_interval",
    "satisfied",
    "write_csv",
]
