# The paper's budgets (Sec. VI-A): for a real machine, not for 2 CPU cores.
name: paper
base_steps: 400000        # T_total in {40, 60, 80} x 10^4; checkpoints every 10^4
base_batch_size: 512      # transitions per gradient step of the base policies (OSRL's)
base_eval_every: 10000    # steps between evaluations (and checkpoints)
base_eval_episodes: 20    # episodes per checkpoint evaluation (best = highest reward)
estimator_steps: 200000   # T_total - T_base
