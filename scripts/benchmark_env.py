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


class OurPipeline:
    """``make_dmc_env(..., distractor="video")``: reused ``mujoco.Renderer``, one scene update, colour + segmentation."""

    name = "sb3_dbd (reused mujoco.Renderer, fast flags)"

    def __init__(self, args: argparse.Namespace) -> None:
        self.env = make_dmc_env(args.domain, args.task, distractor="video", size=args.size, action_repeat=args.action_repeat)
        self.env.reset(seed=args.seed)  # creates the renderer and loads the first video

    def step(self, action: np.ndarray) -> np.ndarray:
        _, _, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            self.env.reset()
        return info["state"]

    def close(self) -> None:
        self.env.close()


class BaselinePipeline:
    """dm_control ``physics.render`` for colour and segmentation, composited with the same mask and videos."""

    def __init__(self, args: argparse.Namespace, render_every_repeat: bool) -> None:
        self.name = f"baseline: physics.render {'after each repeated step' if render_every_repeat else 'once per agent step'}"
        self.size, self.action_repeat, self.render_every_repeat = args.size, args.action_repeat, render_every_repeat
        domain = resolve_domain(args.domain)
        self.env = suite.load(domain, args.task, task_kwargs={"random": args.seed})
        self.mask_of = AgentMask(self.env.physics.model.ptr, domain)
        self.background = VideoBackground(BuiltinVideoSource("train", size=args.size))
        self.background.reset(np.random.default_rng(args.seed))  # the generator gymnasium's reset(seed=...) makes
        self.env.reset()
        self.env.physics.render(self.size, self.size, camera_id=0)  # creates the GL context; the state is unchanged

    def step(self, action: np.ndarray) -> np.ndarray:
        physics = self.env.physics
        for repeat in range(self.action_repeat):
            self.env.step(action)
            if self.render_every_repeat or repeat == self.action_repeat - 1:
                rgb = physics.render(self.size, self.size, camera_id=0)
                segmentation = physics.render(self.size, self.size, camera_id=0, segmentation=True)
        self.background.advance()
        composite(rgb, self.mask_of(segmentation), self.background.frame())
        return np.concatenate([physics.data.qpos, physics.data.qvel, physics.data.act])

    def close(self) -> None:
        self.env.close()


def benchmark(pipelines: list, actions: list[np.ndarray], rounds: int) -> tuple[list[float], list[np.ndarray]]:
    """
    Time the pipelines in alternating rounds, so that all of them see the same machine load.

    :param pipelines: objects with ``step(action) -> state``
    :param actions: the actions of each pipeline, ``(n_steps, *action_shape)``
    :param rounds: number of alternating rounds
    :return: agent steps per second and the visited states, per pipeline
    """
    seconds, states = [0.0] * len(pipelines), [[] for _ in pipelines]
    for round_ in range(rounds):
        for i, (pipeline, pipeline_actions) in enumerate(zip(pipelines, actions, strict=True)):
            chunk = np.array_split(pipeline_actions, rounds)[round_]
            start = time.perf_counter()
            states[i].extend(pipeline.step(action) for action in chunk)
            seconds[i] += time.perf_counter() - start
    return [len(a) / s for a, s in zip(actions, seconds, strict=True)], [np.array(s) for s in states]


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
    parser.add_argument("--rounds", type=int, default=5, help="alternating timing rounds")
    args = parser.parse_args()
    args.baseline_steps = min(args.baseline_steps, args.steps, 1000 // args.action_repeat)

    action_shape = suite.load(resolve_domain(args.domain), args.task).action_spec().shape
    actions = np.random.default_rng(args.seed).uniform(-1, 1, (args.steps, *action_shape)).astype(np.float32)
    pipelines = [
        OurPipeline(args),
        BaselinePipeline(args, render_every_repeat=True),
        BaselinePipeline(args, render_every_repeat=False),
    ]
    baseline_actions = actions[: args.baseline_steps]
    rates, states = benchmark(pipelines, [actions, baseline_actions, baseline_actions], args.rounds)
    for pipeline in pipelines:
        pipeline.close()

    print(f"{args.domain}-{args.task}, {args.size}x{args.size} pixels, video background, action_repeat={args.action_repeat}")
    print(f"{'pipeline':<58} {'steps/s':>9} {'ms/step':>9} {'speed-up':>9}")
    for pipeline, rate in zip(pipelines, rates, strict=True):
        print(f"{pipeline.name:<58} {rate:>9.1f} {1000 / rate:>9.2f} {rates[0] / rate:>8.1f}x")
    n = args.baseline_steps
    deviation = max(np.abs(states[0][:n] - baseline).max() for baseline in states[1:])
    print(f"identical physics over {n} steps: {deviation == 0.0} (max |state difference| = {deviation:.3g})")


if __name__ == "__main__":
    main()
