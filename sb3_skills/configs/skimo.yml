# SkiMo (Shi et al., 2022) on the 40x40 maze, in rl-baselines3-zoo format: constructor kwargs of sb3_skills.SkiMo
# plus n_timesteps and policy. Every step count is in low-level env steps (docs/method.md).
# Sources (docs/hyperparameters.md): the SkiMo paper; SkiMo's code, config/algo/skimo.yaml + config/skimo_maze.yaml (clvrai/skimo).
# `skills` (the shipped SkiMo skill checkpoint) is passed by the algorithm registry, not set here.
# Five settings ("ours" below) differ from SkiMo's code, which fails on this maze: 3 seeds of each to 0.5M env
# steps (benchmarks/runs/skimo*, docs/deviations.md). `--algo skimo_authors` runs the code's values.

default: &default
  n_timesteps: !!float 1.5e6      # the paper's maze curve reaches 0.96 success at 1.5M env steps
  policy: SkiMoPolicy
  learning_rate: !!float 1e-3     # skimo.yaml joint_lr / model_lr / actor_lr
  buffer_size: 1000000            # skimo.yaml buffer_size (skill transitions)
  learning_starts: 50000          # skimo_maze.yaml warm_up_step: 50k env steps acting with the actor
  batch_size: 128                 # skimo_maze.yaml batch_size (sequences)
  sequence_length: 10             # skimo.yaml n_skill: N skill transitions per sequence
  tau: 0.01                       # skimo.yaml target_update_tau 0.99 (SkiMo keeps 0.99 of the target)
  target_update_interval: 2       # skimo.yaml target_update_freq
  gamma: 0.99                     # skimo.yaml rl_discount, per skill
  train_every: 500                # skimo.yaml train_every (env steps)
  gradient_steps: 10              # skimo.yaml train_iter
  catch_up: true                  # skimo_agent.py: the first round after warm-up makes 50k x 10 / 500 = 1,000 updates
  rho: 0.5                        # skimo.yaml scalars.rho
  consistency_coef: 2.0           # skimo.yaml scalars.consistency (TD-MPC: 2)
  reward_coef: 0.5                # skimo.yaml scalars.hl_reward (TD-MPC: 0.5)
  value_coef: 0.1                 # skimo.yaml scalars.hl_value (TD-MPC: 0.1)
  target_kl: 3.0                  # skimo_maze.yaml target_divergence
  kl_coef: auto                   # skimo.yaml alpha_init: tuned from 1.0
  kl_coef_lr: !!float 3e-4        # skimo.yaml alpha_lr
  max_grad_norm: 100.0            # skimo.yaml grad_clip
  use_planner: true               # skimo.yaml use_cem
  train_encoder: false            # ours: E stays as pretrained (skimo_agent.py fine-tunes E and D)
  planner_kwargs:
    n_samples: 512                # skimo.yaml num_sample_traj
    n_policy: 25                  # skimo.yaml num_policy_traj
    horizon: 10                   # skimo.yaml n_skill: planning horizon in skills once grown
    iterations: 6                 # skimo.yaml cem_iter
    n_elites: 64                  # skimo.yaml num_elites
    temperature: 0.5              # skimo.yaml cem_temperature
    momentum: 0.1                 # skimo.yaml cem_momentum
    max_std: 2.0                  # TD-MPC: std clamped to [floor, 2]
    min_std: 0.01                 # skimo_maze.yaml min_std: final std floor
    min_std_start: 0.05           # ours: the std floor's start (skimo.yaml max_std: 0.5)
    horizon_start: 1              # SkiMo: horizon grows 1 -> 10
    schedule_steps: 1000000       # skimo_maze.yaml horizon_step and std_step
    init_from_actor: true         # ours: samples start at the actor trajectories (skimo_agent.py: at std max_std)
    exploration_noise: false      # ours: the drawn elite as it is (skimo_agent.py adds N(0, std^2) in training)
    actor_prior_coef: 0.0         # skimo_agent.py: R and Q alone (skimo_log_pi adds sum gamma^t log pi)

sb3_skills/PointMaze40-v0:
  <<: *default
