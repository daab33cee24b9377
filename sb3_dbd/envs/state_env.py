"""The DeepMind Control environment observed from the task's proprioceptive observation, and its factory."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_dbd.envs.distractors import DISTRACTOR_NAMES, DistractorDims
from sb3_dbd.envs.dmc_env import DMCEnv


class DMCStateEnv(DMCEnv):
    """
    A dm_control suite task observed through the task's own observation, flattened to one float32 vector.

    The vector concatenates the task's observation entries in the order of its observation spec
    (:attr:`observation_keys`; e.g. cartpole's ``position`` = cart position, cosine and sine of the pole angle, then
    ``velocity``), each flattened in C order; :attr:`observation_names` names every entry. Actions, action repeat,
    episodes, seeding, ``render()`` and ``info["state"]`` (the physical ``[qpos, qvel, act]``) are those of
    :class:`~sb3_dbd.envs.dmc_env.DMCEnv`.

    :param domain: dm_control domain (``"cup"`` is accepted for ``"ball_in_cup"``)
    :param task: task name
    :param action_repeat: environment steps per agent step
    :param camera_id: model camera of ``render()``
    :param render_mode: ``None`` or ``"rgb_array"``
    :param render_size: height and width of ``render()`` frames
    :param seed: seed used by the first ``reset()`` if it gets none
    :param fast_render: skip shadows, reflections and multisampling in ``render()``
    """

    def __init__(
        self,
        domain: str,
        task: str,
        *,
        action_repeat: int = 2,
        camera_id: int = 0,
        render_mode: str | None = None,
        render_size: int = 256,
        seed: int | None = None,
        fast_render: bool = True,
    ) -> None:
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
        spec = self._task.observation_spec()
        self.observation_keys: tuple[str, ...] = tuple(spec)
        names: list[str] = []
        for key, array_spec in spec.items():
            size = int(np.prod(array_spec.shape))
            names.extend([key] if array_spec.shape == () else [f"{key}[{i}]" for i in range(size)])
        self.observation_names: tuple[str, ...] = tuple(names)
        self.observation_space = spaces.Box(-np.inf, np.inf, (len(names),), np.float32)

    def _observation(self) -> np.ndarray:
        """:return: float32 vector of shape ``(len(observation_names),)``"""
        return self._task.flat_observation()


def make_state_env(
    domain: str,
    task: str,
    *,
    action_repeat: int = 2,
    distractor: str = "none",
    distractor_dims: int = 0,
    seed: int | None = None,
    render_mode: str | None = None,
    render_size: int = 256,
    camera_id: int = 0,
    fast_render: bool = True,
) -> gym.Env[np.ndarray, np.ndarray]:
    """
    Build a DeepMind Control environment observed from the task's state vector (what the ``...-state-...`` ids call).

    :param domain: dm_control domain (``"cartpole"``, ``"pendulum"``, ``"walker"``, ..., ``"cup"`` for ``ball_in_cup``)
    :param task: task of the domain (``"swingup"``, ``"swingup_sparse"``, ``"walk"``, ...)
    :param action_repeat: environment steps per agent step (rewards summed)
    :param distractor: ``"none"``, or the distractor dimensions to append: ``"gaussian"`` (iid ``N(0, 1)``),
        ``"random_walk"`` (mean-reverting, unit variance) or ``"sine"`` (oscillators with random phases and frequencies)
    :param distractor_dims: how many distractor dimensions (``0`` with ``distractor="none"``)
    :param seed: seed of the first ``reset()`` when it gets none (task and distractors)
    :param render_mode: ``None`` or ``"rgb_array"``
    :param render_size: size of ``render()`` frames
    :param camera_id: model camera of ``render()``
    :param fast_render: skip shadows, reflections and multisampling in ``render()``
    :return: a :class:`DMCStateEnv`, wrapped in :class:`~sb3_dbd.envs.distractors.DistractorDims` with distractors;
        observations are float32 vectors of shape ``(n_observation + distractor_dims,)``
    :raises ValueError: unknown task, unknown distractor, negative ``distractor_dims``, a distractor without
        dimensions or dimensions without a distractor
    :raises TypeError: ``distractor_dims`` is not an integer
    """
    _check_distractor_arguments(distractor, distractor_dims)
    env = DMCStateEnv(
        domain,
        task,
        action_repeat=action_repeat,
        camera_id=camera_id,
        render_mode=render_mode,
        render_size=render_size,
        seed=seed,
        fast_render=fast_render,
    )
    if distractor != "none":
        return DistractorDims(env, distractor_dims, distractor)
    return env


def _check_distractor_arguments(distractor: str, dims: int) -> None:
    if distractor != "none" and distractor not in DISTRACTOR_NAMES:
        raise ValueError(f"distractor must be 'none' or one of {DISTRACTOR_NAMES}, got {distractor!r}")
    if isinstance(dims, bool) or not isinstance(dims, int | np.integer):
        raise TypeError(f"distractor_dims must be an integer, got {dims!r}")
    if dims < 0:
        raise ValueError(f"distractor_dims must be 0 or more, got {dims}")
    if distractor == "none" and dims > 0:
        raise ValueError(
            f"distractor_dims={dims} needs a distractor: pass distractor='gaussian', 'random_walk' or 'sine' as well"
        )
    if distractor != "none" and dims == 0:
        raise ValueError(f"distractor={distractor!r} needs distractor_dims > 0, the number of dimensions to append")


# gym.make reads the render modes from the entry point's metadata.
make_state_env.metadata = DMCStateEnv.metadata  # type: ignore[attr-defined]
