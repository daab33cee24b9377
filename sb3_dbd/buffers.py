"""Replay buffer of fixed-length sequences for recurrent world models."""

import warnings
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize

from sb3_dbd.type_aliases import SequenceReplayBufferSamples

__all__ = ["SequenceReplayBuffer", "available_memory", "gather_windows", "terminations"]

#: The arrays of the storage, first axis time (one row per entry), second axis env.
STORAGE = ("observations", "actions", "rewards", "is_first", "is_terminal", "dones")


def available_memory() -> int | None:
    """
    Bytes of memory available to new allocations without swapping: psutil's figure where it is installed (SB3's
    ``ReplayBuffer`` uses it for the same check), else ``MemAvailable`` of ``/proc/meminfo`` (Linux).

    :return: The bytes, or ``None`` where neither is available.
    """
    try:
        import psutil
    except ImportError:
        psutil = None
    if psutil is not None:
        return int(psutil.virtual_memory().available)
    try:
        with open("/proc/meminfo") as file:
            for line in file:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def terminations(done: np.ndarray, infos: list[dict[str, Any]]) -> np.ndarray:
    """
    :param done: Episode ends (terminated or truncated), shape ``(n_envs,)``.
    :param infos: One info dict per env; ``TimeLimit.truncated`` marks a time-limit end.
    :return: The ends that are terminations, not time limits, shape ``(n_envs,)``.
    """
    timeouts = np.array([info.get("TimeLimit.truncated", False) for info in infos], dtype=bool)
    return np.asarray(done, dtype=bool) & ~timeouts


class SequenceReplayBuffer(ReplayBuffer):
    """
    Replay buffer that samples ``(batch_size, sequence_length)`` windows of consecutive steps.

    It has the constructor and ``add()`` signature of SB3's :class:`~stable_baselines3.common.buffers.ReplayBuffer`
    (so ``save_replay_buffer`` / ``load_replay_buffer`` and ``replay_buffer_class`` work), but stores data the
    way Dreamer does: one entry per *observation*, holding ``(o_t, a_{t-1}, r_{t-1}, is_first, is_terminal)``
    and ``dones`` (``o_t`` ended its episode: terminated or truncated).
    The first observation of an episode gets an entry with a zero action and reward and ``is_first=1``; every
    ``add()`` then appends the next observation (``infos[i]["terminal_observation"]`` at the end of an
    episode, which SB3 passes as ``next_obs``), so the last reward and the termination are kept and no
    observation is stored twice. Each env writes its own time-ordered stream of ``buffer_size // n_envs``
    entries (a ring); windows are drawn inside one stream and never cross its write position. Windows may
    span an episode boundary: ``is_first`` marks where the recurrent state must be reset. ``dones`` and
    :attr:`timeouts` have the layout of SB3's ``ReplayBuffer`` (``(buffer_size, n_envs)``), so code written against it
    finds them; ``timeouts`` is derived (``dones`` that are not terminations), not stored.

    Storage is allocated on the first ``add()`` (a buffer built only to load a model for evaluation costs
    nothing); construction warns when it would not fit in the available memory at capacity. Images stay uint8.
    ``add()`` refuses non-finite observations, actions and rewards, naming the env and the step. A pickled buffer
    (``save_replay_buffer``) holds only the rows written so far; unpickling restores the capacity and positions.

    :param buffer_size: Total number of entries (all env streams together).
    :param observation_space: Observation space.
    :param action_space: Action space (a ``Box``; actions are stored as given, scaled to ``[-1, 1]`` by SB3).
    :param device: PyTorch device of the sampled tensors.
    :param n_envs: Number of parallel environments (one stream each).
    :param optimize_memory_usage: Unused (this buffer never stores ``next_obs``); kept for SB3 compatibility.
    :param handle_timeout_termination: Read ``infos[i]["TimeLimit.truncated"]`` so that time-limit ends are
        not learned as terminations.
    :param sequence_length: Length ``T`` of the sampled windows.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    is_first: np.ndarray
    is_terminal: np.ndarray
    dones: np.ndarray

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        sequence_length: int = 50,
    ):
        if isinstance(observation_space, spaces.Dict):
            raise ValueError("SequenceReplayBuffer does not support Dict observation spaces; flatten them first")
        if sequence_length < 2:
            raise ValueError(f"`sequence_length` must be at least 2, got {sequence_length}")
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=n_envs)
        self.buffer_size = max(buffer_size // n_envs, 1)
        if self.buffer_size < sequence_length:
            raise ValueError(
                f"buffer_size={buffer_size} leaves {self.buffer_size} entries per env, fewer than "
                f"sequence_length={sequence_length}; use buffer_size >= sequence_length * n_envs"
            )
        self.sequence_length = sequence_length
        self.optimize_memory_usage = optimize_memory_usage
        self.handle_timeout_termination = handle_timeout_termination
        # Per-stream write position and fill flag (SB3's scalar `pos`/`full`, one per env).
        self.pos = np.zeros(n_envs, dtype=np.int64)
        self.full = np.zeros(n_envs, dtype=bool)
        # Whether each env is inside an episode (its last stored entry is not the end of an episode).
        self.episode_open = np.zeros(n_envs, dtype=bool)
        #: Number of ``add()`` calls so far (vectorised steps stored), to name the step of bad input.
        self.n_steps_added = 0
        self._allocated = False
        self._warn_if_too_large()

    def _warn_if_too_large(self) -> None:
        needed, available = self.capacity_nbytes, available_memory()
        if available is not None and needed > available:
            warnings.warn(
                f"The replay buffer needs {needed / 1e9:.2f} GB at its capacity of {self.buffer_size * self.n_envs} "
                f"entries, more than the {available / 1e9:.2f} GB of memory available: reduce buffer_size "
                f"(each entry holds {self.entry_nbytes} bytes) or the run will be killed when the buffer fills",
                stacklevel=3,
            )

    @property
    def entry_nbytes(self) -> int:
        """Bytes of one entry: observation (of the observation space's dtype), action, reward and three flags."""
        observation = int(np.prod(self.obs_shape)) * np.dtype(self.observation_space.dtype).itemsize
        return observation + 4 * self.action_dim + 4 + 3

    @property
    def capacity_nbytes(self) -> int:
        """Bytes of the storage once allocated (at capacity; allocation happens on the first ``add()``)."""
        return self.entry_nbytes * self.buffer_size * self.n_envs

    # ------------------------------------------------------------------ storage
    def _allocate(self, observation: np.ndarray) -> None:
        shape = (self.buffer_size, self.n_envs)
        self.observations = np.zeros((*shape, *self.obs_shape), dtype=observation.dtype)
        self.actions = np.zeros((*shape, self.action_dim), dtype=np.float32)
        self.rewards = np.zeros(shape, dtype=np.float32)
        self.is_first = np.zeros(shape, dtype=bool)
        self.is_terminal = np.zeros(shape, dtype=bool)
        self.dones = np.zeros(shape, dtype=bool)
        self._allocated = True

    @property
    def timeouts(self) -> np.ndarray:
        """
        The episode ends that are time limits, not terminations, shape ``(buffer_size, n_envs)`` as SB3's
        ``ReplayBuffer.timeouts``: ``dones & ~is_terminal`` (all False with ``handle_timeout_termination=False``,
        where every end is a termination). A new array, computed from the storage.
        """
        if not self._allocated:
            return np.zeros((self.buffer_size, self.n_envs), dtype=bool)
        return self.dones & ~self.is_terminal

    @property
    def nbytes(self) -> int:
        """Bytes of allocated storage (0 before the first ``add()``)."""
        if not self._allocated:
            return 0
        return sum(getattr(self, name).nbytes for name in STORAGE)

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict[str, Any]:
        """
        The attributes, with each storage array cut to its first ``max(stream_sizes())`` rows: the rows written so
        far. The cut is a view, which pickle (protocol 5) streams to the file without a copy.
        """
        state = self.__dict__.copy()
        if self._allocated:
            stored = int(self.stream_sizes().max())
            for name in STORAGE:
                state[name] = getattr(self, name)[:stored]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Restore the attributes, putting the stored rows back into arrays of the full capacity."""
        state.setdefault("n_steps_added", 0)  # pickled before the counter existed
        if state.get("_allocated") and "dones" not in state:  # pickled before episode ends were stored
            state["dones"] = _episode_ends(state)
        if state.get("_allocated"):
            for name in STORAGE:
                stored = state[name]
                if len(stored) < state["buffer_size"]:
                    full = np.zeros((state["buffer_size"], *stored.shape[1:]), dtype=stored.dtype)
                    full[: len(stored)] = stored
                    state[name] = full
        self.__dict__.update(state)

    def stream_sizes(self) -> np.ndarray:
        """:return: Number of stored entries of each env stream, shape ``(n_envs,)``."""
        return np.where(self.full, self.buffer_size, self.pos)

    def size(self) -> int:
        """:return: Total number of stored entries (observations), all streams together."""
        return int(self.stream_sizes().sum())

    def reset(self) -> None:
        self.pos[:] = 0
        self.full[:] = False
        self.episode_open[:] = False

    def start_new_episodes(self) -> None:
        """Declare that every env was reset: the next ``add()`` opens a new episode in each stream."""
        self.episode_open[:] = False

    def _write(
        self, env_indices: np.ndarray, obs: np.ndarray, action: np.ndarray, reward: np.ndarray, first: bool, terminal, done
    ):
        slots = self.pos[env_indices]
        self.observations[slots, env_indices] = obs
        self.actions[slots, env_indices] = action
        self.rewards[slots, env_indices] = reward
        self.is_first[slots, env_indices] = first
        self.is_terminal[slots, env_indices] = terminal
        self.dones[slots, env_indices] = done
        self.pos[env_indices] += 1
        wrapped = self.pos[env_indices] == self.buffer_size
        self.full[env_indices[wrapped]] = True
        self.pos[env_indices[wrapped]] = 0

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """
        Store one vectorised transition ``(o_t, a_t, r_t, o_{t+1})``.

        :param obs: ``o_t``, shape ``(n_envs, *obs_shape)``; written only where an episode starts.
        :param next_obs: ``o_{t+1}`` (the terminal observation where ``done``), shape ``(n_envs, *obs_shape)``.
        :param action: ``a_t`` scaled to ``[-1, 1]``, shape ``(n_envs, action_dim)``.
        :param reward: ``r_t``, shape ``(n_envs,)``.
        :param done: Episode ends (terminated or truncated), shape ``(n_envs,)``.
        :param infos: One info dict per env (``TimeLimit.truncated`` marks time-limit ends).
        """
        obs = np.asarray(obs).reshape((self.n_envs, *self.obs_shape))
        next_obs = np.asarray(next_obs).reshape((self.n_envs, *self.obs_shape))
        action = np.asarray(action, dtype=np.float32).reshape((self.n_envs, self.action_dim))
        reward = np.asarray(reward, dtype=np.float32).reshape(self.n_envs)
        done = np.asarray(done, dtype=bool).reshape(self.n_envs)
        starting = np.flatnonzero(~self.episode_open)
        everyone = np.arange(self.n_envs)
        for values, what, env_indices in (
            (reward, "reward", everyone),
            (action, "action", everyone),
            (next_obs, "next observation", everyone),
            (obs[starting], "first observation", starting),
        ):
            self._check_finite(values, what, env_indices)
        self.n_steps_added += 1
        if not self._allocated:
            self._allocate(obs)
        terminal = terminations(done, infos) if self.handle_timeout_termination else done

        if starting.size:
            zeros = np.zeros((starting.size, self.action_dim), dtype=np.float32)
            self._write(starting, obs[starting], zeros, np.zeros(starting.size, np.float32), True, False, False)
        self._write(everyone, next_obs, action, reward, False, terminal, done)
        self.episode_open = ~done

    def _check_finite(self, values: np.ndarray, what: str, env_indices: np.ndarray) -> None:
        """Raise naming the first env whose ``values`` (one row per env of ``env_indices``) hold NaN or inf."""
        if not np.issubdtype(values.dtype, np.floating) or values.size == 0:
            return  # integer images cannot be non-finite
        finite = np.isfinite(values.reshape(len(values), -1)).all(axis=1)
        if not finite.all():
            row = int(np.argmin(finite))
            example = values[row].flat[int(np.argmin(np.isfinite(values[row]).ravel()))]
            raise ValueError(
                f"Non-finite {what} ({example}) from env {int(env_indices[row])} at step {self.n_steps_added + 1} "
                "(counted in add() calls to the replay buffer); nothing of this step was stored. Fix the env, or wrap "
                "it so that its observations and rewards are finite, before training on it."
            )

    # ------------------------------------------------------------------ sampling
    def check_compatible(
        self, observation_space: spaces.Space, action_space: spaces.Space, n_envs: int, sequence_length: int, where: Any
    ) -> None:
        """
        Raise a ``ValueError`` unless this buffer (e.g. one just loaded from ``where``) can feed a model with these
        spaces, this number of envs and windows of ``sequence_length`` entries.
        """
        wanted = (observation_space.shape, np.dtype(observation_space.dtype), action_space.shape, n_envs)
        held = (self.observation_space.shape, np.dtype(self.observation_space.dtype), self.action_space.shape, self.n_envs)
        if held != wanted:
            raise ValueError(
                f"The replay buffer in {where} holds observations of shape {held[0]} ({held[1]}) and actions of shape "
                f"{held[2]} from {held[3]} env(s); this model has observations of shape {wanted[0]} ({wanted[1]}) "
                f"and actions of shape {wanted[2]} from {wanted[3]} env(s). Load it into a model made with the env it "
                "was collected on."
            )
        if self.buffer_size < sequence_length:
            raise ValueError(
                f"The replay buffer in {where} holds {self.buffer_size} entries per env, fewer than this model's "
                f"sequence_length={sequence_length}"
            )

    def window_indices(self, batch_size: int, sequence_length: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """
        Draw windows uniformly among all windows that lie inside one stream, behind its write position.

        :param batch_size: Number of windows ``B``.
        :param sequence_length: Window length ``T`` (default: the buffer's ``sequence_length``).
        :return: ``(time_indices, env_indices)``, shapes ``(B, T)`` and ``(B, 1)``, to index the storage.
        """
        length = self.sequence_length if sequence_length is None else sequence_length
        sizes = self.stream_sizes()
        n_windows = np.maximum(sizes - length + 1, 0)
        if n_windows.sum() == 0:
            raise ValueError(
                f"Cannot sample sequences of length {length}: the longest env stream holds {sizes.max()} entries. "
                "Collect more steps before training (learning_starts >= sequence_length * n_envs is enough)."
            )
        flat = np.random.randint(0, n_windows.sum(), size=batch_size)
        cumulative = np.cumsum(n_windows)
        env_indices = np.searchsorted(cumulative, flat, side="right")
        offsets = flat - (cumulative[env_indices] - n_windows[env_indices])
        oldest = np.where(self.full[env_indices], self.pos[env_indices], 0)
        time_indices = (oldest[:, None] + offsets[:, None] + np.arange(length)[None, :]) % self.buffer_size
        return time_indices, env_indices[:, None]

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> SequenceReplayBufferSamples:  # type: ignore[override]
        """
        :param batch_size: Number of windows.
        :param env: Optional ``VecNormalize`` to normalise observations and rewards with.
        :return: A :class:`SequenceReplayBufferSamples` of ``(batch_size, sequence_length)`` windows.
        """
        time_indices, env_indices = self.window_indices(batch_size)
        return self._get_samples((time_indices, env_indices), env=env)

    def _get_samples(  # type: ignore[override]
        self, batch_inds: tuple[np.ndarray, np.ndarray], env: VecNormalize | None = None
    ) -> SequenceReplayBufferSamples:
        time_indices, env_indices = batch_inds
        if env is None:
            observations = self._to_device(self.observations, time_indices, env_indices)
            rewards = self._to_device(self.rewards, time_indices, env_indices)
        else:  # normalised on the host, then copied
            observations = self._normalize_obs(gather_windows(self.observations, time_indices, env_indices), env)
            rewards = self._normalize_reward(gather_windows(self.rewards, time_indices, env_indices), env)
            observations, rewards = self.to_torch(observations), self.to_torch(rewards.astype(np.float32))
        return SequenceReplayBufferSamples(
            observations=observations,  # [B, T, *obs_shape]
            actions=self._to_device(self.actions, time_indices, env_indices),
            rewards=rewards,  # [B, T]
            is_first=self._to_device(self.is_first, time_indices, env_indices).float(),
            is_terminal=self._to_device(self.is_terminal, time_indices, env_indices).float(),
        )

    def _to_device(self, storage: np.ndarray, time_indices: np.ndarray, env_indices: np.ndarray) -> th.Tensor:
        """
        The windows ``storage[time_indices, env_indices]`` on the buffer's device. For a CUDA device they are gathered
        straight into pinned host memory and copied asynchronously (``non_blocking``), so sampling neither waits for
        the GPU's queued work nor stages the copy through pageable memory.
        """
        if self.device.type != "cuda":
            return th.as_tensor(gather_windows(storage, time_indices, env_indices), device=self.device)
        shape = (*time_indices.shape, *storage.shape[2:])
        staging = th.empty(shape, dtype=th.from_numpy(storage[:0]).dtype, pin_memory=True)
        gather_windows(storage, time_indices, env_indices, out=staging.numpy())
        # PyTorch's pinned-memory allocator reuses `staging` only once this copy has completed.
        return staging.to(self.device, non_blocking=True)


def _episode_ends(state: dict[str, Any]) -> np.ndarray:
    """
    ``dones`` of a buffer pickled before they were stored (its rows as pickled): an entry ended its episode where
    the next entry of its stream opens one, and the newest entry of a stream where its episode was closed.
    """
    is_first, capacity = state["is_first"], state["buffer_size"]
    dones = np.roll(is_first, -1, axis=0)  # the next entry of each row (the ring's first after its last)
    for env in range(is_first.shape[1]):
        size = capacity if state["full"][env] else int(state["pos"][env])
        dones[size:, env] = False  # not written
        if size:
            dones[(state["pos"][env] - 1) % capacity, env] = not state["episode_open"][env]
    return dones


def gather_windows(
    storage: np.ndarray, time_indices: np.ndarray, env_indices: np.ndarray, out: np.ndarray | None = None
) -> np.ndarray:
    """
    ``storage[time_indices, env_indices]`` in one pass, written into ``out`` when it is given.

    :param storage: A storage array, shape ``(buffer_size, n_envs, *item_shape)``.
    :param time_indices: Rows of each window, shape ``(B, T)``.
    :param env_indices: Stream of each window, shape ``(B, 1)``.
    :param out: Array of shape ``(B, T, *item_shape)`` and the storage's dtype to write into, or ``None``.
    :return: The windows, shape ``(B, T, *item_shape)`` (``out`` when given).
    """
    rows = storage.reshape(-1, *storage.shape[2:])  # a view: entry (t, e) is row t * n_envs + e
    return np.take(rows, time_indices * storage.shape[1] + env_indices, axis=0, out=out)
