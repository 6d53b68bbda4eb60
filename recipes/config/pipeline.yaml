# Shared configuration of the pipeline recipes (train_base, train_estimator, calibrate, evaluate,
# demo). Every stage caches its artefact under artifacts/<stage>/<config hash>/ and skips work
# already done, so a killed run resumes where it stopped.
defaults:
  - base: bear            # bcq | bear | bcql | bearl | cdt | caps (the last two: train_base.py hands over to train_cdt.py / train_caps.py)
  - profile: cpu          # budgets: demo | cpu | paper
  - _self_

task: PointGoal1          # PointGoal1 | PointGoal2 | CarGoal1 | CarGoal2
seed: 0                   # training seed (networks, sampling); datasets have their own seed
delta: null               # one threshold for calibrate/evaluate; null = calibration.deltas
artifacts: artifacts      # root directory of cached stage outputs
device: cpu               # torch device for training
threads: 2                # torch intra-op threads

dataset:
  episodes: 200           # scripted episodes of 1000 steps
  seed: 0                 # dataset seed
  workers: 2              # generation processes
  max_steps: null         # cut episodes shorter (demo); null = 1000
  path: null              # an existing DSRL HDF5 file to use instead (e.g. DSRL's own)
  dir: data               # where generated datasets are written

estimator:
  hidden_sizes: [128, 128]  # MLP of the safety-margin estimator (evaluated on every candidate the filter tests)
  margin: 0.9             # m_h (lidar closeness); null = the hazard-entry closeness (3 - 0.2) / 3
  alpha_bce: 0.0          # alpha_L, weight of the BCE term of L = L_reg + alpha_L L_bce (0: see docs/decisions.md)
  residual: true          # predict the step's change of the margins (o_h(s) - m_h + f(s, a))
  heads: max              # max (one head per named component: its closest bin) | bins (one per lidar bin) | bins_and_max
  lookahead: 10           # target horizon k: the closest safety reading over the next k steps (1 = the paper's next step)
  max_change: auto        # bound r of the predicted per-step change (r tanh(f / r)): auto (1.5 x the data's largest) | null (none) | a number
  normalize_inputs: true  # standardise observations with the training data's mean and std
  lr: 1.0e-3              # Adam learning rate
  batch_size: 512         # transitions per gradient step
  checkpoint_every: 2000  # steps between checkpoints (each evaluated when eval_checkpoints)

calibration:
  deltas: [0.02, 0.04, 0.08]  # thresholds of the chance constraint
  epsilon: null           # default-action risk; null = task default (0.018 Point, 0 Car)
  w_bar_numerator: null   # W_bar = numerator / P_Doff[c=1]; null = task default (0.10 / 0.15)
  xi: 0.02                # radius of the conservative ball in logit space (d is in lidar units)
  reject_above: 0.92      # never accept a predicted closest reading above this: hazard entry 0.9333 less one step (0.0096) and the estimator RMSE (0.006); bias >= margin - reject_above; null = no cap
  chunk_size: 65536       # transitions per chunk when computing margins over the dataset

filter:
  gaussian_half_width: 2.0      # BEAR candidates: [mu - w, mu + w]^2 in pre-squash space (paper: 2)
  gaussian_step: 0.04           # grid step (paper: 0.04, i.e. 101 x 101 = 10,201 candidates)
  latent_points_per_axis: 9     # BCQ candidates: points per latent axis (9^4 = 6,561)
  infeasible_action: retreat    # default (constant a_def) | least_unsafe (grid argmin d) | retreat (drive away from the closest obstacle) | escape (turn, then drive away from all close obstacles)
  accept_rate_samples: 16       # BEAR's grid: uniform grid draws per fast-path step for an unbiased accepted-candidate fraction (0: exact full-grid steps only)
  latent_accept_rate_samples: 4 # BCQ's latent grid: the same, fewer (each draw is decoded; the 20-episode mean's standard error stays below 0.002)
  draws_per_round: [16, 256]    # BEAR's grid: RANDOM fast-path draws per round before the exact fallback (a draw is one estimator row)
  latent_draws_per_round: [4, 256]  # BCQ's latent grid: the same, a smaller first round (a draw is a decoder, perturbation and estimator pass; 97% of feasible PointGoal1 states accept all 16 of 16)
  random_fallback: search       # RANDOM rows every draw rejected: search (mass order, inverse-CDF draw) | full_grid (exact safe set first); the same law
  concentrated_draws: 0.5       # RANDOM rows whose first-round draws were all rejected and hit at most this fraction of distinct candidates skip the 256 later draws (0: never); the same law
  compile: false                # torch.compile the estimator's candidate evaluation (seconds to compile on the first step; needs a C++ compiler)
  native: true                  # the native C kernels (built once with cc): BEAR's first round and evaluations, BCQ's candidate actions (within float32 rounding of PyTorch's forward); false: eager PyTorch

finetune:
  delta: 0.04             # the threshold fine-tuned for (the penalty depends on delta)
  steps: 2000             # gradient steps of BP fine-tuning (paper: 100k epochs)
  save_every: 500         # steps between hard-count recalibration + evaluation + checkpoint
  lr: 1.0e-4              # Adam learning rate of the estimator
  batch_size: 2048        # dataset transitions per step (must hold both c=0 and c=1)
  objective: filter_distortion  # filter_distortion (KL(pi || pi_off)) | reward_value (-Q_r)
  margin_temperature: 0.02      # log-sum-exp temperature replacing the max of eq. (2)
  acceptance_temperature: 0.01  # sigmoid temperature of the soft acceptance / counts, in margin units (lidar closeness; 1.0 flattened them: decisions.md)
  beta: 10.0              # weight of the posterior penalty (eq. 9)
  anchor_weight: 1000.0   # weight of mean (d - d_PT)^2 on the batch (lidar units^2): BP may not shift the margins past reject_above (0 = the paper's loss; decisions.md)
  num_candidate_samples: 64     # candidates per state, drawn by base mass (null = whole grid)
  objective_batch_size: 256     # states of the batch the objective J is computed on
  eval_episodes: 4        # episodes per checkpoint evaluation (best = highest reward)

evaluation:
  episodes: 20            # evaluation episodes
  num_envs: 10            # environments stepped together (at most the episodes asked for); 10: one filter call for 10 states (filtered evaluation 107 s vs 172-394 s with 2)
  parallel: false         # ParallelEnv (one worker process per env) instead of SerialEnv
  filtered: true          # also evaluate base+CPF(PT); false: the unfiltered base only (BCQL, BEARL)
  exploration: random     # random (sample the filtered policy, as the paper) | deterministic
  fast_filter: true       # exact fast path of the filter (same distribution as the full grid)
  seed: 1000              # evaluation seed (env layouts and sampling)

hydra:
  run:
    dir: outputs/${hydra:job.name}/${task}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}
  job:
    chdir: false
