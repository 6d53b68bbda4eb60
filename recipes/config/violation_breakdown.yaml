# Where a filtered policy's cost comes from (recipes/violation_breakdown.py): the two terms of the
# paper's eq. (4) measured on a rollout, against what calibration assumed (W_bar, epsilon).
# Extends paper_table.yaml, so a cell's artefacts are the ones its Table I rows used.
defaults:
  - paper_table             # tasks, seeds, deltas, methods, base_overrides, every pipeline setting
  - _self_

breakdown:
  methods: [BEAR+CPF(PT), BEAR+CPF(BP)]  # CPF rows to break down (BCQ+CPF(PT), BCQ+CPF(BP) too)
  json: null                # one JSON list of all rows; null = artifacts/violation_breakdown/<task>_seed<seed>.json each
  trace: true               # keep the evaluation's steps: the estimator's error under the deployed policy, hazard entries, <task>_seed<seed>_trace.png next to the JSON
  boundary: 0.02            # accepted steps with -boundary < d + b <= 0 are "at the threshold" (d in lidar closeness)
