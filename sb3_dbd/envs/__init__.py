"""Pixel DeepMind Control tasks with natural-video distractors.

Importing this package registers the gymnasium ids ``sb3_dbd/<domain>-<task>-v0`` (clean pixels),
``sb3_dbd/<domain>-<task>-video-train-v0`` and ``sb3_dbd/<domain>-<task>-video-test-v0`` (backgrounds replaced by
training or held-out videos); :func:`make_dmc_env` builds the same environments with explicit arguments.
See ``docs/envs.md``.

MuJoCo and dm_control are imported when the first environment is made (or :class:`DMCPixelEnv`,
:func:`make_dmc_env` or :func:`make_video_source` is first looked up), not by ``import sb3_dbd``: agents on vector
tasks need neither them nor an OpenGL stack.
"""

import importlib
import os
from typing import TYPE_CHECKING, Any

# Headless rendering by default; must be set before mujoco / dm_control are imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from sb3_dbd.envs.builtin_videos import BuiltinVideoSource
from sb3_dbd.envs.registration import TASKS, env_id, register_envs
from sb3_dbd.envs.video_sources import (
    CACHE_DIR_ENV,
    DEFAULT_TEST_CATEGORIES,
    DEFAULT_TRAIN_CATEGORIES,
    VIDEO_DIR_ENV,
    FolderVideoSource,
    VideoSource,
)

if TYPE_CHECKING:
    from sb3_dbd.envs.pixel_env import DMCPixelEnv, make_dmc_env, make_video_source

ENV_IDS = tuple(register_envs())

#: Names served from ``sb3_dbd.envs.pixel_env`` on first use (that module imports MuJoCo and dm_control).
_PIXEL_ENV_NAMES = ("DMCPixelEnv", "make_dmc_env", "make_video_source")


def __getattr__(name: str) -> Any:
    if name in _PIXEL_ENV_NAMES:
        value = getattr(importlib.import_module("sb3_dbd.envs.pixel_env"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PIXEL_ENV_NAMES))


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
