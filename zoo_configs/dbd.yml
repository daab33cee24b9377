# DBD (Deep Bisimulation Dreaming) hyperparameters for rl_zoo3, one block per registered pixel env id.
#
#   python -m sb3_dbd.zoo train --algo dbd --env sb3_dbd/cartpole-swingup-video-train-v0 --conf-file zoo_configs/dbd.yml
#
# Dreamer-v1 defaults (danijar/dreamer define_config) in agent steps: the sb3_dbd/... envs repeat each action
# twice, so 1 agent step = 2 frames. Only the bisimulation term differs from zoo_configs/dreamer.yml: DBD has no
# observation decoder (reconstruction_coef 0) and weights the bisimulation loss with bisim_coef (DBC's 0.5).
# None of these values were tuned on the distracted tasks.

# Shared block (YAML anchor): every env id below merges it with `<<: *dbd-dmc`.
sb3_dbd/cartpole-swingup-video-train-v0: &dbd-dmc
  n_timesteps: !!float 5e5             # 1e6 frames
  policy: CnnPolicy                    # 64x64x3 uint8 pixels (transposed to channel-first by rl_zoo3)
  buffer_size: 500000                  # every transition of the run (entries = agent steps)
  learning_starts: 2500                # prefill: 5000 frames of uniform random actions
  train_freq: 500                      # train_every: 1000 frames
  gradient_steps: 100                  # train_steps: 100 updates per train_every
  batch_size: 50                       # sequences per update
  sequence_length: 50                  # batch_length
  imagination_horizon: 15
  gamma: 0.99
  td_lambda: 0.95
  learning_rate: !!float 6e-4          # world model (model_lr)
  actor_learning_rate: !!float 8e-5
  critic_learning_rate: !!float 8e-5   # value_lr
  kl_free_nats: 0.0                    # no free nats: under Dreamer v1's 3.0 a decoder-free KL sits, and the prior
  kl_balance: 0.8                      # does not train (docs/algorithm.md); DreamerV2's KL balancing
  kl_coef: 1.0
  reward_coef: 1.0
  bisim_coef: 0.5                      # weight of the bisimulation loss (DBC: 0.5)
  reconstruction_coef: 0.0             # no decoder
  bisim_latent: mean                   # DBD's default form (docs/algorithm.md): the metric on the posterior mean,
  bisim_reward_scale: 100.0            # DBC's released |dr| + gamma*W2 (reward scale 1/(1 - gamma)),
  bisim_pairing: own_action            # each state with its own stored action (DBC's code)
  exploration_noise: 0.3               # additive Gaussian, no decay
  max_grad_norm: 100.0                 # grad_clip, per optimizer
  # Dreamer v1 sizes (stoch 30, deter 200, RSSM hidden 200, MLP width 400, CNN depth 32); DMC episodes never
  # terminate (pcont: False), so no continuation head.
  policy_kwargs: "dict(deter_size=200, stoch_size=30, rssm_hidden_size=200, hidden_size=400, cnn_depth=32, activation_fn=nn.ELU, use_continuation=False)"
  # Held-out distractors (the -video-test- counterpart of the training id), logged as eval/heldout/*.
  # rl_zoo3's own EvalCallback (training distractors) is set on the command line: --eval-freq 10000 --eval-episodes 10.
  callback:
    - sb3_dbd.callbacks.HeldOutEvalCallback:
        eval_freq: 10000               # agent steps (2e4 frames)
        n_eval_episodes: 10
        representation_metrics: true   # rank_correlation, order_distance, linear_probe_r2 vs info["state"]
        max_metric_samples: 1000

sb3_dbd/cartpole-swingup-video-test-v0:
  <<: *dbd-dmc

sb3_dbd/cartpole-swingup-v0:
  <<: *dbd-dmc

sb3_dbd/cartpole-balance-video-train-v0:
  <<: *dbd-dmc

sb3_dbd/cartpole-balance-video-test-v0:
  <<: *dbd-dmc

sb3_dbd/cartpole-balance-v0:
  <<: *dbd-dmc

sb3_dbd/walker-walk-video-train-v0:
  <<: *dbd-dmc

sb3_dbd/walker-walk-video-test-v0:
  <<: *dbd-dmc

sb3_dbd/walker-walk-v0:
  <<: *dbd-dmc

sb3_dbd/cheetah-run-video-train-v0:
  <<: *dbd-dmc

sb3_dbd/cheetah-run-video-test-v0:
  <<: *dbd-dmc

sb3_dbd/cheetah-run-v0:
  <<: *dbd-dmc

sb3_dbd/finger-spin-video-train-v0:
  <<: *dbd-dmc

sb3_dbd/finger-spin-video-test-v0:
  <<: *dbd-dmc

sb3_dbd/finger-spin-v0:
  <<: *dbd-dmc

sb3_dbd/reacher-easy-video-train-v0:
  <<: *dbd-dmc

sb3_dbd/reacher-easy-video-test-v0:
  <<: *dbd-dmc

sb3_dbd/reacher-easy-v0:
  <<: *dbd-dmc

sb3_dbd/cup-catch-video-train-v0:
  <<: *dbd-dmc

sb3_dbd/cup-catch-video-test-v0:
  <<: *dbd-dmc

sb3_dbd/cup-catch-v0:
  <<: *dbd-dmc

# States (docs/envs.md, "States"): DBD with MlpPolicy on the task's observation vector, at action repeat 2 for 1e6
# frames, with Dreamer v1's 100 updates per 1,000 frames (gradient_steps / (train_freq x action_repeat) = 0.1) and
# Dreamer v1's sizes and batches (50 sequences of 50 steps). Keys not set here are the algorithm's defaults. A state
# id has no held-out counterpart: evaluate with rl_zoo3's own EvalCallback on the same id, e.g. --eval-freq 5000
# --eval-episodes 10 (every 1e4 frames). The three cartpole-swingup_sparse ids with distractor dimensions (37
# inputs) use the same block.
sb3_dbd/cartpole-swingup-state-v0: &dbd-state
  env_kwargs:
    action_repeat: 2                   # also for rl_zoo3's evaluation and enjoy (an --env-kwargs replaces it)
  n_timesteps: !!float 5e5             # 1e6 frames
  policy: MlpPolicy
  buffer_size: 500000                  # every transition of the run
  learning_starts: 2500                # 5,000 frames of uniform random actions
  train_freq: 500                      # every 1,000 frames
  gradient_steps: 100                  # 100 updates per 1,000 frames (Dreamer v1)
  batch_size: 50
  sequence_length: 50
  kl_free_nats: 0.0                    # no free nats and DreamerV2's KL balancing: the decoder-free prior trains
  kl_balance: 0.8
  reconstruction_coef: 0.0             # no decoder; the bisimulation term and 5-step self-prediction at DBD's defaults
  policy_kwargs: "dict(deter_size=200, stoch_size=30, rssm_hidden_size=200, hidden_size=400)"

sb3_dbd/cartpole-balance-state-v0:
  <<: *dbd-state

sb3_dbd/walker-walk-state-v0:
  <<: *dbd-state

sb3_dbd/cheetah-run-state-v0:
  <<: *dbd-state

sb3_dbd/finger-spin-state-v0:
  <<: *dbd-state

sb3_dbd/reacher-easy-state-v0:
  <<: *dbd-state

sb3_dbd/cup-catch-state-v0:
  <<: *dbd-state

sb3_dbd/cartpole-swingup_sparse-state-v0:
  <<: *dbd-state

sb3_dbd/pendulum-swingup-state-v0:
  <<: *dbd-state

sb3_dbd/cartpole-swingup_sparse-state-noise32-v0:
  <<: *dbd-state

sb3_dbd/cartpole-swingup_sparse-state-randomwalk32-v0:
  <<: *dbd-state

sb3_dbd/cartpole-swingup_sparse-state-sine32-v0:
  <<: *dbd-state
