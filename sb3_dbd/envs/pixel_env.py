"""The pixel DeepMind Control environment, with optional natural-video backgrounds, and its factory."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_dbd.envs.builtin_videos import BuiltinVideoSource
from sb3_dbd.envs.compositing import VideoBackground, composite
from sb3_dbd.envs.dmc_env import DMCEnv
from sb3_dbd.envs.rendering import AgentMask
from sb3_dbd.envs.video_sources import (
    DEFAULT_FRAME_BUDGET,
    DEFAULT_TEST_CATEGORIES,
    DEFAULT_TRAIN_CATEGORIES,
    VIDEO_DIR_ENV,
    FolderVideoSource,
    VideoSource,
)

DISTRACTORS = ("none", "video")
SPLITS = ("train", "test")


class DMCPixelEnv(DMCEnv):
    """
    A dm_control suite task observed from pixels, optionally with the background replaced by video frames.

    Observations are ``(size, size, 3)`` uint8 HWC images from ``camera_id``. With a ``video_source``, every pixel
    that does not belong to the agent (exact mask from a segmentation render, see :mod:`sb3_dbd.envs.rendering`)
    shows the current background frame; each episode starts a random video at a random frame and the video advances
    one frame per agent step, looping. Actions, action repeat, episodes, seeding and ``info["state"]`` are those of
    :class:`~sb3_dbd.envs.dmc_env.DMCEnv`; distracted environments also report ``info["background_video"]``.

    ``reset(seed=s)`` seeds the task's random state with ``s`` (as ``dm_control.suite.load(task_kwargs={"random": s})``
    would) and the video choice through ``self.np_random``: the same seed and actions give identical episodes,
    backgrounds included.

    :param domain: dm_control domain (``"cup"`` is accepted for ``"ball_in_cup"``)
    :param task: task name
    :param video_source: background videos; ``None`` keeps the clean dm_control scene
    :param size: observation height and width
    :param action_repeat: environment steps per agent step
    :param camera_id: model camera to render from
    :param render_mode: ``None`` or ``"rgb_array"`` (``render()`` returns a ``render_size`` frame of the same view)
    :param render_size: height and width of ``render()`` frames
    :param seed: seed used by the first ``reset()`` if it gets none
    :param fast_render: skip shadows, reflections and multisampling (see :class:`~sb3_dbd.envs.rendering.SceneRenderer`)
    """

    def __init__(
        self,
        domain: str,
        task: str,
        *,
        video_source: VideoSource | None = None,
        size: int = 64,
        action_repeat: int = 2,
        camera_id: int = 0,
        render_mode: str | None = None,
        render_size: int = 256,
        seed: int | None = None,
        fast_render: bool = True,
    ) -> None:
        if video_source is not None and video_source.size != size:
            raise ValueError(f"The video source has {video_source.size}x{video_source.size} frames but size={size}")
        super().__init__(
            domain,
            task,
            action_repeat=action_repeat,
            camera_id=camera_id,
            render_mode=render_mode,
            render_size=render_size,
            seed=seed,
            fast_render=fast_render,
        )
        self.size = size
        self.observation_space = spaces.Box(0, 255, (size, size, 3), np.uint8)
        self._background = VideoBackground(video_source) if video_source is not None else None
        self._agent_mask = AgentMask(self._task.model, self.domain)
        self._skybox = self._background is None  # the background replaces it anyway

    @property
    def background(self) -> VideoBackground | None:
        """The background player, ``None`` for clean pixels."""
        return self._background

    def agent_mask(self, size: int | None = None) -> np.ndarray:
        """
        Which pixels of the current view belong to the agent (the ones compositing keeps).

        :param size: image size, default the observation size
        :return: ``(size, size)`` bool mask
        """
        _, segmentation = self._renderer(size or self.size).render_with_segmentation(self._task.data)
        return self._agent_mask(segmentation)

    def _episode_started(self) -> None:
        if self._background is not None:
            self._background.reset(self.np_random)

    def _stepped(self) -> None:
        if self._background is not None:
            self._background.advance()

    def _observation(self) -> np.ndarray:
        return self._view(self.size)

    def _render_frame(self) -> np.ndarray:
        return self._view(self.render_size)

    def _view(self, size: int) -> np.ndarray:
        renderer = self._renderer(size)
        if self._background is None:
            return renderer.render(self._task.data)
        rgb, segmentation = renderer.render_with_segmentation(self._task.data)
        return composite(rgb, self._agent_mask(segmentation), self._background.frame(size))

    def _info(self) -> dict[str, Any]:
        info = super()._info()
        if self._background is not None:
            info["background_video"] = self._background.video_name
        return info


def make_video_source(
    split: str,
    *,
    video_dir: str | os.PathLike | None = None,
    size: int = 64,
    grayscale: bool = True,
    train_categories: Sequence[str] | None = None,
    test_categories: Sequence[str] | None = None,
    frame_budget: int = DEFAULT_FRAME_BUDGET,
    cache_dir: str | os.PathLike | None = None,
    progress_bar: bool = True,
) -> VideoSource:
    """
    The background videos of one split: a Kinetics-style folder if one is given, else the built-in videos.

    :param split: ``"train"`` or ``"test"``
    :param video_dir: ``ROOT`` of ``ROOT/<category>/<clip>.mp4``; ``None`` reads ``$SB3_DBD_VIDEO_DIR``, and if that is
        unset too, uses :class:`~sb3_dbd.envs.builtin_videos.BuiltinVideoSource`
    :param size: frame height and width
    :param grayscale: gray frames (the paper) or RGB
    :param train_categories: folder categories of the train split (default: the paper's)
    :param test_categories: folder categories of the test split (default: the paper's held-out ones)
    :param frame_budget: frames to load for the split
    :param cache_dir: where decoded folder videos are cached
    :param progress_bar: show decoding progress
    :raises ValueError: unknown split, or categories shared by the two splits
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    train = tuple(DEFAULT_TRAIN_CATEGORIES if train_categories is None else train_categories)
    test = tuple(DEFAULT_TEST_CATEGORIES if test_categories is None else test_categories)
    shared = sorted(set(train) & set(test))
    if shared:
        raise ValueError(f"Train and test categories must be disjoint, both contain: {', '.join(shared)}")
    root = video_dir if video_dir is not None else os.environ.get(VIDEO_DIR_ENV) or None
    if root is None:
        return BuiltinVideoSource(split, size=size, grayscale=grayscale, frame_budget=frame_budget)
    categories = train if split == "train" else test
    return FolderVideoSource(
        root,
        categories,
        size=size,
        grayscale=grayscale,
        frame_budget=frame_budget,
        cache_dir=cache_dir,
        progress_bar=progress_bar,
        origin=f"${VIDEO_DIR_ENV}" if video_dir is None else None,
    )


def make_dmc_env(
    domain: str,
    task: str,
    *,
    distractor: str = "none",
    split: str = "train",
    size: int = 64,
    action_repeat: int = 2,
    camera_id: int = 0,
    grayscale_background: bool = True,
    video_dir: str | os.PathLike | None = None,
    seed: int | None = None,
    render_mode: str | None = None,
    render_size: int = 256,
    train_categories: Sequence[str] | None = None,
    test_categories: Sequence[str] | None = None,
    frame_budget: int = DEFAULT_FRAME_BUDGET,
    cache_dir: str | os.PathLike | None = None,
    video_source: VideoSource | None = None,
    fast_render: bool = True,
    progress_bar: bool = True,
) -> DMCPixelEnv:
    """
    Build a pixel DeepMind Control environment, clean or with video distractors (what the ``sb3_dbd/...`` ids call).

    :param domain: dm_control domain (``"cartpole"``, ``"walker"``, ``"cheetah"``, ``"finger"``, ``"reacher"``, ``"cup"``, ...)
    :param task: task of the domain (``"swingup"``, ``"walk"``, ``"run"``, ...)
    :param distractor: ``"none"`` for the clean scene, ``"video"`` to replace everything but the agent by video frames
    :param split: ``"train"`` or ``"test"`` videos (disjoint videos and categories)
    :param size: observation height and width; observations are ``(size, size, 3)`` uint8
    :param action_repeat: environment steps per agent step (rewards summed)
    :param camera_id: model camera
    :param grayscale_background: gray backgrounds (the paper) or colour
    :param video_dir: Kinetics-style folder ``ROOT/<category>/<clip>.mp4``; ``None`` reads ``$SB3_DBD_VIDEO_DIR`` and
        falls back to the built-in videos
    :param seed: seed of the first ``reset()`` when it gets none
    :param render_mode: ``None`` or ``"rgb_array"``
    :param render_size: size of ``render()`` frames
    :param train_categories: override the train categories (folder sources)
    :param test_categories: override the held-out test categories (folder sources)
    :param frame_budget: frames per split (25,000 as in the paper)
    :param cache_dir: cache of decoded folder videos (default ``$SB3_DBD_CACHE_DIR`` or ``~/.cache/sb3_dbd/videos``)
    :param video_source: use these videos instead of building a source from the arguments above
    :param fast_render: skip shadows, reflections and multisampling (several times faster on CPU rendering)
    :param progress_bar: show a progress bar while decoding folder videos
    :return: the environment
    """
    if distractor not in DISTRACTORS:
        raise ValueError(f"distractor must be one of {DISTRACTORS}, got {distractor!r}")
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if video_source is not None and distractor != "video":
        raise ValueError("A video_source was given but distractor is 'none'; pass distractor='video'")
    if distractor == "video" and video_source is None:
        video_source = make_video_source(
            split,
            video_dir=video_dir,
            size=size,
            grayscale=grayscale_background,
            train_categories=train_categories,
            test_categories=test_categories,
            frame_budget=frame_budget,
            cache_dir=cache_dir,
            progress_bar=progress_bar,
        )
    return DMCPixelEnv(
        domain,
        task,
        video_source=video_source,
        size=size,
        action_repeat=action_repeat,
        camera_id=camera_id,
        render_mode=render_mode,
        render_size=render_size,
        seed=seed,
        fast_render=fast_render,
    )


# gym.make reads the render modes from the entry point's metadata (it applies HumanRendering for "human").
make_dmc_env.metadata = DMCPixelEnv.metadata  # type: ignore[attr-defined]
