"""Pixel DeepMind Control tasks with natural-video distractors.

Importing this package registers the gymnasium ids ``sb3_dbd/<domain>-<task>-v0`` (clean pixels),
``sb3_dbd/<domain>-<task>-video-train-v0`` and ``sb3_dbd/<domain>-<task>-video-test-v0`` (backgrounds replaced by
training or held-out videos); :func:`make_dmc_env` builds the same environments with explicit arguments.
See ``docs/envs.md``.
"""

import os

# Headless rendering by default; must be set before mujoco / dm_control are imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from sb3_dbd.envs.builtin_videos import BuiltinVideoSource
from sb3_dbd.envs.pixel_env import DMCPixelEnv, make_dmc_env, make_video_source
from sb3_dbd.envs.registration import TASKS, env_id, register_envs
from sb3_dbd.envs.video_sources import (
    CACHE_DIR_ENV,
    DEFAULT_TEST_CATEGORIES,
    DEFAULT_TRAIN_CATEGORIES,
    VIDEO_DIR_ENV,
    FolderVideoSource,
    VideoSource,
)

ENV_IDS = tuple(register_envs())

__all__ = [
    "CACHE_DIR_ENV",
    "DEFAULT_TEST_CATEGORIES",
    "DEFAULT_TRAIN_CATEGORIES",
    "ENV_IDS",
    "TASKS",
    "VIDEO_DIR_ENV",
    "BuiltinVideoSource",
    "DMCPixelEnv",
    "FolderVideoSource",
    "VideoSource",
    "env_id",
    "make_dmc_env",
    "make_video_source",
    "register_envs",
]
