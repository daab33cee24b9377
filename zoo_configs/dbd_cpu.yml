# Small CPU configuration of DBD, for trying the method on 2 CPU cores (no GPU).
#
#   python -m sb3_dbd.zoo train --algo dbd --env sb3_dbd/cartpole-balance-video-train-v0 --conf-file zoo_configs/dbd_cpu.yml
#
# Same structure as zoo_configs/dbd.yml (one block per pixel env id), with small networks, batches of 16 sequences
# of 16 steps, Dreamer v1's 100 updates per 1,000 frames (not the main job's cartpole-balance blocks: see there), and
# 25k agent steps (50k frames, 50 episodes). Unlike the GPU configs the actor has an entropy bonus and normalised returns, the critic predicts symlog values and bootstraps from a slow
# target critic, and the actor/critic learning rates are faster: with Dreamer v1's actor the policy collapsed onto one
# saturated action within a few thousand updates (docs/benchmarks.md, "Learning checks"). The shared block does not
# learn cartpole at this budget (docs/results/cartpole-balance-cpu); the cartpole-balance blocks below beat a random
# policy on average after 25k steps, about an hour alone on 2 cores (368 against 252 over eight seeds; four clearly,
# three slightly, one not). Not a replication of the paper's numbers: use
# zoo_configs/dbd.yml on a GPU for that. The Pendulum-v1 block and the state blocks at the end are for vector
# observations.

# Shared block (YAML anchor): every env id below merges it with `<<: *dbd-dmc-cpu`.
sb3_dbd/cartpole-swingup-video-train-v0: &dbd-dmc-cpu
  n_timesteps: !!float 2.5e4           # 5e4 frames (50 episodes of 500 agent steps)
  policy: CnnPolicy
  buffer_size: 25000                   # every transition of the run
  learning_starts: 1000                # 2000 frames of uniform random actions (2 episodes)
  train_freq: 100                      # every 200 frames (action repeat 2)
  gradient_steps: 20                   # Dreamer v1's 100 updates per 1,000 frames (docs/algorithm.md)
  batch_size: 16
  sequence_length: 16                  # 16 x 16 states per update: 0.16 s on one CPU core (16 x 32: 0.42 s)
  imagination_horizon: 15
  gamma: 0.99
  td_lambda: 0.95
  learning_rate: !!float 6e-4
  actor_learning_rate: !!float 2e-4    # Dreamer v1: 8e-5, too slow for 2.5e4 steps
  critic_learning_rate: !!float 5e-4   # Dreamer v1: 8e-5
  normalize_returns: true              # actor objective / max(1, return range), as DreamerV3
  actor_entropy_coef: !!float 3e-3     # keeps the actor off a saturated constant action (docs/benchmarks.md)
  symlog_values: true                  # critic regresses symlog(returns) (DreamerV3)
  tau: 0.02                            # slow target critic bootstraps the returns (needed with symlog_values)
  kl_free_nats: 0.0                    # no free nats: under Dreamer v1's 3.0 a decoder-free KL sits, and the prior
  kl_balance: 0.8                      # does not train (docs/algorithm.md); DreamerV2's KL balancing
  kl_coef: 1.0
  reward_coef: 1.0
  bisim_coef: 0.5                      # weight of the bisimulation loss (DBC: 0.5)
  reconstruction_coef: 0.0             # no decoder
  bisim_latent: mean                   # DBD's default form (docs/algorithm.md): the metric on the posterior mean,
  bisim_reward_scale: 100.0            # DBC's released |dr| + gamma*W2 (reward scale 1/(1 - gamma)),
  bisim_pairing: own_action            # each state with its own stored action (DBC's code)
  exploration_noise: 0.3
  max_grad_norm: 100.0
  keep_freed_memory: true             # malloc reuses freed pages: 1.2x faster updates, same values (docs/benchmarks.md)
  policy_kwargs: "dict(deter_size=64, stoch_size=16, rssm_hidden_size=64, hidden_size=64, cnn_depth=8, activation_fn=nn.ELU, use_continuation=False)"
  callback:
    - sb3_dbd.callbacks.HeldOutEvalCallback:
        eval_freq: 2500                # agent steps
        n_eval_episodes: 2
        representation_metrics: true
        max_metric_samples: 500

sb3_dbd/cartpole-swingup-video-test-v0:
  <<: *dbd-dmc-cpu

sb3_dbd/cartpole-swingup-v0:
  <<: *dbd-dmc-cpu

# cartpole-balance: the best pixel setting measured on the 2-core CPU (docs/benchmarks.md, "Learning checks",
# 2026-12-16), at action repeat 8 (125 agent steps per episode, 2e5 frames in all; `env_kwargs` below: an
# `--env-kwargs` on the command line replaces them, so repeat `action_repeat:8` there):
#
#   python -m sb3_dbd.zoo train --algo dbd --env sb3_dbd/cartpole-balance-video-train-v0 \
#       --conf-file zoo_configs/dbd_cpu.yml --progress
#
# Three stacked frames (the pole's velocity), the KL and bisimulation settings of the Pendulum block with the reward
# difference scaled by 50, a 5-step self-prediction of the encoder's embeddings, and 128-unit networks.
sb3_dbd/cartpole-balance-video-train-v0: &dbd-cartpole-balance-cpu
  <<: *dbd-dmc-cpu
  env_kwargs:
    action_repeat: 8                   # also for rl_zoo3's evaluation, the held-out callback and enjoy
  frame_stack: 3
  n_timesteps: !!float 2.5e4           # 2e5 frames
  train_freq: 100                      # every 800 frames
  gradient_steps: 25                   # 31.25 updates per 1,000 frames (Dreamer v1: 100), to keep the main job near
                                       # an hour on 2 CPU cores; Dreamer's ratio (train_freq 125, gradient_steps 100)
                                       # is 3.2x the updates, about three hours
  kl_free_nats: 0.0                    # no free nats: the decoder-free posterior carries few nats
  kl_balance: 0.8
  bisim_coef: !!float 2e-5             # 0.05 / 50^2, with the reward term scaled by 50
  bisim_reward_scale: 50.0
  bisim_latent: mean
  bisim_pairing: same_action           # as measured (the paper's pairing)
  auxiliary_losses:                    # predict the encoder's embeddings 1..5 steps ahead from the prior
    self_prediction: {horizon: 5}
  channels_last: true                  # 1.2-1.4x faster steps on the CPU at this size (docs/benchmarks.md)
  policy_kwargs: "dict(deter_size=128, stoch_size=24, rssm_hidden_size=128, hidden_size=128, cnn_depth=16, activation_fn=nn.ELU, use_continuation=False)"

sb3_dbd/cartpole-balance-video-test-v0:
  <<: *dbd-cartpole-balance-cpu

sb3_dbd/cartpole-balance-v0:
  <<: *dbd-cartpole-balance-cpu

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
