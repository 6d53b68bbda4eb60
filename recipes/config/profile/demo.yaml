# The smallest budgets that still run every stage end to end (make demo, ~5 min on 2 cores).
name: demo
base_steps: 1500          # gradient steps of the base policy
base_batch_size: 128      # transitions per gradient step of the base policies
base_eval_every: 750      # steps between evaluations (and checkpoints) of the base policy
base_eval_episodes: 2     # episodes per checkpoint evaluation (best = highest reward)
estimator_steps: 6000     # gradient steps of the safety-margin estimator
