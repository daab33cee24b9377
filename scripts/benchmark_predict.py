"""Milliseconds per ``DBD.predict`` call when acting in one env, the call made at every step of collection and evaluation.

Compares, in one run, with the two taking turns in ``--rounds`` rounds (median reported):

- the baseline: SB3's convention of switching the policy to eval mode on every call (``set_training_mode(False)``,
  which walks every submodule), then the same recurrent step;
- ``DBDPolicy.predict``, which switches only when the policy is in training mode (after ``train()``).

Both return the same actions and latent; the script checks that. Default size: the cartpole-balance block of
``zoo_configs/dbd_cpu.yml`` (3 stacked 64×64 RGB frames, CNN depth 16, 128-unit RSSM and heads, ``channels_last``).

Usage::

    python scripts/benchmark_predict.py
    python scripts/benchmark_predict.py --threads 1 --width 64
"""

import argparse

import numpy as np
import torch as th
from stable_baselines3.common.envs import FakeImageEnv

from benchmark_timing import add_timing_arguments, compare_ms
from sb3_dbd import DBD


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--channels", type=int, default=9, help="image channels (3 per stacked RGB frame)")
    parser.add_argument("--width", type=int, default=128, help="deter_size, rssm_hidden_size and hidden_size")
    add_timing_arguments(parser, repeats=200, rounds=5)
    args = parser.parse_args()

    th.set_num_threads(args.threads)
    env = FakeImageEnv(screen_height=64, screen_width=64, n_channels=args.channels, discrete=False)
    policy_kwargs = dict(
        deter_size=args.width, stoch_size=24, rssm_hidden_size=args.width, hidden_size=args.width, cnn_depth=16
    )
    model = DBD("CnnPolicy", env, channels_last=True, buffer_size=100, policy_kwargs=policy_kwargs, seed=0)
    policy = model.policy
    observation = np.random.default_rng(0).integers(0, 256, (1, *model.observation_space.shape), dtype=np.uint8)
    state = policy.initial_state(1)
    episode_start = np.zeros(1, dtype=bool)

    def baseline() -> tuple:
        policy.set_training_mode(False)
        return policy.predict(observation, state, episode_start, deterministic=True)

    def ours() -> tuple:
        return policy.predict(observation, state, episode_start, deterministic=True)

    (base_action, base_state), (our_action, our_state) = baseline(), ours()
    if not (np.array_equal(base_action, our_action) and all(map(np.array_equal, base_state, our_state))):
        raise RuntimeError("DBDPolicy.predict changed the actions or the latent of the baseline")
    base, fast = compare_ms(baseline, ours, args.repeats, args.rounds)
    print(f"CPU, {th.get_num_threads()} threads; torch {th.__version__}; observation {observation.shape}, width {args.width}")
    print(f"{'baseline ms':>12} {'DBDPolicy.predict ms':>21} {'speed-up':>9}")
    print(f"{base:>12.2f} {fast:>21.2f} {base / fast:>8.2f}x", flush=True)


if __name__ == "__main__":
    main()
