# Small CPU configuration of the hybrid (Dreamer + bisimulation; see zoo_configs/dbd_cpu.yml for the rationale).
#
#   python -m sb3_dbd.zoo train --algo hybrid --env sb3_dbd/cartpole-balance-video-train-v0 --conf-file hybrid_cpu
#
# The pixel blocks are DBD's (docs/results/pixel-world-model) with the observation decoder added.

# Shared block (YAML anchor): every pixel env id below merges it with `<<: *hybrid-dmc-cpu`.
sb3_dbd/cartpole-swingup-video-train-v0: &hybrid-dmc-cpu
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
  reconstruction_coef: 1.0
  bisim_coef: 0.5                      # DBD's term at its defaults
  auxiliary_losses:
    self_prediction: {horizon: 5, coef: 10.0}
    return_prediction: {horizon: 8}
  keep_freed_memory: true             # malloc reuses freed pages: faster updates, same values (docs/benchmarks.md)
  policy_kwargs: "dict(deter_size=64, stoch_size=16, rssm_hidden_size=64, hidden_size=64, cnn_depth=8, activation_fn=nn.ELU, use_continuation=False)"
  callback:
    - sb3_dbd.callbacks.HeldOutEvalCallback:
        eval_freq: 1250                # agent steps (1e4 frames)
        n_eval_episodes: 2
        representation_metrics: true
        max_metric_samples: 500

sb3_dbd/cartpole-swingup-video-test-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/cartpole-swingup-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/cartpole-balance-video-train-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/cartpole-balance-video-test-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/cartpole-balance-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/walker-walk-video-train-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/walker-walk-video-test-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/walker-walk-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/cheetah-run-video-train-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/cheetah-run-video-test-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/cheetah-run-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/finger-spin-video-train-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/finger-spin-video-test-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/finger-spin-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/reacher-easy-video-train-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/reacher-easy-video-test-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/reacher-easy-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/cup-catch-video-train-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/cup-catch-video-test-v0:
  <<: *hybrid-dmc-cpu

sb3_dbd/cup-catch-v0:
  <<: *hybrid-dmc-cpu

# States (docs/envs.md, "States"): the hybrid (Dreamer + bisimulation) with MlpPolicy on the task's observation
# vector, at action repeat 8 for 1e5 frames, with Dreamer v1's 100 updates per 1,000 frames (gradient_steps /
# (train_freq x action_repeat) = 0.1) and small networks (widths 64, stochastic state 16), batches of 16 sequences
# of 32 steps. Keys not set here are the algorithm's defaults. A state id has no held-out counterpart: evaluate with
# rl_zoo3's own EvalCallback on the same id, e.g. --eval-freq 1250 --eval-episodes 10 (every 1e4 frames). The three
# cartpole-swingup_sparse ids with distractor dimensions (37 inputs) use the same block.
sb3_dbd/cartpole-swingup-state-v0: &hybrid-state-cpu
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
  kl_free_nats: 0.0                    # as DBD: no free nats and DreamerV2's KL balancing, so the prior trains
  kl_balance: 0.8
  reconstruction_coef: 1.0             # vector reconstruction (Gaussian NLL, unit variance)
  bisim_coef: 0.5                      # the bisimulation term at DBD's defaults
  policy_kwargs: "dict(deter_size=64, stoch_size=16, rssm_hidden_size=64, hidden_size=64)"

sb3_dbd/cartpole-balance-state-v0:
  <<: *hybrid-state-cpu

sb3_dbd/walker-walk-state-v0:
  <<: *hybrid-state-cpu

sb3_dbd/cheetah-run-state-v0:
  <<: *hybrid-state-cpu

sb3_dbd/finger-spin-state-v0:
  <<: *hybrid-state-cpu

sb3_dbd/reacher-easy-state-v0:
  <<: *hybrid-state-cpu

sb3_dbd/cup-catch-state-v0:
  <<: *hybrid-state-cpu

sb3_dbd/cartpole-swingup_sparse-state-v0:
  <<: *hybrid-state-cpu

sb3_dbd/pendulum-swingup-state-v0:
  <<: *hybrid-state-cpu

sb3_dbd/cartpole-swingup_sparse-state-noise32-v0:
  <<: *hybrid-state-cpu

sb3_dbd/cartpole-swingup_sparse-state-randomwalk32-v0:
  <<: *hybrid-state-cpu

sb3_dbd/cartpole-swingup_sparse-state-sine32-v0:
  <<: *hybrid-state-cpu
