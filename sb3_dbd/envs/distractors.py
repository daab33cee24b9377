"""Distractor dimensions: task-irrelevant signals appended to a vector observation.

Three processes, each drawn from the environment's ``np_random`` (so ``reset(seed=s)`` reproduces them), none
influenced by the agent's actions:

- ``"gaussian"`` (:class:`GaussianNoise`): iid ``N(0, 1)`` at every step; nothing in it can be predicted.
- ``"random_walk"`` (:class:`RandomWalk`): a mean-reverting random walk (a stationary AR(1) process with unit
  variance and lag-one correlation ``rho``); predictable from its own past, not from the agent.
- ``"sine"`` (:class:`Sines`): ``sin(2 pi f t + phi)`` per dimension, with ``t`` the agent steps since reset and the
  phases ``phi`` and frequencies ``f`` drawn at reset; deterministic within an episode, so a model that reconstructs
  observations must spend capacity on it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

#: Distractor names accepted by :class:`DistractorDims` (and ``make_state_env``).
DISTRACTOR_NAMES = ("gaussian", "random_walk", "sine")


class DistractorProcess(ABC):
    """
    A ``dims``-dimensional signal, restarted at every episode and advanced once per agent step.

    :param dims: number of dimensions
    """

    def __init__(self, dims: int) -> None:
        self.dims = dims
        self._rng: np.random.Generator | None = None

    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """
        Start an episode.

        :param rng: the generator to draw from for the whole episode (the environment's ``np_random``)
        :return: the first value, float64 of shape ``(dims,)``
        """
        self._rng = rng
        return self._start()

    def step(self) -> np.ndarray:
        """:return: the value after one more agent step, float64 of shape ``(dims,)``"""
        if self._rng is None:
            raise RuntimeError("call reset() before step()")
        return self._advance()

    @abstractmethod
    def _start(self) -> np.ndarray:
        """:return: the first value of an episode, drawn from ``self._rng``"""

    @abstractmethod
    def _advance(self) -> np.ndarray:
        """:return: the next value"""


class GaussianNoise(DistractorProcess):
    """
    Independent standard normal values at every step: ``x_t ~ N(0, 1)``, iid over time and dimensions.

    :param dims: number of dimensions
    """

    def _start(self) -> np.ndarray:
        return self._advance()

    def _advance(self) -> np.ndarray:
        return self._rng.standard_normal(self.dims)


class RandomWalk(DistractorProcess):
    """
    A mean-reverting random walk with unit stationary variance, per dimension independently:

    ``x_0 ~ N(0, 1)``, ``x_{t+1} = rho * x_t + sqrt(1 - rho^2) * eps_t`` with ``eps_t ~ N(0, 1)``.

    Its lag-``k`` correlation is ``rho^k`` and its values stay ``O(1)`` however long the episode (a plain random walk
    would spread as ``sqrt(t)``).

    :param dims: number of dimensions
    :param rho: lag-one correlation, in ``[0, 1)``
    """

    def __init__(self, dims: int, rho: float = 0.99) -> None:
        if not 0.0 <= rho < 1.0:
            raise ValueError(f"rho must be in [0, 1), got {rho}")
        super().__init__(dims)
        self.rho = rho
        self._value = np.zeros(dims)

    def _start(self) -> np.ndarray:
        self._value = self._rng.standard_normal(self.dims)
        return self._value.copy()

    def _advance(self) -> np.ndarray:
        innovation = self._rng.standard_normal(self.dims)
        self._value = self.rho * self._value + np.sqrt(1.0 - self.rho**2) * innovation
        return self._value.copy()


class Sines(DistractorProcess):
    """
    One oscillator per dimension: ``x_t[i] = sin(2 pi f[i] t + phi[i])``, ``t`` the agent steps since reset.

    At each reset ``phi[i] ~ U[0, 2 pi)`` and ``f[i] ~ U[min_frequency, max_frequency]`` (cycles per agent step) are
    drawn; the episode is then deterministic. The drawn values are in :attr:`phases` and :attr:`frequencies`.

    :param dims: number of dimensions
    :param min_frequency: lowest frequency, cycles per agent step
    :param max_frequency: highest frequency, cycles per agent step (at most 0.5, the Nyquist rate)
    """

    def __init__(self, dims: int, min_frequency: float = 0.01, max_frequency: float = 0.1) -> None:
        if not 0.0 < min_frequency <= max_frequency <= 0.5:
            raise ValueError(
                f"Need 0 < min_frequency <= max_frequency <= 0.5, got min_frequency={min_frequency}, "
                f"max_frequency={max_frequency}"
            )
        super().__init__(dims)
        self.min_frequency, self.max_frequency = min_frequency, max_frequency
        self.phases = np.zeros(dims)
        self.frequencies = np.zeros(dims)
        self._t = 0

    def _start(self) -> np.ndarray:
        self.phases = self._rng.uniform(0.0, 2.0 * np.pi, self.dims)
        self.frequencies = self._rng.uniform(self.min_frequency, self.max_frequency, self.dims)
        self._t = 0
        return self._value()

    def _advance(self) -> np.ndarray:
        self._t += 1
        return self._value()

    def _value(self) -> np.ndarray:
        return np.sin(2.0 * np.pi * self.frequencies * self._t + self.phases)


_PROCESSES: dict[str, type[DistractorProcess]] = {"gaussian": GaussianNoise, "random_walk": RandomWalk, "sine": Sines}


def check_distractor(distractor: str, dims: int) -> None:
    """
    Validate a distractor name and dimension count.

    :param distractor: one of :data:`DISTRACTOR_NAMES`
    :param dims: number of dimensions, a positive integer
    :raises TypeError: ``dims`` is not an integer
    :raises ValueError: unknown name, or ``dims < 1``
    """
    if distractor not in _PROCESSES:
        raise ValueError(f"distractor must be one of {DISTRACTOR_NAMES}, got {distractor!r}")
    if isinstance(dims, bool) or not isinstance(dims, int | np.integer):
        raise TypeError(f"distractor_dims must be an integer, got {dims!r}")
    if dims < 1:
        raise ValueError(f"distractor_dims must be a positive integer for distractor={distractor!r}, got {dims}")


class DistractorDims(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray], gym.utils.RecordConstructorArgs):
    """
    Append ``dims`` distractor dimensions to a flat float32 observation.

    The observation becomes ``[observation, distractor]``, shape ``(n + dims,)`` float32, with the distractor's names
    ``distractor[0]``, ... appended to :attr:`observation_names`. The distractor draws from the wrapped environment's
    ``np_random``, so ``reset(seed=s)`` (or the environment's own first seed) reproduces it; rewards, episode ends and
    ``info`` (``info["state"]`` included) are the wrapped environment's.

    :param env: environment with a 1-D float32 ``Box`` observation space
    :param dims: number of distractor dimensions
    :param distractor: ``"gaussian"``, ``"random_walk"`` or ``"sine"`` (see :mod:`sb3_dbd.envs.distractors`)
    """

    def __init__(self, env: gym.Env[np.ndarray, np.ndarray], dims: int, distractor: str = "gaussian") -> None:
        check_distractor(distractor, dims)
        space = env.observation_space
        if not (isinstance(space, spaces.Box) and len(space.shape) == 1 and space.dtype == np.float32):
            raise ValueError(f"DistractorDims needs a 1-D float32 Box observation space, got {space}")
        gym.utils.RecordConstructorArgs.__init__(self, dims=dims, distractor=distractor)
        gym.Wrapper.__init__(self, env)
        self.dims, self.distractor = dims, distractor
        self.process = _PROCESSES[distractor](dims)
        n = space.shape[0]
        self.observation_space = spaces.Box(
            np.concatenate([space.low, np.full(dims, -np.inf, np.float32)]),
            np.concatenate([space.high, np.full(dims, np.inf, np.float32)]),
            (n + dims,),
            np.float32,
        )
        try:
            names = tuple(env.get_wrapper_attr("observation_names"))
        except AttributeError:
            names = tuple(f"observation[{i}]" for i in range(n))
        self.observation_names = (*names, *(f"distractor[{i}]" for i in range(dims)))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        observation, info = self.env.reset(seed=seed, options=options)
        return self._append(observation, self.process.reset(self.np_random)), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        return self._append(observation, self.process.step()), reward, terminated, truncated, info

    @staticmethod
    def _append(observation: np.ndarray, extra: np.ndarray) -> np.ndarray:
        return np.concatenate([observation, extra.astype(np.float32)])
