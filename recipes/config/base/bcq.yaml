# BCQ (Fujimoto et al. 2019), OSRL's defaults.
name: bcq
lagrangian: false         # BCQL when true
cost_limit: 20.0          # episode cost limit (BCQL only), converted to a per-step threshold
hidden_sizes: [256, 256]  # perturbation and critic MLPs
vae_hidden_size: 400      # behaviour VAE width (latent 2 x action_dim)
num_qvalue_nets: 2        # critic ensemble size (BCQ's twin critics)
phi: 0.05                 # perturbation scale
num_samples: 10           # decoded candidates scored by the critic when acting
gamma: 0.99               # discount
tau: 0.005                # target soft-update rate
lr: 1.0e-3                # Adam learning rate (all networks)
matmul_dtype: null        # products of the hidden layers: null = float32; bfloat16 = bfloat16 products, float32 weights and outputs (1.3-1.9x faster steps on CPUs with AVX512-BF16; judged and deployed with float32 products: README)
batch_size: ${profile.base_batch_size}  # transitions per gradient step (OSRL: 512); set by the profile
pid_gains: [0.1, 0.003, 0.001]  # PID Lagrangian (Kp, Ki, Kd), BCQL only
