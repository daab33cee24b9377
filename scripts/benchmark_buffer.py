"""Replay memory per stored step: ``SequenceReplayBuffer`` against SB3's ``ReplayBuffer``, side by side.

Both buffers receive the same transitions of 64×64×3 uint8 observations (500-step episodes, as the DMC tasks at
action repeat 2) and report the bytes of their arrays divided by the number of transitions they hold, against the
bytes of one observation (12,288). The target for ``SequenceReplayBuffer`` is at most 1.05 observations per step.
Sampling time of a Dreamer-v1 batch (50 × 50) is printed as well.

Usage::

    python scripts/benchmark_buffer.py [--steps 5000]
"""

import argparse
import time

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_dbd.buffers import SequenceReplayBuffer

OBS_SPACE = spaces.Box(0, 255, (3, 64, 64), np.uint8)
ACTION_SPACE = spaces.Box(-1, 1, (1,), np.float32)
EPISODE_LENGTH = 500


def fill(buffer: ReplayBuffer, steps: int) -> None:
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (1, *OBS_SPACE.shape), dtype=np.uint8)
    for step in range(steps):
        next_obs = rng.integers(0, 256, (1, *OBS_SPACE.shape), dtype=np.uint8)
        done = np.array([step % EPISODE_LENGTH == EPISODE_LENGTH - 1])
        infos = [{"TimeLimit.truncated": bool(done[0])}]
        buffer.add(obs, next_obs, rng.uniform(-1, 1, (1, 1)), rng.normal(size=1), done, infos)
        obs = next_obs


def sb3_bytes(buffer: ReplayBuffer) -> int:
    arrays = [buffer.observations, buffer.actions, buffer.rewards, buffer.dones, buffer.timeouts]
    if buffer.next_observations is not None:
        arrays.append(buffer.next_observations)
    return sum(array.nbytes for array in arrays)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=5000, help="transitions added (and buffer capacity)")
    args = parser.parse_args()
    obs_bytes = int(np.prod(OBS_SPACE.shape))

    ours = SequenceReplayBuffer(args.steps + args.steps // EPISODE_LENGTH + 1, OBS_SPACE, ACTION_SPACE, "cpu", 1)
    fill(ours, args.steps)
    ours_per_step = ours.nbytes / args.steps
    start = time.perf_counter()
    for _ in range(20):
        ours.sample(50)
    sample_ms = (time.perf_counter() - start) / 20 * 1000

    sb3 = ReplayBuffer(args.steps, OBS_SPACE, ACTION_SPACE, "cpu", 1)
    fill(sb3, args.steps)
    sb3_per_step = sb3_bytes(sb3) / args.steps

    print(f"{args.steps} transitions of 64x64x3 uint8 observations; one observation = {obs_bytes} B")
    ours_ratio, sb3_ratio = ours_per_step / obs_bytes, sb3_per_step / obs_bytes
    print(f"SequenceReplayBuffer: {ours_per_step:,.0f} B/step = {ours_ratio:.4f} observations/step (target <= 1.05)")
    print(f"SB3 ReplayBuffer:     {sb3_per_step:,.0f} B/step = {sb3_ratio:.4f} observations/step (baseline)")
    print(f"ratio SB3 / ours: {sb3_per_step / ours_per_step:.2f}x")
    print(f"sampling a 50 x 50 sequence batch: {sample_ms:.1f} ms")


if __name__ == "__main__":
    main()
