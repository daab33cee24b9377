import pickle

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_dbd.buffers import SequenceReplayBuffer, gather_windows

OBS_SPACE = spaces.Box(-np.inf, np.inf, (1,), np.float32)
ACTION_SPACE = spaces.Box(-1, 1, (1,), np.float32)


def make_buffer(buffer_size=20, n_envs=1, sequence_length=3, **kwargs):
    return SequenceReplayBuffer(buffer_size, OBS_SPACE, ACTION_SPACE, "cpu", n_envs, sequence_length=sequence_length, **kwargs)


def run_episodes(buffer, lengths, truncated=False):
    """Add episodes of the given lengths to a 1-env buffer; observation value = 100·episode + step."""
    for episode, length in enumerate(lengths):
        for step in range(length):
            done = step == length - 1
            infos = [{"TimeLimit.truncated": truncated and done}]
            obs, next_obs = [[100 * episode + step]], [[100 * episode + step + 1]]
            buffer.add(obs, next_obs, [[0.1 * step]], [float(step)], [done], infos)


def test_layout_stores_each_observation_once_with_first_and_terminal_flags():
    buffer = make_buffer()
    run_episodes(buffer, [3, 2])
    n = buffer.size()
    assert n == 3 + 1 + 2 + 1  # one extra entry per episode: its first observation
    np.testing.assert_array_equal(buffer.observations[:n, 0, 0], [0, 1, 2, 3, 100, 101, 102])
    np.testing.assert_allclose(buffer.actions[:n, 0, 0], [0, 0.0, 0.1, 0.2, 0, 0.0, 0.1])
    np.testing.assert_array_equal(buffer.rewards[:n, 0], [0, 0, 1, 2, 0, 0, 1])
    np.testing.assert_array_equal(buffer.is_first[:n, 0], [1, 0, 0, 0, 1, 0, 0])
    # the final observation (SB3's terminal_observation) is stored and flagged terminal
    np.testing.assert_array_equal(buffer.is_terminal[:n, 0], [0, 0, 0, 1, 0, 0, 1])


def test_time_limit_ends_are_not_terminal():
    buffer = make_buffer()
    run_episodes(buffer, [3], truncated=True)
    assert not buffer.is_terminal[: buffer.size(), 0].any()
    assert not buffer.episode_open[0]


def test_dones_and_timeouts_have_sb3_layout_and_mark_the_last_entry_of_each_episode():
    buffer = make_buffer(n_envs=2)
    for step in range(5):  # env 0: episodes of 2 steps (terminated, then truncated at step 3); env 1 never ends
        done = [step in (1, 3), False]
        infos = [{"TimeLimit.truncated": step == 3}, {}]
        buffer.add([[step], [step]], [[step + 1], [step + 1]], [[0.0], [0.0]], [0.0, 0.0], done, infos)
    assert buffer.dones.shape == buffer.timeouts.shape == (10, 2) and buffer.dones.dtype == bool
    # env 0's entries: first, o1, o2 (terminated), first, o3, o4 (truncated), first, o5
    np.testing.assert_array_equal(buffer.dones[:8, 0], [0, 0, 1, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(buffer.timeouts[:8, 0], [0, 0, 0, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(buffer.is_terminal[:8, 0], [0, 0, 1, 0, 0, 0, 0, 0])
    assert not buffer.dones[:, 1].any() and not buffer.timeouts.any(axis=0)[1]
    assert not make_buffer(handle_timeout_termination=False).timeouts.any()  # before any add(), too


def test_a_buffer_pickled_without_dones_gets_them_from_its_episode_starts():
    buffer = make_buffer(buffer_size=8)
    run_episodes(buffer, [3, 2, 2])  # 10 entries in a ring of 8: the newest episode closed
    buffer.add([[300]], [[301]], [[0.0]], [0.0], [False], [{}])  # then one left open
    state = buffer.__getstate__()
    del state["dones"]
    old = SequenceReplayBuffer.__new__(SequenceReplayBuffer)
    old.__setstate__(state)
    np.testing.assert_array_equal(old.dones, buffer.dones)
    buffer.add([[301]], [[302]], [[0.0]], [0.0], [True], [{}])
    state = buffer.__getstate__()
    del state["dones"]
    old.__setstate__(state)
    np.testing.assert_array_equal(old.dones, buffer.dones)


def test_samples_have_sequence_shapes_and_dtypes():
    image_space = spaces.Box(0, 255, (3, 8, 8), np.uint8)
    buffer = SequenceReplayBuffer(100, image_space, ACTION_SPACE, "cpu", 2, sequence_length=5)
    for step in range(30):
        obs = np.full((2, 3, 8, 8), step, np.uint8)
        buffer.add(obs, obs + 1, np.zeros((2, 1)), np.zeros(2), np.array([step % 7 == 6, False]), [{}, {}])
    batch = buffer.sample(6)
    assert batch.observations.shape == (6, 5, 3, 8, 8) and batch.observations.dtype.is_floating_point is False
    assert batch.actions.shape == (6, 5, 1)
    assert batch.rewards.shape == batch.is_first.shape == batch.is_terminal.shape == (6, 5)


def assert_windows_are_contiguous(values, is_first):
    """Inside a window values grow by 1 except where a new episode starts (value jumps to a new hundred)."""
    steps = np.diff(values, axis=1)
    new_episode = is_first[:, 1:].astype(bool)
    assert np.all(steps[~new_episode] == 1), "a window skips entries or crosses the write position"
    assert np.all(values[:, 1:][new_episode] % 100 == 0)
    assert np.all(steps[new_episode] > 0), "a window wraps around from the newest to the oldest entry"


@pytest.mark.parametrize("lengths", [[5, 4, 6], [7] * 9, [3, 11, 2, 9, 4, 8, 6]])
def test_windows_never_cross_the_write_position_and_mark_every_episode_start(lengths):
    np.random.seed(0)
    buffer = make_buffer(buffer_size=20, sequence_length=6)
    run_episodes(buffer, lengths)
    time_indices, env_indices = buffer.window_indices(500)
    values = buffer.observations[time_indices, env_indices][..., 0]
    is_first = buffer.is_first[time_indices, env_indices]
    assert_windows_are_contiguous(values, is_first)
    # every stored episode start is flagged
    stored = buffer.observations[:, 0, 0][: buffer.size()]
    flags = buffer.is_first[: buffer.size(), 0]
    np.testing.assert_array_equal(flags, stored % 100 == 0)


def test_full_ring_samples_every_valid_window_and_only_those():
    np.random.seed(1)
    buffer = make_buffer(buffer_size=10, sequence_length=4)
    run_episodes(buffer, [6, 6])  # 14 entries in a ring of 10: the 4 oldest were overwritten
    assert buffer.full[0] and buffer.size() == 10
    starts = buffer.window_indices(2000)[0][:, 0]
    oldest = buffer.pos[0]
    offsets = (starts - oldest) % buffer.buffer_size
    assert set(offsets.tolist()) == set(range(10 - 4 + 1))


def test_env_streams_are_separate():
    np.random.seed(2)
    buffer = make_buffer(buffer_size=40, n_envs=2, sequence_length=4)
    for step in range(12):
        obs = np.array([[step], [1000 + step]], np.float32)
        done = np.array([step % 4 == 3, step % 6 == 5])
        buffer.add(obs, obs + 1, np.zeros((2, 1)), np.zeros(2), done, [{}, {}])
    time_indices, env_indices = buffer.window_indices(300)
    values = buffer.observations[time_indices, env_indices][..., 0]
    assert np.all((values < 1000).all(axis=1) | (values >= 1000).all(axis=1))
    # env 0 ends an episode every 4 steps, env 1 every 6: 3 and 2 extra first entries
    np.testing.assert_array_equal(buffer.stream_sizes(), [12 + 3, 12 + 2])


def test_gather_windows_is_fancy_indexing_and_writes_into_out():
    # entry (t, e) holds 10·t + e, so every gathered value names the row and stream it came from
    storage = (10 * np.arange(6)[:, None] + np.arange(3)[None, :]).astype(np.float32)[..., None, None].repeat(2, axis=3)
    time_indices, env_indices = np.array([[0, 1, 2], [3, 4, 5]]), np.array([[2], [0]])
    windows = gather_windows(storage, time_indices, env_indices)
    np.testing.assert_array_equal(windows[..., 0, 0], [[2, 12, 22], [30, 40, 50]])
    np.testing.assert_array_equal(windows, storage[time_indices, env_indices])
    out = np.empty((2, 3, 1, 2), np.float32)
    assert gather_windows(storage, time_indices, env_indices, out=out) is out
    np.testing.assert_array_equal(out, windows)


def test_samples_equal_the_stored_windows():
    np.random.seed(3)
    buffer = make_buffer(buffer_size=40, n_envs=2, sequence_length=4)
    for step in range(15):
        obs = np.array([[step], [1000 + step]], np.float32)
        buffer.add(obs, obs + 1, np.full((2, 1), 0.01 * step), np.array([step, -step]), np.array([step == 7, False]), [{}, {}])
    state = np.random.get_state()
    time_indices, env_indices = buffer.window_indices(8)
    np.random.set_state(state)
    batch = buffer.sample(8)
    for name in ("observations", "actions", "rewards", "is_first", "is_terminal"):
        expected = getattr(buffer, name)[time_indices, env_indices].astype(np.float32)
        np.testing.assert_array_equal(getattr(batch, name).numpy().astype(np.float32), expected, err_msg=name)


def test_samples_are_normalised_by_a_vec_normalize_env():
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    np.random.seed(4)
    env = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), clip_obs=100.0, clip_reward=100.0)
    env.obs_rms.mean, env.obs_rms.var = np.array([1.0, 2.0, 3.0]), np.array([4.0, 4.0, 4.0])
    env.ret_rms.var = np.array(16.0)
    space = spaces.Box(-np.inf, np.inf, (3,), np.float32)
    buffer = SequenceReplayBuffer(20, space, ACTION_SPACE, "cpu", sequence_length=3)
    for step in range(8):
        obs = np.full((1, 3), step, np.float32)
        buffer.add(obs, obs + 1, np.zeros((1, 1)), np.array([2.0 * step]), np.array([False]), [{}])
    state = np.random.get_state()
    time_indices, env_indices = buffer.window_indices(4)
    np.random.set_state(state)
    batch = buffer.sample(4, env=env)
    stored_obs, stored_rewards = buffer.observations[time_indices, env_indices], buffer.rewards[time_indices, env_indices]
    np.testing.assert_allclose(batch.observations.numpy(), (stored_obs - [1.0, 2.0, 3.0]) / np.sqrt(4.0 + 1e-8), rtol=1e-6)
    np.testing.assert_allclose(batch.rewards.numpy(), stored_rewards / np.sqrt(16.0 + 1e-8), rtol=1e-6)
    assert batch.rewards.dtype == th.float32


def test_storage_is_lazy_and_about_one_observation_per_step():
    image_space = spaces.Box(0, 255, (3, 64, 64), np.uint8)
    buffer = SequenceReplayBuffer(1000, image_space, ACTION_SPACE, "cpu", 1, sequence_length=50)
    assert buffer.nbytes == 0
    obs = np.zeros((1, 3, 64, 64), np.uint8)
    buffer.add(obs, obs, np.zeros((1, 1)), np.zeros(1), np.zeros(1, bool), [{}])
    per_entry = buffer.nbytes / buffer.buffer_size
    assert per_entry <= 1.05 * 64 * 64 * 3


def test_sampling_too_early_explains_what_to_do():
    buffer = make_buffer(sequence_length=6)
    run_episodes(buffer, [3])
    with pytest.raises(ValueError, match="longest env stream holds 4 entries"):
        buffer.sample(2)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="sequence_length"):
        make_buffer(buffer_size=4, sequence_length=5)
    with pytest.raises(ValueError, match="Dict"):
        SequenceReplayBuffer(10, spaces.Dict({"a": OBS_SPACE}), ACTION_SPACE, sequence_length=2)


def test_pickle_round_trip_keeps_data_and_episode_state():
    buffer = make_buffer()
    run_episodes(buffer, [3, 2])
    buffer.add([[200]], [[201]], [[0.5]], [1.0], [False], [{}])  # episode left open
    restored = pickle.loads(pickle.dumps(buffer))
    np.testing.assert_array_equal(restored.observations, buffer.observations)
    np.testing.assert_array_equal(restored.pos, buffer.pos)
    assert restored.episode_open[0]
    restored.start_new_episodes()
    restored.add([[300]], [[301]], [[0.0]], [0.0], [False], [{}])
    assert restored.is_first[restored.pos[0] - 2, 0]
