import zipfile

import numpy as np
import pytest

from sb3_dbd.datasets import (
    BehaviourMixture,
    PairedDataset,
    cartpole_controller,
    collect_paired,
    parse_env_id,
)
from sb3_dbd.envs.dmc import DMCTask

N_STEPS, EPISODE_STEPS, SIZE = 60, 25, 64


@pytest.fixture(scope="module")
def paired() -> PairedDataset:
    return collect_paired(
        "cartpole-swingup",
        N_STEPS,
        seed=0,
        action_repeat=8,
        include_clean=True,
        include_state=True,
        max_episode_steps=EPISODE_STEPS,
    )


def test_shapes_and_dtypes(paired):
    assert len(paired) == N_STEPS
    assert paired.views == ("A", "B", "C", "clean")
    for images in paired.observations.values():
        assert images.dtype == np.uint8 and images.shape == (N_STEPS, SIZE, SIZE, 3)
    assert paired.agent_masks.dtype == bool and paired.agent_masks.shape == (N_STEPS, SIZE, SIZE)
    assert paired.states.dtype == np.float64 and paired.states.shape == (N_STEPS, 4)
    assert paired.state_names == ("qpos:slider", "qpos:hinge_1", "qvel:slider", "qvel:hinge_1")
    np.testing.assert_array_equal(paired.angle_columns, [False, True, False, False])  # the pole's hinge
    assert paired.actions.dtype == np.float32 and paired.actions.shape == (N_STEPS, 1)
    assert paired.rewards.dtype == np.float32 and paired.rewards.shape == (N_STEPS,)
    assert paired.env_id == "cartpole-swingup" and paired.action_repeat == 8 and paired.seed == 0


def test_episodes_follow_the_replay_layout(paired):
    # 1 first entry + 25 steps per episode: episodes start at 0, 26, 52.
    np.testing.assert_array_equal(np.flatnonzero(paired.is_first), [0, 26, 52])
    assert np.all(paired.actions[paired.is_first] == 0) and np.all(paired.rewards[paired.is_first] == 0)
    assert np.all(np.abs(paired.actions) <= 1)
    assert np.all(paired.rewards[~paired.is_first] >= 0) and paired.rewards.max() > 0
    np.testing.assert_array_equal(np.flatnonzero(paired.is_last), [25, 51, 59])
    # swingup starts with the pole hanging down
    assert np.all(np.cos(paired.states[paired.is_first, 1]) < -0.9)


def test_agent_pixels_identical_backgrounds_differ(paired):
    mask = paired.agent_masks
    assert mask.any(axis=(1, 2)).all()  # the agent is in view at every step
    views = paired.observations
    for view in ("B", "C", "clean"):
        np.testing.assert_array_equal(views[view][mask], views["A"][mask])
    for first, second in (("A", "B"), ("A", "C"), ("B", "C")):
        assert np.mean(views[first][~mask] != views[second][~mask]) > 0.5
    for view in ("A", "B", "C"):  # the background is a gray video frame, not the scene
        background = views[view][~mask]
        assert np.all(background[:, 0] == background[:, 1]) and np.all(background[:, 1] == background[:, 2])


def test_videos_per_view_and_episode(paired):
    for view in ("A", "B"):
        assert all(name.startswith("train/") for name in paired.videos[view])
    assert all(name.startswith("test/") for name in paired.videos["C"])
    assert np.all(paired.videos["A"] != paired.videos["B"])
    starts = np.flatnonzero(paired.is_first)
    for view in ("A", "B", "C"):  # one video per episode
        for start, end in zip(starts, [*starts[1:], N_STEPS], strict=True):
            assert len(set(paired.videos[view][start:end])) == 1


def test_same_seed_same_data_other_seed_other_data(paired):
    again = collect_paired("cartpole-swingup", 20, seed=0, action_repeat=8, max_episode_steps=EPISODE_STEPS)
    other = collect_paired("cartpole-swingup", 20, seed=1, action_repeat=8, max_episode_steps=EPISODE_STEPS)
    np.testing.assert_array_equal(again.states, paired.states[:20])
    np.testing.assert_array_equal(again.observations["C"], paired.observations["C"][:20])
    assert not np.array_equal(other.states, again.states)


def test_state_observations_are_the_state_ids_vector_of_the_same_physics(paired):
    vectors = paired.state_observations
    assert vectors.dtype == np.float32 and vectors.shape == (N_STEPS, 5)  # cart x, cos, sin of the pole, velocities
    states = paired.states
    expected = np.stack([states[:, 0], np.cos(states[:, 1]), np.sin(states[:, 1]), states[:, 2], states[:, 3]], axis=1)
    np.testing.assert_allclose(vectors, expected, atol=1e-6)
    without = collect_paired("cartpole-swingup", 3, seed=0, action_repeat=8)
    assert without.state_observations is None
    broken = PairedDataset(**{**vars(paired), "state_observations": vectors.astype(np.float64)})
    with pytest.raises(ValueError, match="state_observations must be float32"):
        broken.check()


def test_save_load_round_trip(paired, tmp_path):
    path = paired.save(tmp_path / "paired")
    assert path == tmp_path / "paired.npz" and path.is_file()
    assert list(tmp_path.iterdir()) == [path]  # one file, no temporary left behind
    with zipfile.ZipFile(path) as archive:
        assert all(info.compress_type == zipfile.ZIP_DEFLATED for info in archive.infolist())
    loaded = PairedDataset.load(path)
    assert loaded.views == paired.views and loaded.state_names == paired.state_names
    for view in paired.views:
        np.testing.assert_array_equal(loaded.observations[view], paired.observations[view])
        assert loaded.observations[view].dtype == np.uint8
    for view in paired.videos:
        np.testing.assert_array_equal(loaded.videos[view], paired.videos[view])
    for name in ("agent_masks", "states", "angle_columns", "actions", "rewards", "is_first", "state_observations"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(paired, name))
        assert getattr(loaded, name).dtype == getattr(paired, name).dtype
    assert (loaded.env_id, loaded.action_repeat, loaded.seed) == (paired.env_id, paired.action_repeat, paired.seed)


def test_load_errors(paired, tmp_path):
    with pytest.raises(FileNotFoundError, match="collect_paired"):
        PairedDataset.load(tmp_path / "missing.npz")
    path = paired.save(tmp_path / "paired.npz")
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"truncated\.npz is not a readable paired dataset"):
        PairedDataset.load(truncated)
    other = tmp_path / "other.npz"
    np.savez_compressed(other, x=np.zeros(3))
    with pytest.raises(ValueError, match="not a readable paired dataset"):
        PairedDataset.load(other)


def test_check_rejects_wrong_dtypes(paired):
    broken = PairedDataset(**{**vars(paired), "rewards": paired.rewards.astype(np.float64)})
    with pytest.raises(ValueError, match="rewards must be float32"):
        broken.check()
    without_c = PairedDataset(**{**vars(paired), "observations": {"A": paired.observations["A"]}})
    with pytest.raises(ValueError, match=r"lacks the views \['B', 'C'\]"):
        without_c.check()


def test_bad_arguments():
    with pytest.raises(ValueError, match="env_id must name"):
        collect_paired("cartpole", 10, seed=0, action_repeat=8)
    with pytest.raises(ValueError, match="n_steps must be an integer >= 2"):
        collect_paired("cartpole-swingup", 1, seed=0, action_repeat=8)
    with pytest.raises(ValueError, match="scripts cartpole only"):
        collect_paired("walker-walk", 10, seed=0, action_repeat=8)
    with pytest.raises(ValueError, match="policy must be"):
        collect_paired("cartpole-swingup", 10, seed=0, action_repeat=8, policy="greedy")
    with pytest.raises(ValueError, match="action_repeat"):
        collect_paired("cartpole-swingup", 10, seed=0, action_repeat=0)


def test_parse_env_id():
    assert parse_env_id("cartpole-swingup") == ("cartpole", "swingup")
    assert parse_env_id("sb3_dbd/cartpole-balance-video-test-v0") == ("cartpole", "balance")
    assert parse_env_id("sb3_dbd/cup-catch-v0") == ("cup", "catch")


def test_controller_by_hand():
    # Near upright: 20 sin θ + 3ω + x + 1.5ẋ.
    np.testing.assert_allclose(cartpole_controller(np.array([0.0, 0.01, 0.0, 0.0])), [20 * np.sin(0.01)])
    np.testing.assert_allclose(cartpole_controller(np.array([0.1, -0.01, 0.2, 0.0])), [-20 * np.sin(0.01) + 0.1 + 0.3])
    assert cartpole_controller(np.array([0.0, 0.3, 0.0, 0.0]))[0] == 1.0  # clipped
    # Hanging, ω = 1: E = ½·(0.1/3)·1 + 0.1·9.81·0.5·(−2) = −0.964333, sign(ω cos θ) = −1, u = k_E·0.964333.
    energy = 0.5 * (0.1 / 3) - 0.981
    np.testing.assert_allclose(
        cartpole_controller(np.array([0.0, np.pi, 0.0, 1.0]), energy_gain=0.5), [0.5 * -energy], rtol=1e-12
    )
    # Away from upright the cart is pulled back towards the centre: −k_x (x + ẋ).
    np.testing.assert_allclose(cartpole_controller(np.array([1.0, np.pi, 0.5, 0.0]), energy_gain=0.0), [-0.75])


def _run(policy, task: str, n_steps: int, seed: int = 0) -> tuple[np.ndarray, float]:
    env = DMCTask("cartpole", task, action_repeat=8, seed=seed)
    env.reset()
    rng = np.random.default_rng(seed)
    cosines, total = [], 0.0
    for _ in range(n_steps):
        state = env.state()
        cosines.append(np.cos(state[1]))
        result = env.step(policy(state, rng))
        total += result.reward
        if result.truncated:
            env.reset()
    return np.array(cosines), total


def test_controller_swings_up_and_balances():
    cosines, total = _run(lambda state, _rng: cartpole_controller(state), "swingup", 125)
    assert total > 400  # one full episode
    assert np.mean(cosines[60:] > 0.95) > 0.9  # up within half an episode, then held
    _, total = _run(lambda state, _rng: cartpole_controller(state), "balance", 125)
    assert total > 700


def test_mixture_covers_the_states():
    cosines, _ = _run(BehaviourMixture(cartpole_controller, 1), "swingup", 500)
    assert cosines.min() < -0.99 and cosines.max() > 0.99  # cos θ spans [-1, 1]
    assert np.mean(cosines > 0.95) > 0.1  # upright a good part of the time
    assert np.mean(cosines < -0.95) > 0.02  # and hanging
    assert np.mean(np.abs(cosines) < 0.5) > 0.05  # and on the way between
    random_cosines, _ = _run(BehaviourMixture(cartpole_controller, 1, random_fraction=1.0), "swingup", 500)
    assert np.mean(random_cosines > 0.95) < 0.05  # random actions alone seldom bring the pole up (0.46 above)


def test_mixture_segments():
    rng = np.random.default_rng(0)
    mixture = BehaviourMixture(lambda _state: np.array([0.5]), 1, random_fraction=0.5, segment_steps=10, noise_std=0.0)
    actions = np.array([mixture(np.zeros(4), rng)[0] for _ in range(5000)])
    scripted = actions == 0.5
    assert 0.4 < scripted.mean() < 0.6
    switches = np.count_nonzero(scripted[1:] != scripted[:-1])
    assert 150 < switches < 350  # segments of ~10 steps, half of the new segments change mode: ~250 switches


def test_mixture_bad_arguments():
    with pytest.raises(ValueError, match="random_fraction"):
        BehaviourMixture(cartpole_controller, 1, random_fraction=1.5)
    with pytest.raises(ValueError, match="segment_steps"):
        BehaviourMixture(cartpole_controller, 1, segment_steps=0.5)
    with pytest.raises(ValueError, match="noise_std"):
        BehaviourMixture(cartpole_controller, 1, noise_std=-1.0)
