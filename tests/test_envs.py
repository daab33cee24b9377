import hashlib
import os
import subprocess
import sys
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import pytest
from dm_control import suite
from stable_baselines3.common.env_checker import check_env

import sb3_dbd  # noqa: F401  (registers the ids)
from sb3_dbd.envs import (
    CACHE_DIR_ENV,
    ENV_IDS,
    TASKS,
    VIDEO_DIR_ENV,
    BuiltinVideoSource,
    FolderVideoSource,
    make_dmc_env,
    make_video_source,
)
from sb3_dbd.envs.compositing import VideoBackground, composite

SIZE = 48  # small renders keep the tests fast (SB3 CnnPolicy needs at least 36x36)


@pytest.fixture(autouse=True)
def _isolated_video_settings(monkeypatch, tmp_path):
    """No user video folder, and a cache inside the test's tmp dir."""
    monkeypatch.delenv(VIDEO_DIR_ENV, raising=False)
    monkeypatch.setenv(CACHE_DIR_ENV, str(tmp_path / "cache"))


def write_clip(path: Path, values, size=(40, 30), fourcc="mp4v") -> None:
    """A clip of uniform frames whose gray levels are ``values``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 25, size)
    assert writer.isOpened()
    for value in values:
        writer.write(np.full((size[1], size[0], 3), value, dtype=np.uint8))
    writer.release()


@pytest.fixture
def video_root(tmp_path) -> Path:
    """A Kinetics-style folder with two train categories and one test category (names with spaces or underscores)."""
    root = tmp_path / "kinetics"
    write_clip(root / "arranging_flowers" / "a.mp4", range(0, 100, 10))
    write_clip(root / "arranging_flowers" / "b.avi", range(5, 100, 10), fourcc="MJPG")
    write_clip(root / "blowing glass" / "c.mp4", [200] * 12)
    write_clip(root / "brush painting" / "d.mp4", [77] * 8)
    (root / "brush painting" / "notes.txt").write_text("not a video")
    return root


def frames_of(env, actions):
    observations, rewards, states = [], [], []
    observation, info = env.reset(seed=3)
    observations.append(observation)
    states.append(info["state"])
    for action in actions:
        observation, reward, _, _, info = env.step(action)
        observations.append(observation)
        rewards.append(reward)
        states.append(info["state"])
    return np.array(observations), np.array(rewards), np.array(states)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_check_env(env_id):
    env = gym.make(env_id, size=SIZE)
    try:
        check_env(env, warn=True)
        assert env.observation_space == gym.spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8)
    finally:
        env.close()


def test_ids_cover_tasks_and_variants():
    assert len(ENV_IDS) == 3 * len(TASKS) >= 21
    for name in (
        "cartpole-swingup",
        "cartpole-balance",
        "walker-walk",
        "cheetah-run",
        "finger-spin",
        "reacher-easy",
        "cup-catch",
    ):
        for variant in ("", "-video-train", "-video-test"):
            assert f"sb3_dbd/{name}{variant}-v0" in ENV_IDS
    spec = gym.spec("sb3_dbd/cartpole-swingup-video-test-v0")
    assert spec.kwargs == {"domain": "cartpole", "task": "swingup", "distractor": "video", "split": "test"}


def test_spaces_and_state_for_cartpole():
    env = make_dmc_env("cartpole", "swingup", size=SIZE, seed=0)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    observation, info = env.reset()
    assert observation.shape == (SIZE, SIZE, 3) and observation.dtype == np.uint8
    for _ in range(5):
        _, _, _, _, info = env.step(np.array([0.7], dtype=np.float32))
    named = env.physics.named.data
    expected = np.concatenate([named.qpos["slider"], named.qpos["hinge_1"], named.qvel["slider"], named.qvel["hinge_1"]])
    assert info["state"].shape == (4,) and info["state"].dtype == np.float64
    np.testing.assert_array_equal(info["state"], expected)  # cart position, pole angle, cart velocity, pole angular velocity
    assert env.state_names == ("qpos:slider", "qpos:hinge_1", "qvel:slider", "qvel:hinge_1")
    env.close()


def test_reward_summed_over_repeat_and_same_physics_as_dm_control():
    actions = np.random.default_rng(0).uniform(-1, 1, (20, 1)).astype(np.float32)
    env = make_dmc_env("cartpole", "swingup", size=SIZE, action_repeat=3)
    _, rewards, states = frames_of(env, actions)
    env.close()
    reference = suite.load("cartpole", "swingup", task_kwargs={"random": 3})
    reference.reset()
    for action, reward, state in zip(actions, rewards, states[1:], strict=True):
        expected = sum(reference.step(action).reward for _ in range(3))
        assert reward == pytest.approx(expected, abs=1e-12)
        np.testing.assert_array_equal(state, reference.physics.get_state())


@pytest.mark.parametrize("action_repeat", [2, 4])
def test_truncation_after_1000_environment_steps(action_repeat):
    env = make_dmc_env("cartpole", "balance", size=16, action_repeat=action_repeat)
    env.reset(seed=0)
    n_agent_steps = 1000 // action_repeat
    zero = np.zeros(1, dtype=np.float32)
    for _ in range(n_agent_steps - 1):
        _, _, terminated, truncated, _ = env.step(zero)
        assert not terminated and not truncated
    _, _, terminated, truncated, _ = env.step(zero)
    assert truncated and not terminated
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(zero)
    env.close()


def test_seeding_reproduces_episodes_including_backgrounds():
    actions = np.random.default_rng(1).uniform(-1, 1, (15, 1)).astype(np.float32)
    envs = [make_dmc_env("cartpole", "swingup", distractor="video", size=SIZE, frame_budget=2000) for _ in range(2)]
    first, second = (frames_of(env, actions) for env in envs)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a, b)
    again = frames_of(envs[0], actions)  # reset(seed=...) on a used env gives the same episode
    np.testing.assert_array_equal(again[0], first[0])
    other, _ = envs[1].reset(seed=4)
    assert not np.array_equal(other, first[0][0])
    for env in envs:
        env.close()


def test_seed_argument_seeds_the_first_reset():
    observations = []
    for _ in range(2):
        env = make_dmc_env("cartpole", "swingup", distractor="video", size=SIZE, seed=11, frame_budget=2000)
        observations.append(env.reset()[0])
        env.close()
    np.testing.assert_array_equal(*observations)


@pytest.mark.parametrize(("domain", "task"), TASKS)
def test_mask_keeps_every_agent_pixel_and_replaces_the_rest(domain, task):
    clean = make_dmc_env(domain, task, size=SIZE)
    distracted = make_dmc_env(domain, task, distractor="video", size=SIZE, frame_budget=1000)
    clean.reset(seed=0)
    distracted.reset(seed=0)
    action = np.full(clean.action_space.shape, 0.5, dtype=np.float32)
    for _ in range(3):
        clean_observation, *_ = clean.step(action)
        observation, _, _, _, info = distracted.step(action)
    assert info["state"].shape == (len(distracted.state_names),)
    mask = distracted.agent_mask()
    assert 0 < mask.sum() < mask.size
    np.testing.assert_array_equal(observation[mask], clean_observation[mask])
    background = distracted.background.frame()
    np.testing.assert_array_equal(observation[~mask], np.repeat(background[~mask][:, None], 3, axis=1))
    clean.close()
    distracted.close()


def test_cartpole_mask_contents():
    env = make_dmc_env("cartpole", "swingup", distractor="video", size=SIZE, frame_budget=1000)
    assert set(env._agent_mask.names["geom"]) == {"cart", "pole_1"}  # floor and rails are background
    reacher = make_dmc_env("reacher", "easy", distractor="video", size=SIZE, frame_budget=1000)
    assert {"target", "root", "arm", "hand", "finger"} == set(reacher._agent_mask.names["geom"])
    env.close()
    reacher.close()


def test_colour_background_and_render():
    env = make_dmc_env(
        "cartpole",
        "swingup",
        distractor="video",
        size=SIZE,
        grayscale_background=False,
        render_mode="rgb_array",
        render_size=48,
    )
    observation, _ = env.reset(seed=0)
    mask = env.agent_mask()
    np.testing.assert_array_equal(observation[~mask], env.background.frame()[~mask])
    frame = env.render()
    assert frame.shape == (48, 48, 3) and frame.dtype == np.uint8
    env.close()
    env.close()  # closing twice is fine
    quiet = make_dmc_env("cartpole", "swingup", size=SIZE)
    quiet.reset(seed=0)
    with pytest.warns(UserWarning, match="without a render_mode"):
        assert quiet.render() is None
    quiet.close()


def test_composite_and_background_playback():
    foreground = np.full((4, 4, 3), 9, dtype=np.uint8)
    mask = np.zeros((4, 4), dtype=bool)
    mask[1, 2] = True
    out = composite(foreground, mask, np.full((4, 4), 3, dtype=np.uint8))
    assert out.shape == (4, 4, 3) and out[1, 2].tolist() == [9, 9, 9] and out[0, 0].tolist() == [3, 3, 3]
    with pytest.raises(ValueError, match="differ in size"):
        composite(foreground, mask, np.zeros((5, 5), dtype=np.uint8))
    source = BuiltinVideoSource("train", size=8, frame_budget=25, frames_per_video=10)
    player = VideoBackground(source)
    player.reset(np.random.default_rng(0))
    video, start = source.video(player.video_index), player.position
    for step in range(1, 2 * len(video) + 1):  # one frame per step, looping
        player.advance()
        np.testing.assert_array_equal(player.frame(), video[(start + step) % len(video)])


def test_builtin_train_and_test_share_no_frames():
    hashes = {}
    for split in ("train", "test"):
        source = BuiltinVideoSource(split, size=SIZE, frame_budget=9 * 30, frames_per_video=30)
        assert len(source) == 9 and all(name.startswith(f"{split}/") for name in source.names)
        hashes[split] = {hashlib.sha1(frame.tobytes()).hexdigest() for frame in source.iter_frames()}
        assert len(hashes[split]) > 200  # frames move
    assert not hashes["train"] & hashes["test"]
    colour = BuiltinVideoSource("test", size=SIZE, grayscale=False, frame_budget=10)
    assert colour.video(0).shape == (10, SIZE, SIZE, 3)


def test_folder_source_loads_cv2_videos(video_root, tmp_path):
    train = FolderVideoSource(
        video_root,
        ["arranging flowers", "blowing glass"],
        size=8,
        frame_budget=30,
        cache_dir=tmp_path / "c",
        progress_bar=False,
    )
    assert train.n_frames == 27  # 15 per category: 10 + 5 frames of arranging flowers, the 12 of blowing glass
    assert set(train.names) == {"arranging_flowers/a.mp4", "arranging_flowers/b.avi", "blowing glass/c.mp4"}
    glass = train.video(train.names.index("blowing glass/c.mp4"))
    assert glass.shape == (12, 8, 8) and abs(float(glass.mean()) - 200) < 4
    colour = FolderVideoSource(video_root, ["brush painting"], size=8, grayscale=False, cache_dir=tmp_path / "c")
    assert colour.video(0).shape == (8, 8, 8, 3)


def test_folder_train_and_test_share_no_clip_or_frame(video_root, tmp_path):
    kwargs = dict(video_dir=video_root, size=8, frame_budget=40, cache_dir=tmp_path / "c", progress_bar=False)
    categories = dict(train_categories=["arranging flowers", "blowing glass"], test_categories=["brush painting"])
    train, test = (make_video_source(split, **kwargs, **categories) for split in ("train", "test"))
    assert not set(train.names) & set(test.names)
    hashes = [{hashlib.sha1(frame.tobytes()).hexdigest() for frame in source.iter_frames()} for source in (train, test)]
    assert not hashes[0] & hashes[1]


def test_env_uses_folder_from_argument_or_environment_variable(video_root, monkeypatch):
    env = make_dmc_env(
        "cartpole",
        "swingup",
        distractor="video",
        split="test",
        size=8,
        video_dir=video_root,
        test_categories=["brush painting"],
    )
    _, info = env.reset(seed=0)
    assert info["background_video"] == "brush painting/d.mp4"
    env.close()
    monkeypatch.setenv(VIDEO_DIR_ENV, str(video_root))
    env = gym.make(
        "sb3_dbd/cartpole-swingup-video-train-v0",
        size=8,
        train_categories=["arranging flowers", "blowing glass"],
        frame_budget=20,
        progress_bar=False,
    )
    _, info = env.reset(seed=0)
    assert info["background_video"].split("/")[0] in {"arranging_flowers", "blowing glass"}
    env.close()


def test_cache_reused_when_valid_and_rebuilt_when_a_clip_changes(video_root, tmp_path):
    kwargs = dict(size=8, frame_budget=16, cache_dir=tmp_path / "c", progress_bar=False)
    first = FolderVideoSource(video_root, ["blowing glass"], **kwargs)
    assert not first.from_cache and first.cache_path.exists()
    second = FolderVideoSource(video_root, ["blowing glass"], **kwargs)
    assert second.from_cache
    np.testing.assert_array_equal(first.video(0), second.video(0))
    write_clip(video_root / "blowing glass" / "c.mp4", [20] * 9)  # rewritten clip
    with pytest.warns(UserWarning, match="out of date.*blowing glass/c.mp4"):
        third = FolderVideoSource(video_root, ["blowing glass"], **kwargs)
    assert not third.from_cache and third.video(0).shape[0] == 9 and abs(float(third.video(0).mean()) - 20) < 4
    assert FolderVideoSource(video_root, ["blowing glass"], **kwargs).from_cache
    write_clip(video_root / "blowing glass" / "extra.mp4", [90] * 3)  # added clip
    with pytest.warns(UserWarning, match="out of date"):
        assert not FolderVideoSource(video_root, ["blowing glass"], **kwargs).from_cache
    other_size = FolderVideoSource(video_root, ["blowing glass"], **{**kwargs, "size": 4})
    assert not other_size.from_cache and other_size.cache_path != third.cache_path


def test_bad_video_folders_raise_clear_errors(video_root, tmp_path):
    def source(root, categories=("blowing glass",)):
        return FolderVideoSource(root, categories, size=8, frame_budget=10, cache_dir=tmp_path / "c", progress_bar=False)

    with pytest.raises(FileNotFoundError, match=r"missing does not exist; expected a Kinetics-style layout ROOT/<category>/"):
        source(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"empty is empty: expected one sub-folder per category"):
        source(tmp_path / "empty")
    (tmp_path / "file.mp4").write_bytes(b"")
    with pytest.raises(ValueError, match=r"file.mp4 is not a folder"):
        source(tmp_path / "file.mp4")
    with pytest.raises(FileNotFoundError, match=r"Category 'carving pumpkin' not found in video folder .*kinetics"):
        source(video_root, ["carving pumpkin"])
    (video_root / "carving pumpkin").mkdir()
    (video_root / "carving pumpkin" / "readme.txt").write_text("no clips here")
    with pytest.raises(ValueError, match=r"carving pumpkin has no readable video clips: expected files ending in \.mp4"):
        source(video_root, ["carving pumpkin"])
    (video_root / "carving pumpkin" / "broken.mp4").write_bytes(b"\x00 not a video" * 100)
    with pytest.raises(ValueError, match=r"OpenCV cannot .*broken\.mp4"):
        source(video_root, ["carving pumpkin"])


def test_corrupt_clips_are_skipped_with_one_warning(video_root, tmp_path):
    (video_root / "arranging_flowers" / "broken.mp4").write_bytes(b"\x00 not a video" * 100)
    (video_root / "blowing glass" / "empty.mp4").write_bytes(b"")
    (video_root / "blowing glass" / "truncated.mp4").write_bytes((video_root / "blowing glass" / "c.mp4").read_bytes()[:64])
    kwargs = dict(size=8, frame_budget=1000, cache_dir=tmp_path / "c", progress_bar=False)
    with pytest.warns(UserWarning) as record:
        source = FolderVideoSource(video_root, ["arranging flowers", "blowing glass"], **kwargs)
    assert len(record) == 1
    message = str(record[0].message)
    assert "Skipped 3 video clips" in message and "OpenCV cannot decode" in message
    for name in ("arranging_flowers/broken.mp4", "blowing glass/empty.mp4", "blowing glass/truncated.mp4"):
        assert name in message
    assert "Clips kept per category: 'arranging flowers': 2, 'blowing glass': 1" in message
    assert sorted(source.names) == ["arranging_flowers/a.mp4", "arranging_flowers/b.avi", "blowing glass/c.mp4"]
    assert source.n_frames == 10 + 10 + 12  # every frame of the clips that decode (the budget is larger)


def test_category_without_a_decodable_clip_fails_naming_the_environment_variable(video_root, tmp_path, monkeypatch):
    (video_root / "brush painting" / "d.mp4").write_bytes(b"\x00" * 500)
    (video_root / "brush painting" / "e.mp4").write_bytes(b"")
    monkeypatch.setenv(VIDEO_DIR_ENV, str(video_root))
    kwargs = dict(size=8, frame_budget=10, cache_dir=tmp_path / "c", progress_bar=False)
    with pytest.raises(ValueError) as error:
        make_video_source("test", test_categories=["brush painting"], **kwargs)
    message = str(error.value)
    assert "OpenCV cannot decode any clip of category 'brush painting'" in message
    assert "brush painting/d.mp4" in message and "brush painting/e.mp4" in message
    assert f"comes from ${VIDEO_DIR_ENV}" in message
    with pytest.raises(ValueError) as error:  # given as an argument: no mention of the variable
        make_video_source("test", video_dir=video_root, test_categories=["brush painting"], **kwargs)
    assert VIDEO_DIR_ENV not in str(error.value)


def test_decode_progress_counts_clips_and_frames(video_root, tmp_path, capsys):
    (video_root / "blowing glass" / "broken.mp4").write_bytes(b"\x00" * 500)
    with pytest.warns(UserWarning, match="Skipped 1 video clips"):
        FolderVideoSource(video_root, ["arranging flowers", "blowing glass"], size=8, frame_budget=100, cache_dir=tmp_path)
    shown = capsys.readouterr().err.replace("\r", "\n").splitlines()[-1]
    assert "Decoding" in shown and "kinetics" in shown
    assert "4/4" in shown and "clip" in shown  # every clip of the two folders
    assert "3 clips decoded, 1 skipped, 32/100 frames" in shown  # the clips hold fewer frames than the budget


def test_unreadable_folder_raises(tmp_path, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir()
    real_iterdir = Path.iterdir

    def iterdir(self):
        if self == locked:
            raise PermissionError(13, "Permission denied", str(self))
        return real_iterdir(self)

    monkeypatch.setattr(Path, "iterdir", iterdir)  # chmod does not stop root, so simulate it
    with pytest.raises(ValueError, match=r"locked cannot be read \(.*Permission denied.*\); expected a readable folder"):
        FolderVideoSource(locked, ["blowing glass"], size=8, frame_budget=10, cache_dir=tmp_path / "c")


def test_missing_folder_from_environment_variable(monkeypatch, tmp_path):
    monkeypatch.setenv(VIDEO_DIR_ENV, str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match=r"nowhere does not exist.*comes from \$SB3_DBD_VIDEO_DIR"):
        make_dmc_env("cartpole", "swingup", distractor="video", size=8)


def test_invalid_arguments():
    with pytest.raises(ValueError, match="distractor must be one of"):
        make_dmc_env("cartpole", "swingup", distractor="noise")
    with pytest.raises(ValueError, match="split must be one of"):
        make_dmc_env("cartpole", "swingup", distractor="video", split="validation")
    with pytest.raises(ValueError, match="Unknown dm_control task 'cartpole'-'jump'"):
        make_dmc_env("cartpole", "jump")
    with pytest.raises(ValueError, match="must be disjoint, both contain: carving pumpkin"):
        make_video_source("train", train_categories=["carving pumpkin"], test_categories=["carving pumpkin"])
    with pytest.raises(ValueError, match="camera_id=5 is out of range"):
        make_dmc_env("cartpole", "swingup", camera_id=5)
    with pytest.raises(ValueError, match="render_mode must be None or one of"):
        make_dmc_env("cartpole", "swingup", render_mode="depth_array")


@pytest.mark.skipif(bool(os.environ.get("DISPLAY")), reason="with a display MuJoCo's default GLFW backend may work")
def test_mujoco_imported_before_sb3_dbd_gives_a_clear_rendering_error():
    script = "import mujoco, gymnasium as gym, sb3_dbd; gym.make('sb3_dbd/cartpole-balance-v0').reset(seed=0)"
    env = {name: value for name, value in os.environ.items() if name != "MUJOCO_GL"}
    result = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode != 0
    assert "RuntimeError: MuJoCo could not create an OpenGL context with its 'glfw' backend" in result.stderr
    assert "Set MUJOCO_GL=egl (or osmesa) in the environment, or import sb3_dbd first" in result.stderr


def test_import_leaves_mujoco_and_dm_control_until_a_pixel_env_is_made():
    script = (
        "import sys, gymnasium as gym, sb3_dbd, sb3_dbd.envs as envs\n"
        "print(sorted(m for m in ('mujoco', 'dm_control') if m in sys.modules))\n"
        "assert 'make_dmc_env' in dir(envs)\n"
        "gym.make('sb3_dbd/cartpole-balance-v0').reset(seed=0)\n"
        "print(sorted(m for m in ('mujoco', 'dm_control') if m in sys.modules))\n"
        "from sb3_dbd.envs import make_dmc_env\n"
        "from sb3_dbd.envs.pixel_env import make_dmc_env as defined\n"
        "print(make_dmc_env is defined)\n"
        "try:\n"
        "    envs.make_dmc_environment\n"
        "except AttributeError as error:\n"
        "    print(error)\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == [
        "[]",
        "['dm_control', 'mujoco']",
        "True",
        "module 'sb3_dbd.envs' has no attribute 'make_dmc_environment'",
    ]
