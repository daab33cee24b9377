"""A DeepMind Control suite task as a gymnasium environment; subclasses choose what the agent observes."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_dbd.envs.dmc import DMCTask
from sb3_dbd.envs.rendering import SceneRenderer


class DMCEnv(gym.Env[np.ndarray, np.ndarray], ABC):
    """
    A dm_control suite task stepped with action repeat, seeded, time-limited and reporting its physical state.

    Actions are float32 in ``[-1, 1]``; each is applied for ``action_repeat`` environment steps and the rewards are
    summed. Episodes end after the task's 1000 environment steps with ``truncated=True``. ``info["state"]`` is the
    ground-truth ``[qpos, qvel, act]`` (names in :attr:`state_names`).

    ``reset(seed=s)`` seeds the task's random state with ``s`` (as ``dm_control.suite.load(task_kwargs={"random": s})``
    would) and ``self.np_random``: the same seed and actions give identical episodes. Later ``reset()`` calls without
    a seed continue both random streams.

    Subclasses set ``observation_space`` and define :meth:`_observation`; they may extend :meth:`_episode_started`,
    :meth:`_stepped`, :meth:`_info` and :meth:`_render_frame`.

    :param domain: dm_control domain (``"cup"`` is accepted for ``"ball_in_cup"``)
    :param task: task name
    :param action_repeat: environment steps per agent step
    :param camera_id: model camera that ``render()`` (and pixel observations) use
    :param render_mode: ``None`` or ``"rgb_array"`` (``render()`` returns a ``render_size`` frame)
    :param render_size: height and width of ``render()`` frames
    :param seed: seed used by the first ``reset()`` if it gets none
    :param fast_render: skip shadows, reflections and multisampling (see :class:`~sb3_dbd.envs.rendering.SceneRenderer`)
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 50}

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
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self._task = DMCTask(domain, task, action_repeat=action_repeat, seed=seed)
        n_cameras = self._task.model.ncam
        if not 0 <= camera_id < n_cameras:
            raise ValueError(f"camera_id={camera_id} is out of range: {domain}-{task} has cameras 0..{n_cameras - 1}")
        self.domain, self.task_name = self._task.domain, task
        self.action_repeat = action_repeat
        self.camera_id, self.render_size = camera_id, render_size
        self.render_mode = render_mode
        self.state_names = self._task.state_names
        self.action_space = spaces.Box(-1.0, 1.0, self._task.action_shape, np.float32)
        self.metadata = {**self.metadata, "render_fps": round(1.0 / (self._task.control_timestep * action_repeat))}
        self._fast_render = fast_render
        self._skybox = True
        self._renderers: dict[int, SceneRenderer] = {}  # created on first use, in the process that renders
        self._initial_seed = seed
        self._has_reset = False

    @property
    def physics(self):
        """The dm_control ``Physics`` (read it, don't step it)."""
        return self._task.physics

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None and not self._has_reset:
            seed = self._initial_seed
        super().reset(seed=seed)
        if seed is not None:
            self._task.seed(seed)
        self._has_reset = True
        self._task.reset()
        self._episode_started()
        return self._observation(), self._info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        result = self._task.step(action)
        self._stepped()
        return self._observation(), result.reward, result.terminated, result.truncated, self._info()

    def render(self) -> np.ndarray | None:
        """:return: ``(render_size, render_size, 3)`` uint8 frame of the current view, or ``None`` without render mode"""
        if self.render_mode is None:
            gym.logger.warn("render() was called without a render_mode; create the env with render_mode='rgb_array'")
            return None
        return self._render_frame()

    def close(self) -> None:
        """Free the renderers' GL contexts."""
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()

    @abstractmethod
    def _observation(self) -> np.ndarray:
        """:return: the observation of the current time step, in ``observation_space``"""

    def _episode_started(self) -> None:
        """Called after the task was reset, before the first observation."""

    def _stepped(self) -> None:
        """Called after each agent step of the task, before its observation."""

    def _info(self) -> dict[str, Any]:
        return {"state": self._task.state()}

    def _render_frame(self) -> np.ndarray:
        return self._renderer(self.render_size).render(self._task.data)

    def _renderer(self, size: int) -> SceneRenderer:
        if size not in self._renderers:
            self._renderers[size] = SceneRenderer(
                self._task.model,
                height=size,
                width=size,
                camera_id=self.camera_id,
                skybox=self._skybox,
                fast=self._fast_render,
            )
        return self._renderers[size]
