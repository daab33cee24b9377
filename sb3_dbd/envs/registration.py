"""Gymnasium ids of the DeepMind Control tasks.

Pixels: ``sb3_dbd/<domain>-<task>[-video-<split>]-v0``. States: ``sb3_dbd/<domain>-<task>-state-v0``, and
``sb3_dbd/<domain>-<task>-state-<distractor><dims>-v0`` with distractor dimensions appended.
"""

from __future__ import annotations

import gymnasium as gym

NAMESPACE = "sb3_dbd"
ENTRY_POINT = "sb3_dbd.envs.pixel_env:make_dmc_env"
STATE_ENTRY_POINT = "sb3_dbd.envs.state_env:make_state_env"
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
# (domain, task) pairs with registered state ids: the pixel tasks and two sparse-reward ones.
STATE_TASKS: tuple[tuple[str, str], ...] = (*TASKS, ("cartpole", "swingup_sparse"), ("pendulum", "swingup"))
# (domain, task) pairs that also have ids with distractor dimensions.
DISTRACTED_STATE_TASKS: tuple[tuple[str, str], ...] = (("cartpole", "swingup_sparse"),)
# Distractor dimensions of those ids.
DISTRACTOR_DIMS = 32
# make_state_env distractor -> its name in the ids.
DISTRACTOR_ID_NAMES: dict[str, str] = {"gaussian": "noise", "random_walk": "randomwalk", "sine": "sine"}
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


def state_env_id(domain: str, task: str, distractor: str = "none", dims: int = 0) -> str:
    """
    :param domain: short domain name (``"cup"`` rather than ``"ball_in_cup"``)
    :param task: task name
    :param distractor: ``"none"`` or a key of :data:`DISTRACTOR_ID_NAMES`
    :param dims: number of distractor dimensions (with a distractor)
    :return: e.g. ``"sb3_dbd/cartpole-swingup-state-v0"``, ``"sb3_dbd/cartpole-swingup_sparse-state-noise32-v0"``
    """
    suffix = "" if distractor == "none" else f"-{DISTRACTOR_ID_NAMES[distractor]}{dims}"
    return f"{NAMESPACE}/{domain}-{task}-state{suffix}-v0"


def register_state_envs() -> list[str]:
    """
    Register the state ids of :data:`STATE_TASKS`, and those with :data:`DISTRACTOR_DIMS` distractor dimensions of
    each kind for :data:`DISTRACTED_STATE_TASKS` (idempotent).

    :return: the ids
    """
    variants = [(domain, task, {}) for domain, task in STATE_TASKS]
    for domain, task in DISTRACTED_STATE_TASKS:
        for distractor in DISTRACTOR_ID_NAMES:
            variants.append((domain, task, {"distractor": distractor, "distractor_dims": DISTRACTOR_DIMS}))
    ids = []
    for domain, task, kwargs in variants:
        id_ = state_env_id(domain, task, kwargs.get("distractor", "none"), kwargs.get("distractor_dims", 0))
        if id_ not in gym.registry:
            gym.register(id=id_, entry_point=STATE_ENTRY_POINT, kwargs={"domain": domain, "task": task, **kwargs})
        ids.append(id_)
    return ids
