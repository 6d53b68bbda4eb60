"""Table I of the paper: every task, seed, method and threshold, one CSV row each.

    python recipes/paper_table.py profile=cpu                       # all four tasks
    python recipes/paper_table.py profile=cpu 'tasks=[PointGoal1]' 'seeds=[0]'
    python recipes/paper_table.py -m 'tasks=[PointGoal1],[PointGoal2]' hydra/launcher=joblib_local

For each task and seed: BCQ, BEAR and the estimator are trained (or taken from the stage cache),
BCQ+CPF(PT) and BEAR+CPF(PT) evaluated per delta (``evaluate.evaluation_rows``), BEAR+CPF(BP)
fine-tuned per delta (``finetune.finetune``), BCQL and BEARL retrained per delta with
``cost_limit = 1000 delta`` and evaluated unfiltered, CDT and CAPS trained once and deployed
at each delta (cost-to-go token / per-step threshold of ``1000 delta``). Each finished row is merged into
``table.csv`` at once (with the git commit and the config hash behind it); the PT rows of a
(task, seed, base) cell are evaluated for all deltas together (the unfiltered base once) and
merged when the cell is done, each evaluation cached under ``artifacts/evaluation/`` as it
ends. A killed sweep resumes where it stopped; ``table.markdown`` (with ``table.plot`` and
``table.paper_comparison``, this project's rows beside the paper's Table I) is regenerated after
each task.
The CSV is read again before each row, so a row that a concurrent sweep of the same table has
finished meanwhile is not run twice (a row that the other sweep is still running is; split
concurrent sweeps by task, seed, method or delta).
"""
from __future__ import annotations

import sys
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from experiment_utils import (TableRowRunner, completed_keys, planned_rows, record_row,
                              record_skipped, write_markdown, write_paper_comparison, write_plot)
from torchrl_cpf.evaluation.results_table import pin_loaded_code

#: The recipes a sweep reaches only later (imported lazily by ``TableRowRunner``).
STAGE_RECIPES = ("train_base", "train_estimator", "evaluate", "finetune", "train_cdt", "train_caps")


def paper_table(cfg: DictConfig, command: str | None = None) -> Path | None:
    """Run (or resume) the sweep; returns the Markdown table's path (``command``: shown in it)."""
    pin_loaded_code(STAGE_RECIPES)  # rows record the commit of the code loaded now, all of it
    torch.set_num_threads(cfg.threads)
    t = cfg.table
    plan = planned_rows(list(cfg.tasks), list(cfg.seeds), list(cfg.methods), list(cfg.deltas))
    done = completed_keys(t.csv, t.skipped)
    run_row = TableRowRunner(cfg)
    with tqdm(total=len(plan), desc="Table I rows", initial=sum(k in done for k in plan)) as bar:
        for task in cfg.tasks:
            for key in (k for k in plan if k.task == task and k not in done):
                if key in completed_keys(t.csv, t.skipped):  # a concurrent sweep finished it
                    bar.update()
                    continue
                bar.set_postfix_str(f"{key.task} {key.method} 1000δ={1000 * key.delta:g} "
                                    f"seed {key.seed}")
                result = run_row(key)
                if isinstance(result, str):
                    record_skipped(key, result, t.skipped)
                else:
                    record_row(result, t.csv)
                bar.update()
            markdown = write_markdown(t.csv, t.markdown, list(cfg.methods), t.skipped, command)
            if t.get("plot"):
                write_plot(t.csv, t.plot, list(cfg.methods), _plot_title(cfg))
            if t.get("paper_comparison"):
                write_paper_comparison(t.csv, t.paper_comparison, list(cfg.methods),
                                       _comparison_heading(cfg, command))
    print(f"Table I: {t.csv} -> {markdown}")
    return markdown


def _plot_title(cfg: DictConfig) -> str:
    name = OmegaConf.select(cfg, "profile.name", default=None)
    return f"Table I ({name} profile; mean ± std over seeds)" if name else "Table I"


def _comparison_heading(cfg: DictConfig, command: str | None) -> str:
    name = OmegaConf.select(cfg, "profile.name", default=None)
    profile = f"the `{name}` profile's" if name else "this project's"
    made = f" Made by: `{command}`." if command else ""
    return (f"# Table I: {profile} rows beside the paper's\n\nPaper: its Table I, trained "
            "with the paper's budgets (this project's `profile=paper`). Here: this project's "
            f"rows from `{cfg.table.csv}`, trained with the budgets of the profile named above, "
            f"so the numbers are not expected to match where the budgets differ.{made}")


@hydra.main(config_path="config", config_name="paper_table", version_base="1.3")
def main(cfg: DictConfig) -> None:
    paper_table(cfg, "python recipes/paper_table.py " + " ".join(sys.argv[1:]))


if __name__ == "__main__":
    main()
