# Small CPU configuration of DBD, for trying the method on 2 CPU cores (no GPU).
#
#   python -m sb3_dbd.zoo train --algo dbd --env sb3_dbd/cartpole-balance-video-train-v0 --conf-file dbd_cpu
#
# Same structure as zoo_configs/dbd.yml (one block per pixel env id). The pixel blocks are the setting chosen by the
# pixel world-model study (docs/results/pixel-world-model, 2026-12-24): small networks (widths 64, CNN depth 8),
# batches of 16 windows of 16 steps, random shifts of the training images, the 5-step self-prediction at weight 10
# and a head that predicts the discounted mean of the next 8 rewards, at action repeat 8 for 1e5 frames with Dreamer
# v1's 100 updates per 1,000 frames. The actor and critic keep DBD's defaults (Dreamer v1's), as the state blocks do.
# Not a replication of the paper's numbers: use zoo_configs/dbd.yml on a GPU for that. The Pendulum-v1 block and the
# state blocks at the end are for vector observations.

# Shared block (YAML anchor): every pixel env id below merges it with `<<: *dbd-dmc-cpu`.
sb3_dbd/cartpole-swingup-video-train-v0: &dbd-dmc-cpu
  env_kwargs:
    action_repeat: 8                   # also for rl_zoo3's evaluation, the held-out callback and enjoy (an
                                       # --env-kwargs on the command line replaces it: repeat action_repeat:8 there)
  n_timesteps: !!float 1.25e4          # 1e5 frames (100 episodes of 125 agent steps)
  policy: CnnPolicy
  buffer_size: 12500                   # every transition of the run
  learning_starts: 625                 # 5,000 frames of uniform random actions
  train_freq: 125                      # every 1,000 frames
  gradient_steps: 100                  # Dreamer v1's 100 updates per 1,000 frames
  batch_size: 16
  sequence_length: 16                  # 16 x 16 states per update (the study's batch shape; 64 x 8 and 32 x 16 did
                                       # not pay)
  kl_free_nats: 0.0                    # no free nats and DreamerV2's KL balancing: the prior trains whatever the KL
  kl_balance: 0.8
  image_shift: 4                       # random shifts, one per window (the study: probe 0.38 against 0.31)
  reconstruction_coef: 0.0             # no decoder
  bisim_coef: 0.5                      # the bisimulation term at DBD's defaults (DBC's weight)
  auxiliary_losses:
    self_prediction: {horizon: 5, coef: 10.0}   # weight 10: the lean of the pole (the study: probe 0.46 against 0.38)
    return_prediction: {horizon: 8}             # the study: 15-step reward error 0.69 against 0.78
  keep_freed_memory: true             # malloc reuses freed pages: faster updates, same values (docs/benchmarks.md)
  policy_kwargs: "dict(deter_size=64, stoch_size=16, rssm_hidden_size=64, hidden_size=64, cnn_depth=8, activation_fn=nn.ELU, use_continuation=False)"
  callback:
    - sb3_dbd.callbacks.HeldOutEvalCallback:
        eval_freq: 1250                # agent steps (1e4 frames)
        n_eval_episodes: 2
        representation_metrics: true
        max_metric_samples: 500

sb3_dbd/cartpole-swingup-video-test-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/cartpole-swingup-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/cartpole-balance-video-train-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/cartpole-balance-video-test-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/cartpole-balance-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/walker-walk-video-train-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/walker-walk-video-test-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/walker-walk-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/cheetah-run-video-train-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/cheetah-run-video-test-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/cheetah-run-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/finger-spin-video-train-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/finger-spin-video-test-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/finger-spin-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/reacher-easy-video-train-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/reacher-easy-video-test-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/reacher-easy-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/cup-catch-video-train-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/cup-catch-video-test-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/cup-catch-v0:
  <<: *dbd-dmc-cpu

# Vector observations: MlpPolicy on Pendulum-v1, 1e4 agent steps (17 to 31 minutes on the 2-core CPU, depending on
# load). These are the settings of `scripts/benchmark_learning.py pendulum` in docs/benchmarks.md ("Learning checks",
# 2026-12-15), where this DBD block reached -145 and -133 (two seeds) after 1e4 steps. Without a decoder the
# posterior carries few nats: with Dreamer v1's 3 free nats the prior got no gradient, and the bisimulation loss at
# weight 0.5 on the posterior sample kept the latents collapsed; the KL and bisimulation settings below are the
# measured remedies.
Pendulum-v1:
  n_timesteps: !!float 1e4
  policy: MlpPolicy
  buffer_size: 10000
  learning_starts: 1000
  train_freq: 200
  gradient_steps: 100
  batch_size: 32
  sequence_length: 32
  imagination_horizon: 15
  learning_rate: !!float 1e-3
  actor_learning_rate: !!float 3e-4
  critic_learning_rate: !!float 1e-3
  normalize_returns: true
  actor_entropy_coef: !!float 3e-3
  symlog_values: true
  tau: 0.02
  kl_free_nats: 0.0                    # Dreamer v1: 3.0, under which the decoder-free KL stays (no prior gradient)
  kl_balance: 0.8                      # DreamerV2's KL balancing: the prior learns toward the posterior
  bisim_coef: 0.05                     # 0.5 (DBC) held the return near -1000 at 1e4 steps
  bisim_latent: mean                   # the posterior mean: the sample's noise floor made the loss a collapse force
  bisim_reward_scale: 1.0              # as measured (the paper's scale; DBD's default is 100)
  bisim_pairing: same_action           # as measured (the paper's pairing; DBD's default is own_action)
  reconstruction_coef: 0.0             # no decoder
  policy_kwargs: "dict(deter_size=64, stoch_size=16, rssm_hidden_size=64, hidden_size=64)"

# States (docs/envs.md, "States"): DBD with MlpPolicy on the task's observation vector, at action repeat 8 for 1e5
# frames, with Dreamer v1's 100 updates per 1,000 frames (gradient_steps / (train_freq x action_repeat) = 0.1) and
# small networks (widths 64, stochastic state 16), batches of 16 sequences of 32 steps. Keys not set here are the
# algorithm's defaults. A state id has no held-out counterpart: evaluate with rl_zoo3's own EvalCallback on the same
# id, e.g. --eval-freq 1250 --eval-episodes 10 (every 1e4 frames). The three cartpole-swingup_sparse ids with
# distractor dimensions (37 inputs) use the same block.
sb3_dbd/cartpole-swingup-state-v0: &dbd-state-cpu
  env_kwargs:
    action_repeat: 8                   # also for rl_zoo3's evaluation and enjoy (an --env-kwargs replaces it)
  n_timesteps: !!float 1.25e4          # 1e5 frames (100 episodes of 125 agent steps)
  policy: MlpPolicy
  buffer_size: 12500                   # every transition of the run
  learning_starts: 625                 # 5,000 frames of uniform random actions
  train_freq: 125                      # every 1,000 frames
  gradient_steps: 100                  # 100 updates per 1,000 frames (Dreamer v1)
  batch_size: 16
  sequence_length: 32
  kl_free_nats: 0.0                    # no free nats and DreamerV2's KL balancing: the decoder-free prior trains
  kl_balance: 0.8
  reconstruction_coef: 0.0             # no decoder; the bisimulation term and 5-step self-prediction at DBD's defaults
  policy_kwargs: "dict(deter_size=64, stoch_size=16, rssm_hidden_size=64, hidden_size=64)"

sb3_dbd/cartpole-balance-state-v0:
  <<: *dbd-state-cpu

sb3_dbd/walker-walk-state-v0:
  <<: *dbd-state-cpu

sb3_dbd/cheetah-run-state-v0:
  <<: *dbd-state-cpu

sb3_dbd/finger-spin-state-v0:
  <<: *dbd-state-cpu

sb3_dbd/reacher-easy-state-v0:
  <<: *dbd-state-cpu

sb3_dbd/cup-catch-state-v0:
  <<: *dbd-state-cpu

sb3_dbd/cartpole-swingup_sparse-state-v0:
  <<: *dbd-state-cpu

sb3_dbd/pendulum-swingup-state-v0:
  <<: *dbd-state-cpu

sb3_dbd/cartpole-swingup_sparse-state-noise32-v0:
  <<: *dbd-state-cpu

sb3_dbd/cartpole-swingup_sparse-state-randomwalk32-v0:
  <<: *dbd-state-cpu

sb3_dbd/cartpole-swingup_sparse-state-sine32-v0:
  <<: *dbd-state-cpu
