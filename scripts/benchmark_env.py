"""Agent steps per second of the distracted pixel environment against a straightforward dm_control pipeline.

The baseline steps the same dm_control task with the same seed and actions, calls
``physics.render(size, size, camera_id=0)`` (colour, then ``segmentation=True`` for the mask) after each repeated
environment step, as a pixel wrapper placed under an action-repeat wrapper does, and composites the same
background frames with the same mask. A second baseline renders only once per agent step. The script checks that
the ground-truth states of both pipelines are identical.

Usage::

    python scripts/benchmark_env.py --steps 2000 --baseline-steps 500
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
from dm_control import suite

from sb3_dbd.envs import BuiltinVideoSource, make_dmc_env
from sb3_dbd.envs.compositing import VideoBackground, composite
from sb3_dbd.envs.dmc import resolve_domain
from sb3_dbd.envs.rendering import AgentMask


def run_ours(args: argparse.Namespace, actions: np.ndarray) -> tuple[float, np.ndarray]:
    """:return: agent steps per second, and the states of the first ``len(actions)`` steps"""
    env = make_dmc_env(args.domain, args.task, distractor="video", size=args.size, action_repeat=args.action_repeat)
    env.reset(seed=args.seed)
    env.step(actions[0])  # warm-up: GL context and first video
    env.reset(seed=args.seed)
    states = []
    start = time.perf_counter()
    for step in range(args.steps):
        _, _, terminated, truncated, info = env.step(actions[step % len(actions)])
        if step < args.baseline_steps:
            states.append(info["state"])
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return args.steps / elapsed, np.array(states)


def run_baseline(args: argparse.Namespace, actions: np.ndarray, render_every_repeat: bool) -> tuple[float, np.ndarray]:
    """:return: agent steps per second, and the states of every step"""
    domain = resolve_domain(args.domain)
    env = suite.load(domain, args.task, task_kwargs={"random": args.seed})
    physics = env.physics
    mask_of = AgentMask(physics.model.ptr, domain)
    background = VideoBackground(BuiltinVideoSource("train", size=args.size))
    background.reset(np.random.default_rng(args.seed))  # the generator gymnasium's reset(seed=...) makes
    env.reset()
    physics.render(args.size, args.size, camera_id=0)  # warm-up: GL context
    states = []
    start = time.perf_counter()
    for action in actions:
        for repeat in range(args.action_repeat):
            env.step(action)
            if render_every_repeat or repeat == args.action_repeat - 1:
                rgb = physics.render(args.size, args.size, camera_id=0)
                segmentation = physics.render(args.size, args.size, camera_id=0, segmentation=True)
        background.advance()
        composite(rgb, mask_of(segmentation), background.frame())
        states.append(np.concatenate([physics.data.qpos, physics.data.qvel, physics.data.act]))
    elapsed = time.perf_counter() - start
    env.close()
    return len(actions) / elapsed, np.array(states)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domain", default="cartpole")
    parser.add_argument("--task", default="swingup")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--action-repeat", type=int, default=2)
    parser.add_argument("--steps", type=int, default=2000, help="agent steps timed for sb3_dbd")
    parser.add_argument(
        "--baseline-steps", type=int, default=500, help="agent steps timed for each baseline (at most one episode)"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    args.baseline_steps = min(args.baseline_steps, args.steps, 1000 // args.action_repeat)

    action_shape = suite.load(resolve_domain(args.domain), args.task).action_spec().shape
    actions = np.random.default_rng(args.seed).uniform(-1, 1, (args.baseline_steps, *action_shape)).astype(np.float32)
    ours, our_states = run_ours(args, actions)
    every_repeat, states_every = run_baseline(args, actions, render_every_repeat=True)
    once, states_once = run_baseline(args, actions, render_every_repeat=False)

    print(f"{args.domain}-{args.task}, {args.size}x{args.size} pixels, video background, action_repeat={args.action_repeat}")
    print(f"{'pipeline':<58} {'steps/s':>9} {'ms/step':>9} {'speed-up':>9}")
    rows = [
        ("sb3_dbd (reused mujoco.Renderer, fast flags)", ours),
        ("baseline: physics.render after each repeated step", every_repeat),
        ("baseline: physics.render once per agent step", once),
    ]
    for name, rate in rows:
        print(f"{name:<58} {rate:>9.1f} {1000 / rate:>9.2f} {ours / rate:>8.1f}x")
    deviation = max(np.abs(our_states - states_every).max(), np.abs(our_states - states_once).max())
    print(f"identical physics over {args.baseline_steps} steps: {deviation == 0.0} (max |state difference| = {deviation:.3g})")


if __name__ == "__main__":
    main()
