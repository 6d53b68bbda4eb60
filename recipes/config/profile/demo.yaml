# The smallest budgets that still show the method working (make demo).
name: demo
base_steps: 6000          # gradient steps of the base policy
base_eval_every: 3000     # steps between evaluations (and checkpoints) of the base policy
base_eval_episodes: 2     # episodes per checkpoint evaluation (best = highest reward)
estimator_steps: 6000     # gradient steps of the safety-margin estimator
