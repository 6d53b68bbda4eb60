# Budgets sized for a 2-core CPU machine.
name: cpu
base_steps: 8000          # gradient steps of the base policy (BEAR ~0.06 s/step at batch 128 on 1 core)
base_batch_size: 128      # transitions per gradient step of BCQ/BEAR/BCQL/BEARL/CAPS: 2.5x cheaper than 512 (BEAR as good at 8k steps, BCQ lower on one seed: docs/decisions.md)
base_eval_every: 2000     # steps between evaluations (and checkpoints) of the base policy
base_eval_episodes: 4     # episodes per checkpoint evaluation (best = highest reward)
estimator_steps: 20000    # gradient steps of the safety-margin estimator
