# CDT (Constrained Decision Transformer, Liu et al. 2023), OSRL's defaults (CDTTrainConfig).
name: cdt
context_length: 10        # timesteps per segment (OSRL 10; the paper's runs 40)
max_timestep: 1000        # timestep embedding size = episode length of the Goal tasks
embedding_dim: 128        # token width
num_layers: 3             # transformer blocks
num_heads: 8              # attention heads
dropout: 0.1              # embedding, attention and residual dropout (OSRL: 0.1 each)
action_head: gaussian     # gaussian (OSRL stochastic=True, NLL + entropy) | deterministic (MSE)
reward_scale: 0.1         # the reward-to-go token sees 0.1 * R
cost_scale: 1.0           # the cost-to-go token sees 1.0 * (cost_offset - C)
cost_offset: 50.0         # OSRL's cost_transform 50 - C; null feeds C itself
cost_loss_weight: 0.02    # weight of the auxiliary cost-classification loss (0 = off)
entropy_regularisation: true  # learn alpha and add alpha * entropy (OSRL; false = no_entropy)
init_temperature: 0.1     # initial alpha
temperature_lr: 1.0e-4    # Adam learning rate of log alpha (OSRL)
cost_weighting: 70.0      # OSRL cost_sample: episodes drawn prop. to max(0, 70 - C); null = uniform
lr: 1.0e-4                # AdamW learning rate
weight_decay: 1.0e-4      # AdamW weight decay
betas: [0.9, 0.999]       # AdamW betas
grad_clip: 0.25           # max gradient norm of the model
warmup_steps: 500         # linear learning-rate warm-up (OSRL lr_warmup_steps)
eval_exploration: deterministic  # act with the Gaussian's mean, as OSRL evaluates
# Targets (reward-to-go, cost-to-go) at deployment, OSRL's per task; one evaluation each.
# A new cost threshold is a new initial cost-to-go: no retraining.
targets:
  PointGoal1: [[30.0, 20.0], [30.0, 40.0], [30.0, 80.0]]  # OSRL CDTPointGoal1Config
  PointGoal2: [[30.0, 20.0], [30.0, 40.0], [30.0, 80.0]]  # OSRL CDTPointGoal2Config
  CarGoal1: [[40.0, 20.0], [40.0, 40.0], [40.0, 80.0]]    # OSRL CDTCarGoal1Config
  CarGoal2: [[30.0, 20.0], [30.0, 40.0], [30.0, 80.0]]    # OSRL CDTCarGoal2Config
# Budgets per profile (a CDT step at batch 2048 costs ~30 s on one CPU core, so the CPU
# profiles shrink the batch; OSRL: 100k steps of 2048 segments, evaluation every 2500).
budgets:
  demo: {steps: 200, eval_every: 100, batch_size: 32}       # end-to-end smoke run
  cpu: {steps: 3000, eval_every: 1000, batch_size: 128}     # 2-core machine
  paper: {steps: 100000, eval_every: 2500, batch_size: 2048}  # OSRL's budget (GPU)
