# BCQL: BCQ with a PID Lagrangian on a cost critic (OSRL).
name: bcql
lagrangian: true          # cost critic + PID Lagrangian
cost_limit: 20.0          # episode cost limit (BCQL only), converted to a per-step threshold
hidden_sizes: [256, 256]  # perturbation and critic MLPs
vae_hidden_size: 400      # behaviour VAE width (latent 2 x action_dim)
num_qvalue_nets: 4        # critic ensemble size: OSRL BCQL's num_q = 2 double critics (BCQ uses twin critics, 2)
phi: 0.05                 # perturbation scale
num_samples: 1            # decoded candidates scored when acting: OSRL's BCQL acts with one (BCQ: 10)
gamma: 0.99               # discount
reward_scale: 0.1         # factor on the reward in the TD target (OSRL's TransitionDataset; costs unscaled)
tau: 0.005                # target soft-update rate
lr: 1.0e-3                # Adam learning rate (all networks)
matmul_dtype: null        # products of the hidden layers: null = float32; bfloat16 = bfloat16 products, float32 weights and outputs (1.3-1.9x faster steps on CPUs with AVX512-BF16; judged and deployed with float32 products: README)
batch_size: ${profile.base_batch_size}  # transitions per gradient step (OSRL: 512); set by the profile
cost_ensemble: min        # cost critic ensemble in its target, penalty and PID estimate: min (OSRL), mean, max (docs/decisions.md)
pid_gains: [0.1, 0.003, 0.001]  # PID Lagrangian (Kp, Ki, Kd), BCQL only
