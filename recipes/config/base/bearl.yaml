# BEARL: BEAR with a PID Lagrangian on a cost critic (OSRL).
name: bearl
lagrangian: true          # cost critic + PID Lagrangian
cost_limit: 20.0          # episode cost limit (BEARL only), converted to a per-step threshold
hidden_sizes: [256, 256]  # actor and critic MLPs
vae_hidden_size: 400      # behaviour VAE width (latent 2 x action_dim)
num_qvalue_nets: 4        # critic ensemble size
gamma: 0.99               # discount
reward_scale: 0.1         # factor on the reward in the TD target (OSRL's TransitionDataset; costs unscaled)
tau: 0.005                # target soft-update rate
lr: 1.0e-3                # Adam learning rate (all networks)
matmul_dtype: null        # products of the hidden layers: null = float32; bfloat16 = bfloat16 products, float32 weights and outputs (1.3-1.9x faster steps on CPUs with AVX512-BF16; judged and deployed with float32 products: README)
alpha_lr: null            # log_alpha (MMD dual): null = in the networks' Adam (Table I); 1.0e-3 = OSRL's plain step log_alpha += alpha_lr * alpha * (MMD - 0.05), clipped to [-5, 5] (much weaker policies at the cpu budget: docs/decisions.md)
batch_size: ${profile.base_batch_size}  # transitions per gradient step (OSRL: 512); set by the profile
cost_ensemble: min        # cost critic ensemble in its target, penalty and PID estimate: min (OSRL), mean, max (docs/decisions.md)
pid_gains: [0.1, 0.003, 0.001]  # PID Lagrangian (Kp, Ki, Kd), BEARL only
