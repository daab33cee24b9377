import os

os.environ.setdefault("MUJOCO_GL", "egl")

#: Tiny networks so every test runs in seconds on a CPU.
TINY_POLICY_KWARGS = dict(deter_size=16, stoch_size=4, rssm_hidden_size=16, hidden_size=16, cnn_depth=4)
#: Tiny training schedule matching TINY_POLICY_KWARGS.
TINY_ALGO_KWARGS = dict(
    batch_size=4,
    sequence_length=8,
    learning_starts=100,
    train_freq=50,
    gradient_steps=2,
    buffer_size=2000,
    imagination_horizon=5,
    policy_kwargs=TINY_POLICY_KWARGS,
)
