"""Gymnasium ids ``sb3_dbd/<domain>-<task>[-video-<split>]-v0`` for the pixel DeepMind Control tasks."""

from __future__ import annotations

import gymnasium as gym

NAMESPACE = "sb3_dbd"
ENTRY_POINT = "sb3_dbd.envs.pixel_env:make_dmc_env"
# (domain, task) pairs with registered ids; any other suite task is available through make_dmc_env.
TASKS: tuple[tuple[str, str], ...] = (
    ("cartpole", "swingup"),
    ("cartpole", "balance"),
    ("walker", "walk"),
    ("cheetah", "run"),
    ("finger", "spin"),
    ("reacher", "easy"),
    ("cup", "catch"),
)
# Variant suffix -> make_dmc_env keyword arguments.
VARIANTS: dict[str, dict[str, str]] = {
    "": {"distractor": "none"},
    "-video-train": {"distractor": "video", "split": "train"},
    "-video-test": {"distractor": "video", "split": "test"},
}


def env_id(domain: str, task: str, variant: str = "") -> str:
    """
    :param domain: short domain name (``"cup"`` rather than ``"ball_in_cup"``)
    :param task: task name
    :param variant: ``""`` (clean), ``"-video-train"`` or ``"-video-test"``
    :return: e.g. ``"sb3_dbd/cartpole-swingup-video-train-v0"``
    """
    return f"{NAMESPACE}/{domain}-{task}{variant}-v0"


def register_envs() -> list[str]:
    """
    Register every id of :data:`TASKS` x :data:`VARIANTS` (idempotent).

    :return: the ids
    """
    ids = []
    for domain, task in TASKS:
        for variant, kwargs in VARIANTS.items():
            id_ = env_id(domain, task, variant)
            if id_ not in gym.registry:
                gym.register(id=id_, entry_point=ENTRY_POINT, kwargs={"domain": domain, "task": task, **kwargs})
            ids.append(id_)
    return ids
