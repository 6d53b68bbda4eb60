# Fig. 2 of the paper (recipes/inaccurate_estimator.py): the filtered base policy with estimator
# checkpoints from early training, each calibrated for one delta. Extends pipeline.yaml.
defaults:
  - pipeline                # base (bear), task, dataset, estimator, filter, evaluation settings
  - _self_

fig2:
  delta: 0.02               # the threshold every checkpoint is calibrated for (paper: 0.02)
  seeds: [0]                # seeds averaged per checkpoint (paper: [0, 10, 20])
  steps: 10000              # pre-training steps whose checkpoints are plotted (paper: 30000)
  checkpoint_every: 2000    # steps between plotted checkpoints (paper: 2000, 15 checkpoints)
  max_points: null          # plot at most this many of them, evenly spaced, first and last in (null: all)
  episodes: 4               # evaluation episodes per checkpoint and seed (paper: 20)
  include_selected: true    # also the pipeline's selected estimator (the paper's star)
  csv: docs/results/fig2_inaccurate_estimator.csv  # the plotted points
  png: docs/results/fig2_inaccurate_estimator.png  # the figure
