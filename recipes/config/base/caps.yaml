# CAPS (Chemingui et al., AAAI 2025): K heads on a shared body, switched per state by Q_c <= threshold.
# Defaults are the CAPS authors' CapsSACTrainConfig except where a comment says otherwise.
name: caps
variant: sac              # sac (CAPS(SAC), the paper's runs: SAC+BC heads) | iql (CAPS(IQL))
num_heads: 2              # policy heads K (CAPS default 2: one reward head, one cost head)
reward_weights: null      # per-head weight of Q_r in the head objective; null = CAPS's (1, ..., 1, 0)
cost_weights: null        # per-head lambda_k on Q_c; null = CAPS's 2k/(K-1) for k < K-1, 1 for the last head
hidden_sizes: [256, 256]  # actor body and critic MLPs (CAPS code: [512, 512]; OSRL-style 256 here)
num_qvalue_nets: 2        # networks per critic ensemble, reward and cost (CAPS: twin critics)
cost_limit: 20.0          # episode cost limit of the training-time evaluations; a deployment setting (no retraining)
gamma: 0.99               # discount
tau: 0.005                # target soft-update rate of both critic ensembles
lr: 1.0e-3                # Adam learning rate of the critics and the IQL value nets (CAPS critic_lr)
actor_lr: 1.0e-4          # Adam learning rate of the multi-head actor (CAPS actor_lr)
alpha_lr: 1.0e-4          # Adam learning rate of the SAC temperature (CAPS alpha_lr)
batch_size: ${profile.base_batch_size}  # transitions per gradient step (OSRL: 512); set by the profile
reward_scale: 0.1         # multiplier of the reward signal (CAPS(SAC)'s reward_scale)
cost_scale: 1.0           # multiplier of the cost signal (keep 1: the threshold is in cost units)
bc_weight: 1.0            # SAC: weight of the behaviour-cloning MSE of each head
q_normalizer: 2.5         # SAC: TD3+BC's alpha, the value term scaled to q_normalizer / mean|Q_mix|
init_temperature: 0.1     # SAC: starting entropy temperature alpha
learnable_temperature: true  # SAC: fit alpha to the target entropy -action_dim
expectile: 0.9            # IQL: expectile of V_r
cost_expectile: 0.9       # IQL: expectile of V_c on -Q_c (its lower side)
beta: 3.0                 # IQL: inverse temperature of the reward advantage weights
cost_beta: 3.0            # IQL: inverse temperature of the cost advantage weights
exploration: deterministic  # how evaluations act: deterministic (each head's mean, as CAPS) | random
