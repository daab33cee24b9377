"""Record an episode of a pixel DeepMind Control task, clean and with video backgrounds side by side.

Every panel is the same episode (same seed, same actions): the clean scene, then the scene with training videos and
with held-out test videos. The top row shows ``render()`` frames, the bottom row the agent's ``size x size``
observations enlarged. Writes an MP4 or GIF (by extension) and optionally a still PNG of one step.

Usage::

    python scripts/record_env.py                   # writes videos/distracted_cartpole.mp4
    python scripts/record_env.py --out cartpole.gif --png docs/images/distracted_cartpole.png
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2
import numpy as np
from PIL import Image

from sb3_dbd.envs import make_dmc_env

DEFAULT_OUT = Path("videos/distracted_cartpole.mp4")
PANELS = (("clean", {"distractor": "none"}), ("train videos", {"split": "train"}), ("test videos", {"split": "test"}))


def label(image: np.ndarray, text: str) -> np.ndarray:
    """:return: a copy of ``image`` with ``text`` on a dark strip in its top-left corner"""
    image = image.copy()
    scale = max(image.shape[0] / 500, 0.3)
    (width, height), baseline = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    image[: height + baseline + 6, : width + 8] //= 3
    cv2.putText(image, text, (4, height + 3), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return image


def record_side_by_side(
    domain: str = "cartpole",
    task: str = "swingup",
    *,
    steps: int = 200,
    seed: int = 0,
    size: int = 64,
    render_size: int = 256,
    grayscale_background: bool = True,
    video_dir: str | None = None,
) -> list[np.ndarray]:
    """
    Play one episode with random actions in the clean, train-video and test-video environments.

    :param domain: dm_control domain
    :param task: task name
    :param steps: agent steps to record
    :param seed: seed of the episode and of the actions
    :param size: observation size
    :param render_size: size of each ``render()`` panel
    :param grayscale_background: gray or colour backgrounds
    :param video_dir: Kinetics-style folder (default: ``$SB3_DBD_VIDEO_DIR`` or the built-in videos)
    :return: frames, each ``(2 * render_size, 3 * render_size, 3)`` uint8
    """
    envs = []
    for _, kwargs in PANELS:
        distractor = kwargs.get("distractor", "video")
        extra = {} if distractor == "none" else {"split": kwargs["split"], "video_dir": video_dir}
        env = make_dmc_env(
            domain,
            task,
            distractor=distractor,
            size=size,
            render_mode="rgb_array",
            render_size=render_size,
            grayscale_background=grayscale_background,
            **extra,
        )
        envs.append(env)
    observations = [env.reset(seed=seed)[0] for env in envs]
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, *envs[0].action_space.shape)).astype(np.float32)
    frames = [_frame(envs, observations, render_size)]
    for action in actions:
        observations = [env.step(action)[0] for env in envs]
        frames.append(_frame(envs, observations, render_size))
    for env in envs:
        env.close()
    return frames


def _frame(envs: list, observations: list[np.ndarray], render_size: int) -> np.ndarray:
    top = [label(env.render(), name) for env, (name, _) in zip(envs, PANELS, strict=True)]
    bottom = [
        label(
            cv2.resize(obs, (render_size, render_size), interpolation=cv2.INTER_NEAREST),
            f"observation {obs.shape[0]}x{obs.shape[1]}",
        )
        for obs in observations
    ]
    return np.concatenate([np.concatenate(top, axis=1), np.concatenate(bottom, axis=1)], axis=0)


def write_video(frames: list[np.ndarray], path: Path, fps: int) -> None:
    """
    Write RGB frames as MP4 (OpenCV) or GIF (Pillow), chosen by the file extension.

    :param frames: ``(H, W, 3)`` uint8 RGB frames
    :param path: output file, ``.mp4`` or ``.gif``
    :param fps: frames per second
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        images = [Image.fromarray(frame) for frame in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
        return
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    if not writer.isOpened():
        raise ValueError(f"OpenCV cannot write {path}; use a .mp4 or .gif file name")
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domain", default="cartpole")
    parser.add_argument("--task", default="swingup")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--render-size", type=int, default=256)
    parser.add_argument("--colour", action="store_true", help="colour backgrounds instead of grayscale")
    parser.add_argument("--video-dir", default=None, help="Kinetics-style folder (default: $SB3_DBD_VIDEO_DIR or built-in)")
    parser.add_argument(
        "--out", type=Path, default=None, help=f"video file (.mp4 or .gif; default: {DEFAULT_OUT} without --png)"
    )
    parser.add_argument("--png", type=Path, default=None, help="still image of one step")
    parser.add_argument("--png-step", type=int, default=60, help="which step the still shows")
    parser.add_argument("--fps", type=int, default=25)
    args = parser.parse_args()
    if args.out is None and args.png is None:
        args.out = DEFAULT_OUT
    frames = record_side_by_side(
        args.domain,
        args.task,
        steps=max(args.steps, args.png_step if args.png else 0),
        seed=args.seed,
        size=args.size,
        render_size=args.render_size,
        grayscale_background=not args.colour,
        video_dir=args.video_dir,
    )
    if args.out is not None:
        write_video(frames[: args.steps + 1], args.out, args.fps)
        print(f"wrote {args.out} ({len(frames[: args.steps + 1])} frames)")
    if args.png is not None:
        args.png.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(frames[args.png_step]).save(args.png, optimize=True)
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
