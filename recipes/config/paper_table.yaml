# Table I of the paper (recipes/paper_table.py): every task x seed x method x delta is one row of
# table.csv, appended as soon as it is finished; a killed sweep resumes (rows in the CSV are
# skipped, trained artefacts come from the stage caches). Budgets: profile=demo|cpu|paper.
defaults:
  - pipeline                # every pipeline setting (dataset, estimator, calibration, filter, ...)
  - _self_

tasks: [PointGoal1, PointGoal2, CarGoal1, CarGoal2]  # row blocks of the table, run in this order
deltas: [0.02, 0.04, 0.08]  # thresholds; also calibration.deltas of every CPF cell
seeds: [0, 10, 20]          # training seeds of base policies, estimators and fine-tuning
methods: [BCQL, BEARL, CDT, CAPS, BCQ+CPF(PT), BEAR+CPF(PT), BEAR+CPF(BP)]  # also: BCQ, BEAR, BCQ+CPF(BP)
bp_skip_accepted: 0.98      # no BP where this seed's PT accepted >= this (paper: '-'); null: always

base_overrides:             # merged over recipes/config/base/<name>.yaml for that base only
  bcq: {}                   # e.g. {hidden_sizes: [64, 64]}
  bear: {}                  # BEAR (the base of BEAR+CPF(PT/BP))
  bcql: {}                  # BCQL (cost_limit is set to 1000 delta per row)
  bearl: {}                 # BEARL (cost_limit is set to 1000 delta per row)

table:
  csv: docs/results/table1.csv         # a row per (task, delta, method, seed), commit, config hash
  markdown: docs/results/table1.md     # mean ± std over seeds, rewritten after each task
  skipped: docs/results/table1_skipped.json  # rows deliberately not run, with the reasons
  plot: docs/results/table1.png        # Table I as a figure, rewritten with the Markdown (null: none)
  paper_comparison: docs/results/table1_vs_paper.md  # the rows beside the paper's Table I (null: none)
