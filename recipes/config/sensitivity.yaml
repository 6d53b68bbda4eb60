# Fig. 3 of the paper (recipes/sensitivity.py): epsilon x W_bar grid, recalibrated per cell (no
# retraining), normalised reward and cost. Extends pipeline.yaml.
defaults:
  - pipeline                # dataset, estimator, filter, evaluation settings
  - override base: bcq      # the paper's Fig. 3 uses BCQ
  - _self_

task: PointGoal2            # the paper's Fig. 3 task (the most sensitive one)

sensitivity:
  epsilons: [0.012, 0.015, 0.018, 0.021]  # x axis: default-action risk epsilon (task default 0.018)
  w_bar_numerators: [0.05, 0.10, 0.15, 0.20]  # curves: W_bar = numerator / P_Doff[c=1]
  deltas: [0.02, 0.04, 0.08]  # thresholds; each point averages seeds x deltas (paper: 9 values)
  seeds: [0]                # training seeds (paper: [0, 10, 20])
  episodes: 4               # evaluation episodes per (seed, delta, cell) (paper: 20)
  highlight: 0.15           # the numerator drawn in black (the paper's default for Goal2)
  csv: docs/results/fig3_sensitivity.csv  # the plotted points (mean, std per grid cell)
  png: docs/results/fig3_sensitivity.png  # the figure
