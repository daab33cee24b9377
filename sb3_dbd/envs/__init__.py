"""Pixel DeepMind Control tasks with natural-video distractors, and the same tasks observed from states.

Importing this package registers the gymnasium ids ``sb3_dbd/<domain>-<task>-v0`` (clean pixels),
``sb3_dbd/<domain>-<task>-video-train-v0`` and ``sb3_dbd/<domain>-<task>-video-test-v0`` (backgrounds replaced by
training or held-out videos), ``sb3_dbd/<domain>-<task>-state-v0`` (the task's observation vector) and
``sb3_dbd/cartpole-swingup_sparse-state-{noise,randomwalk,sine}32-v0`` (with 32 distractor dimensions);
:func:`make_dmc_env` and :func:`make_state_env` build the same environments with explicit arguments.
See ``docs/envs.md``.

MuJoCo and dm_control are imported when the first environment is made (or :class:`DMCPixelEnv`,
:func:`make_dmc_env`, :func:`make_video_source`, :class:`DMCStateEnv` or :func:`make_state_env` is first looked
up), not by ``import sb3_dbd``: agents on vector tasks need neither them nor an OpenGL stack.
"""

import importlib
import os
from typing import TYPE_CHECKING, Any

# Headless rendering by default; must be set before mujoco / dm_control are imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from sb3_dbd.envs.builtin_videos import BuiltinVideoSource
from sb3_dbd.envs.distractors import DISTRACTOR_NAMES, DistractorDims
from sb3_dbd.envs.registration import STATE_TASKS, TASKS, env_id, register_envs, register_state_envs, state_env_id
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
    from sb3_dbd.envs.state_env import DMCStateEnv, make_state_env

#: The pixel ids.
ENV_IDS = tuple(register_envs())
#: The state ids, with and without distractor dimensions.
STATE_ENV_IDS = tuple(register_state_envs())

#: Names served on first use from modules that import MuJoCo and dm_control: {name: module}.
_LAZY_NAMES = {
    "DMCPixelEnv": "sb3_dbd.envs.pixel_env",
    "make_dmc_env": "sb3_dbd.envs.pixel_env",
    "make_video_source": "sb3_dbd.envs.pixel_env",
    "DMCStateEnv": "sb3_dbd.envs.state_env",
    "make_state_env": "sb3_dbd.envs.state_env",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY_NAMES:
        value = getattr(importlib.import_module(_LAZY_NAMES[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY_NAMES))


__all__ = [
    "CACHE_DIR_ENV",
    "DEFAULT_TEST_CATEGORIES",
    "DEFAULT_TRAIN_CATEGORIES",
    "DISTRACTOR_NAMES",
    "ENV_IDS",
    "STATE_ENV_IDS",
    "STATE_TASKS",
    "TASKS",
    "VIDEO_DIR_ENV",
    "BuiltinVideoSource",
    "DMCPixelEnv",
    "DMCStateEnv",
    "DistractorDims",
    "FolderVideoSource",
    "VideoSource",
    "env_id",
    "make_dmc_env",
    "make_state_env",
    "make_video_source",
    "register_envs",
    "register_state_envs",
    "state_env_id",
]
