"""Bytes written and peak memory of ``save_replay_buffer`` for a partly filled pixel buffer, against pickling it whole.

A ``SequenceReplayBuffer`` of ``--capacity`` entries (default 100,000) of 64×64×3 uint8 observations receives
``N`` transitions (500-step episodes, as the DMC tasks at action repeat 2) and is saved once. Each case runs in its
own process, so that its peak resident memory (``ru_maxrss``) is its own:

- ``streamed``: ``DBD.save_replay_buffer`` (the stored rows only, pickled straight into the file);
- ``pickle-all`` (baseline): the buffer's full-capacity arrays pickled to bytes in memory, then written, which is what
  ``save_replay_buffer`` did before the stored rows were cut out (``pickle.dumps`` of the object, then an atomic write).

Printed per case: bytes written, resident memory before the save, peak resident memory, and the save's wall time.

Usage::

    python scripts/benchmark_buffer_save.py [--entries 1000 50000] [--capacity 100000] [--modes streamed pickle-all]
"""

import argparse
import json
import os
import pickle
import resource
import subprocess
import sys
import tempfile
import time

import gymnasium as gym
import numpy as np
from gymnasium import spaces

OBS_SPACE = spaces.Box(0, 255, (3, 64, 64), np.uint8)
ACTION_SPACE = spaces.Box(-1, 1, (1,), np.float32)
EPISODE_LENGTH = 500
MODES = ("streamed", "pickle-all")


class ImageEnv(gym.Env):
    """An env with the benchmark's spaces: the model only reads them, nothing is stepped."""

    observation_space, action_space = OBS_SPACE, ACTION_SPACE

    def reset(self, *, seed=None, options=None):
        return OBS_SPACE.sample(), {}

    def step(self, action):
        return OBS_SPACE.sample(), 0.0, False, False, {}


def current_rss() -> int:
    """Resident memory of this process in bytes (Linux)."""
    with open("/proc/self/statm") as file:
        return int(file.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def peak_rss() -> int:
    """Peak resident memory of this process so far, in bytes (``ru_maxrss`` is in KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def run_case(mode: str, entries: int, capacity: int, path: str) -> dict[str, float]:
    """Fill a buffer with ``entries`` transitions and save it to ``path`` by ``mode``; runs in the child process."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_dbd import DBD
    from sb3_dbd.persistence import atomic_write

    env = DummyVecEnv([ImageEnv])
    model = DBD("CnnPolicy", env, buffer_size=capacity, sequence_length=50, _init_setup_model=False)
    model._make_replay_buffer()
    buffer = model.replay_buffer
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (64, 1, *OBS_SPACE.shape), dtype=np.uint8)  # a pool, cycled (no RNG per step)
    for step in range(entries):
        done = np.array([step % EPISODE_LENGTH == EPISODE_LENGTH - 1])
        buffer.add(frames[step % 64], frames[(step + 1) % 64], np.zeros((1, 1)), np.ones(1), done, [{}])
    before = current_rss()
    start = time.perf_counter()
    if mode == "streamed":
        model.save_replay_buffer(path)
    else:
        payload = pickle.dumps(dict(buffer.__dict__), protocol=pickle.HIGHEST_PROTOCOL)
        with atomic_write(path) as file:
            file.write(payload)
        del payload
    seconds = time.perf_counter() - start
    return {
        "mode": mode,
        "entries": buffer.size(),
        "bytes_written": os.path.getsize(path),
        "rss_before": before,
        "peak_rss": peak_rss(),
        "seconds": seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--entries", type=int, nargs="+", default=[1000, 50_000], help="transitions stored")
    parser.add_argument("--capacity", type=int, default=100_000, help="buffer_size of the buffer")
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES), help="save paths to measure")
    parser.add_argument("--child", nargs=2, metavar=("MODE", "ENTRIES"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        with tempfile.TemporaryDirectory() as folder:
            result = run_case(args.child[0], int(args.child[1]), args.capacity, os.path.join(folder, "buffer.pkl"))
        print(json.dumps(result))
        return

    print(f"SequenceReplayBuffer of capacity {args.capacity:,}, 64x64x3 uint8 observations; one process per case")
    print("| entries stored | save | bytes written | RSS before save | peak RSS | save time |")
    print("| ---: | --- | ---: | ---: | ---: | ---: |")
    for entries in args.entries:
        for mode in args.modes:
            command = [sys.executable, __file__, "--capacity", str(args.capacity), "--child", mode, str(entries)]
            output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
            r = json.loads(output.strip().splitlines()[-1])
            print(
                f"| {r['entries']:,} | {r['mode']} | {r['bytes_written'] / 1e6:,.1f} MB | {r['rss_before'] / 1e6:,.0f} MB "
                f"| {r['peak_rss'] / 1e6:,.0f} MB | {r['seconds']:.2f} s |"
            )


if __name__ == "__main__":
    main()
