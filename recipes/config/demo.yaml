# make demo: the whole pipeline on PointGoal1 with small budgets (see recipes/demo.py).
defaults:
  - pipeline
  - override profile: demo
  - _self_

dataset:
  episodes: 40            # scripted episodes (the full 200-episode dataset: recipes/make_dataset.py)
evaluation:
  episodes: 2             # per method and delta (20 in the cpu profile); one round of 2 envs
filter:
  gaussian_step: 0.08     # 51 x 51 candidates instead of the paper's 101 x 101, for speed
