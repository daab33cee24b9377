"""Milliseconds to turn a batch of uint8 image sequences into the float batch the encoder takes.

Compares, in one run and on one device, with the two taking turns in ``--rounds`` rounds (median reported):

- the baseline: SB3's ``preprocess_obs`` (a float copy, then a division into a new tensor), followed by the copy into
  the encoder's memory layout that ``WorldModel.embed`` makes;
- ``DBDPolicy.preprocess``, which scales the float copy in place and, under ``channels_last``, lays out the uint8
  images channels-last before they become floats (``WorldModel.embed`` then copies nothing).

Both produce the same values; the script checks that. Default shape: the pixel cartpole runs of docs/benchmarks.md
(16 sequences of 16 steps, 3 stacked 64×64 RGB frames).

Usage::

    python scripts/benchmark_preprocess.py
    python scripts/benchmark_preprocess.py --batch-size 50 --sequence-length 50 --channels 3 --threads 1
"""

import argparse

import torch as th
from stable_baselines3.common.envs import FakeImageEnv
from stable_baselines3.common.preprocessing import preprocess_obs

from benchmark_timing import add_timing_arguments, compare_ms
from sb3_dbd import DBD


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--sequence-length", type=int, default=16)
    parser.add_argument("--channels", type=int, default=9, help="image channels (3 per stacked RGB frame)")
    add_timing_arguments(parser, repeats=5, rounds=3)
    args = parser.parse_args()

    th.set_num_threads(args.threads)
    env = FakeImageEnv(screen_height=64, screen_width=64, n_channels=args.channels, discrete=False)
    shape = (args.batch_size, args.sequence_length, args.channels, 64, 64)
    images = th.randint(0, 256, shape, dtype=th.uint8)
    print(f"CPU, {th.get_num_threads()} threads; torch {th.__version__}; uint8 images of shape {shape}")
    print(f"{'layout':<15} {'baseline ms':>12} {'DBDPolicy.preprocess ms':>24} {'speed-up':>9}")
    for channels_last in (False, True):
        policy = DBD("CnnPolicy", env, channels_last=channels_last, buffer_size=100).policy
        layout = policy.world_model.image_memory_format

        def baseline(policy=policy, layout=layout) -> th.Tensor:
            floats = preprocess_obs(images, policy.observation_space, normalize_images=True)
            return floats.flatten(0, 1).contiguous(memory_format=layout)

        def ours(policy=policy, layout=layout) -> th.Tensor:
            return policy.preprocess(images).flatten(0, 1).contiguous(memory_format=layout)

        if not th.equal(baseline(), ours()):
            raise RuntimeError("DBDPolicy.preprocess changed the values of SB3's preprocess_obs")
        base, fast = compare_ms(baseline, ours, args.repeats, args.rounds)
        name = "channels_last" if channels_last else "contiguous"
        print(f"{name:<15} {base:>12.3f} {fast:>24.3f} {base / fast:>8.2f}x", flush=True)  # small batches take microseconds


if __name__ == "__main__":
    main()
