import io
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time
import zipfile
from copy import deepcopy

import numpy as np
import pytest
import torch as th
import yaml
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import IdentityEnvBox
from stable_baselines3.common.vec_env import DummyVecEnv

from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD, Dreamer
from sb3_dbd.buffers import SequenceReplayBuffer
from sb3_dbd.callbacks import CheckpointWithBufferCallback, checkpoint_buffer_path, latest_checkpoint


def trained(algo=DBD, steps=150, **kwargs):
    model = algo("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=1, seed=0), seed=0, **{**TINY_ALGO_KWARGS, **kwargs})
    model.learn(steps)
    return model


def rollout_actions(model, observations, episode_start):
    actions, state = [], None
    for obs, start in zip(observations, episode_start, strict=True):
        action, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
        actions.append(action)
    return np.stack(actions), state


@pytest.mark.parametrize("algo", [DBD, Dreamer])
def test_round_trip_gives_identical_predictions_and_optimizers(tmp_path, algo):
    model = trained(algo)
    model.save(tmp_path / "model")
    loaded = algo.load(tmp_path / "model.zip", device="cpu")
    observations = np.random.default_rng(0).normal(size=(12, 1, 3)).astype(np.float32)
    starts = np.zeros((12, 1), bool)
    starts[0] = starts[7] = True
    expected, expected_state = rollout_actions(model, observations, starts)
    actual, actual_state = rollout_actions(loaded, observations, starts)
    np.testing.assert_array_equal(actual, expected)
    for a, b in zip(actual_state, expected_state, strict=True):
        np.testing.assert_array_equal(a, b)
    for name in ("world_model", "actor", "critic"):
        saved = getattr(model, name).optimizer.state_dict()
        restored = getattr(loaded, name).optimizer.state_dict()
        assert saved["param_groups"][0]["lr"] == restored["param_groups"][0]["lr"]
        assert len(saved["state"]) == len(restored["state"]) > 0
        for key, state in saved["state"].items():
            assert th.equal(state["exp_avg"], restored["state"][key]["exp_avg"]), name
    assert type(loaded) is algo
    assert (loaded.bisim_coef, loaded.reconstruction_coef) == (model.bisim_coef, model.reconstruction_coef)


def test_actor_options_return_scale_and_rssm_min_std_survive_the_round_trip(tmp_path):
    policy_kwargs = {**TINY_ALGO_KWARGS["policy_kwargs"], "rssm_min_std": 0.05}
    model = trained(
        normalize_returns=True, actor_entropy_coef=0.01, return_scale_decay=0.5, tau=0.1, policy_kwargs=policy_kwargs
    )
    assert model.actor.return_scale.item() > 0
    model.save(tmp_path / "model")
    loaded = DBD.load(tmp_path / "model.zip", device="cpu")
    assert th.equal(loaded.actor.return_scale, model.actor.return_scale)
    assert (loaded.normalize_returns, loaded.actor_entropy_coef, loaded.return_scale_decay) == (True, 0.01, 0.5)
    assert (loaded.tau, loaded.target_update_interval, loaded.uses_target_critic) == (0.1, 1, True)
    assert loaded.world_model.rssm.min_std == model.world_model.rssm.min_std == 0.05
    for saved, restored in zip(model.critic_target.parameters(), loaded.critic_target.parameters(), strict=True):
        assert th.equal(saved, restored)
        assert not restored.requires_grad


def test_zip_holds_every_network_and_optimizer(tmp_path):
    trained().save(tmp_path / "model.zip")
    names = set(zipfile.ZipFile(tmp_path / "model.zip").namelist())
    assert {"policy.pth", "world_model.optimizer.pth", "actor.optimizer.pth", "critic.optimizer.pth"} <= names


def test_learning_continues_after_load(tmp_path):
    model = trained()
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = DBD.load(tmp_path / "model.zip", env=make_vec_env("Pendulum-v1", n_envs=1, seed=1))
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    assert loaded.num_timesteps == 150 and loaded.replay_buffer.size() == model.replay_buffer.size()
    updates = loaded._n_updates
    loaded.learn(100, reset_num_timesteps=False)
    assert loaded.num_timesteps == 250 and loaded._n_updates > updates


def test_replay_buffer_round_trip(tmp_path):
    model = trained()
    model.save_replay_buffer(tmp_path / "buffer")
    other = DBD("MlpPolicy", "Pendulum-v1", **TINY_ALGO_KWARGS)
    other.load_replay_buffer(tmp_path / "buffer.pkl")
    for field in ("observations", "actions", "rewards", "is_first", "is_terminal", "pos"):
        np.testing.assert_array_equal(getattr(other.replay_buffer, field), getattr(model.replay_buffer, field))
    assert not other.replay_buffer.episode_open.any()  # the env will be reset: new episodes start


def test_corrupt_or_truncated_files_raise_errors_naming_the_file(tmp_path):
    garbage = tmp_path / "garbage.zip"
    garbage.write_bytes(b"not a model at all")
    with pytest.raises(ValueError, match=r"garbage\.zip"):
        DBD.load(garbage)
    good = tmp_path / "good.zip"
    trained().save(good)
    truncated = tmp_path / "truncated.zip"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"truncated\.zip"):
        DBD.load(truncated)
    bad_buffer = tmp_path / "buffer.pkl"
    bad_buffer.write_bytes(b"\x80\x05garbage")
    model = DBD("MlpPolicy", "Pendulum-v1", **TINY_ALGO_KWARGS)
    with pytest.raises(ValueError, match=r"buffer\.pkl.*corrupt or truncated"):
        model.load_replay_buffer(bad_buffer)


def test_failed_save_leaves_the_previous_file_intact(tmp_path, monkeypatch):
    model = trained()
    path = tmp_path / "model.zip"
    model.save(path)
    original = path.read_bytes()

    def crash_half_way(self, stream, exclude=None, include=None):
        stream.write(b"PK\x03\x04 half a zip")
        raise OSError("disk full")

    monkeypatch.setattr(BaseAlgorithm, "save", crash_half_way)
    with pytest.raises(OSError, match="disk full"):
        model.save(path)
    assert path.read_bytes() == original
    assert os.listdir(tmp_path) == ["model.zip"]


TRAIN_FOREVER = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {tests!r})
    from conftest import TINY_ALGO_KWARGS
    from sb3_dbd import DBD
    from sb3_dbd.callbacks import CheckpointWithBufferCallback
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS)
    model.learn(1_000_000, callback=CheckpointWithBufferCallback(100, {folder!r}))
    """
)


def test_resume_after_sigkill_from_the_last_checkpoint(tmp_path):
    folder = tmp_path / "checkpoints"
    script = TRAIN_FOREVER.format(tests=os.path.dirname(__file__), folder=str(folder))
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not (folder / "rl_model_300_steps.zip").exists():
            assert process.poll() is None, process.stderr.read().decode()
            assert time.monotonic() < deadline, "no checkpoint written in time"
            time.sleep(0.2)
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    models = [name for name in os.listdir(folder) if name.endswith(".zip")]
    assert all(checkpoint_buffer_path(folder / name).exists() for name in models)  # no model without its buffer
    model_path, buffer_path = latest_checkpoint(folder)
    steps = max(int(name.split("_")[2]) for name in models)
    assert model_path == folder / f"rl_model_{steps}_steps.zip"
    model = DBD.load(model_path, env=make_vec_env("Pendulum-v1", n_envs=1))
    model.load_replay_buffer(buffer_path)
    assert model.num_timesteps == steps
    assert len(model.world_model.optimizer.state_dict()["state"]) > 0
    assert model.replay_buffer.size() >= steps
    model.learn(100, reset_num_timesteps=False)
    assert model.num_timesteps == steps + 100


def checkpointed_run(tmp_path, monkeypatch, crash_in, at_step, callback=None):
    """Train 200 steps with a checkpoint every 50, the save named by ``crash_in`` failing at ``at_step``."""
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS)
    save = getattr(DBD, crash_in)

    def crashing(self, path, *args, **kwargs):
        if self.num_timesteps == at_step:
            raise OSError("killed")
        return save(self, path, *args, **kwargs)

    monkeypatch.setattr(DBD, crash_in, crashing)
    with pytest.raises(OSError, match="killed"):
        model.learn(200, callback=callback or CheckpointWithBufferCallback(50, str(tmp_path)))
    return sorted(os.listdir(tmp_path))


@pytest.mark.parametrize("crash_in", ["save", "save_replay_buffer"])
def test_a_checkpoint_interrupted_at_any_save_leaves_the_newest_model_with_its_buffer(tmp_path, monkeypatch, crash_in):
    names = checkpointed_run(tmp_path, monkeypatch, crash_in, at_step=100)
    assert "rl_model_100_steps.zip" not in names and "rl_model_50_steps.zip" in names
    assert latest_checkpoint(tmp_path) == (
        tmp_path / "rl_model_50_steps.zip",
        tmp_path / "rl_model_replay_buffer_50_steps.pkl",
    )
    assert not [name for name in names if name.endswith(".tmp")]


def test_sb3_checkpoint_callback_can_leave_a_model_without_its_buffer(tmp_path, monkeypatch):
    sb3 = CheckpointCallback(50, str(tmp_path), save_replay_buffer=True)
    names = checkpointed_run(tmp_path, monkeypatch, "save_replay_buffer", at_step=100, callback=sb3)
    assert "rl_model_100_steps.zip" in names and "rl_model_replay_buffer_100_steps.pkl" not in names
    assert latest_checkpoint(tmp_path)[0] == tmp_path / "rl_model_50_steps.zip"  # skips the incomplete pair


def test_keep_last_removes_older_pairs_once_a_newer_one_is_complete(tmp_path):
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS)
    model.learn(200, callback=CheckpointWithBufferCallback(50, str(tmp_path), keep_last=2))
    assert sorted(os.listdir(tmp_path)) == [
        "rl_model_150_steps.zip",
        "rl_model_200_steps.zip",
        "rl_model_replay_buffer_150_steps.pkl",
        "rl_model_replay_buffer_200_steps.pkl",
    ]
    with pytest.raises(ValueError, match="keep_last must be >= 1"):
        CheckpointWithBufferCallback(50, str(tmp_path), keep_last=0)


def test_checkpoint_buffer_path_names():
    assert checkpoint_buffer_path("run/rl_model_1500_steps.zip") == pathlib.Path("run/rl_model_replay_buffer_1500_steps.pkl")
    assert checkpoint_buffer_path("run/best_model.zip") is None
    assert checkpoint_buffer_path("run/rl_model_replay_buffer_1500_steps.zip") is None


@pytest.mark.slow
def test_zoo_save_freq_checkpoints_the_buffer_and_resumes_from_the_pair(tmp_path):
    config = tmp_path / "tiny.yml"
    block = {"n_timesteps": 150, **{k: v for k, v in TINY_ALGO_KWARGS.items() if k != "policy_kwargs"}}
    block["policy_kwargs"] = "dict(deter_size=16, stoch_size=4, rssm_hidden_size=16, hidden_size=16, cnn_depth=4)"
    config.write_text(yaml.safe_dump({"Pendulum-v1": {**block, "policy": "MlpPolicy"}}))
    zoo = [sys.executable, "-m", "sb3_dbd.zoo", "train", "--algo", "dbd", "--env", "Pendulum-v1", "--conf-file", str(config)]
    common = ["-f", str(tmp_path / "logs"), "--eval-freq", "-1", "--seed", "0"]
    result = subprocess.run(
        [*zoo, *common, "--save-freq", "50", "--save-replay-buffer"], capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    run = tmp_path / "logs" / "dbd" / "Pendulum-v1_1"
    names = set(os.listdir(run))
    assert {f"rl_model_{n}_steps.zip" for n in (50, 100, 150)} <= names
    assert {f"rl_model_replay_buffer_{n}_steps.pkl" for n in (50, 100, 150)} <= names
    resume = ["-i", str(run / "rl_model_100_steps.zip"), "-n", "60"]
    result = subprocess.run([*zoo, *common, *resume], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"Loading the checkpoint's replay buffer {run / 'rl_model_replay_buffer_100_steps.pkl'}" in result.stdout


# ---------------------------------------------------------------------- SB3's save/load contract, with DBD
# Versions of stable-baselines3's tests/test_save_load.py (test_save_load, test_set_env,
# test_exclude_include_saved_params, test_save_load_replay_buffer) for DBD and Dreamer, with SB3's off-policy
# conventions: small learning_starts and train_freq.
SB3_KWARGS = {**TINY_ALGO_KWARGS, "learning_starts": 50, "train_freq": 4, "gradient_steps": 1}


def identity_env(n_envs=1):
    return DummyVecEnv([lambda: IdentityEnvBox(ep_length=50) for _ in range(n_envs)])


@pytest.mark.parametrize("algo", [DBD, Dreamer])
def test_sb3_save_load(tmp_path, algo):
    env = identity_env()
    model = algo("MlpPolicy", env, seed=0, **SB3_KWARGS)
    model.learn(120)
    observations = np.concatenate([env.step([env.action_space.sample()])[0] for _ in range(10)])  # [10, 1]
    params = deepcopy(model.get_parameters())  # the state dicts share storage with the modules
    assert {"policy", "world_model.optimizer", "actor.optimizer", "critic.optimizer"} <= set(params)
    # set_parameters: random weights replace the trained ones, the saved ones bring them back (exact_match).
    random_policy = {key: th.rand_like(value) for key, value in params["policy"].items()}
    model.set_parameters({"policy": random_policy}, exact_match=False)
    assert not any(th.equal(model.policy.state_dict()[key], value) for key, value in params["policy"].items())
    with pytest.raises(ValueError):
        model.set_parameters({"policy": random_policy, "not_a_module": {}}, exact_match=True)
    model.set_parameters(params, exact_match=True)
    assert all(th.equal(model.policy.state_dict()[key], value) for key, value in params["policy"].items())
    expected = [model.predict(obs, deterministic=True)[0] for obs in observations]
    model.save(tmp_path / "model.zip")
    del model

    for source, kwargs in ((tmp_path / "model.zip", {"env": env}), (str(tmp_path / "model"), {})):
        loaded = algo.load(source, device="cpu", **kwargs)
        for name, saved in params["policy"].items():
            assert th.equal(loaded.policy.state_dict()[name], saved), name
        actions = [loaded.predict(obs, deterministic=True)[0] for obs in observations]
        np.testing.assert_array_equal(actions, expected)
    stream = io.BytesIO()
    loaded.save(stream)
    stream.seek(0)
    from_stream = algo.load(stream, env=env, device="cpu")
    np.testing.assert_array_equal([from_stream.predict(o, deterministic=True)[0] for o in observations], expected)
    from_stream.learn(60, reset_num_timesteps=False)  # learning continues
    assert from_stream.num_timesteps == 180


def test_sb3_set_env():
    model = DBD("MlpPolicy", identity_env(), seed=0, **SB3_KWARGS)
    model.learn(64)
    model.set_env(identity_env(), force_reset=True)
    assert model._last_obs is None
    model.learn(64, reset_num_timesteps=True)
    assert model.num_timesteps == 64
    model.set_env(IdentityEnvBox(ep_length=50))  # a plain env is vectorised
    model.learn(64, reset_num_timesteps=False)
    assert model.num_timesteps == 128
    with pytest.raises(AssertionError, match="number of environments"):
        model.set_env(identity_env(n_envs=2))
    with pytest.raises(ValueError, match="Observation spaces do not match"):
        model.set_env(make_vec_env("Pendulum-v1"))


def test_sb3_exclude_include_saved_params(tmp_path):
    model = DBD("MlpPolicy", identity_env(), verbose=2, **SB3_KWARGS)
    model.save(tmp_path / "model.zip", exclude=["verbose"])
    assert DBD.load(tmp_path / "model.zip").verbose != 2  # not saved: the default
    model.save(tmp_path / "model.zip", exclude=["verbose"], include=["verbose"])  # include wins
    assert DBD.load(tmp_path / "model.zip").verbose == 2
    model.save(tmp_path / "model.zip", exclude=["gamma", "sequence_length"])
    loaded = DBD.load(tmp_path / "model.zip")
    assert (loaded.gamma, loaded.sequence_length) == (0.99, 50)  # the constructor's defaults
    names = set(zipfile.ZipFile(tmp_path / "model.zip").namelist())
    assert "policy.pth" in names


@pytest.mark.parametrize("as_path", [True, False])
def test_sb3_save_load_replay_buffer(tmp_path, as_path):
    model = DBD("MlpPolicy", identity_env(), seed=0, **SB3_KWARGS)
    model.learn(150)
    collected = model.num_timesteps  # 152: whole train_freq rounds
    path = tmp_path / "buffer.pkl"
    model.save_replay_buffer(path if as_path else str(tmp_path / "buffer"))
    old = deepcopy(model.replay_buffer)
    model.replay_buffer = None
    model.load_replay_buffer(path if as_path else str(path))
    for field in ("observations", "actions", "rewards", "is_first", "is_terminal", "pos", "full"):
        np.testing.assert_array_equal(getattr(model.replay_buffer, field), getattr(old, field))
    assert model.replay_buffer.device == model.device
    model.learn(50, reset_num_timesteps=False)

    def steps(buffer):  # entries that are not the first observation of an episode (one env, not wrapped)
        return buffer.size() - int(buffer.is_first[: buffer.size()].sum())

    assert steps(old) == collected and steps(model.replay_buffer) == model.num_timesteps > collected
    assert model.replay_buffer.is_first[old.size(), 0]  # the loaded buffer's episodes were closed


# ---------------------------------------------------------------------- replay-buffer files
def fill(buffer, steps, rng, n_envs=1, episode=30):
    obs = rng.normal(size=(n_envs, *buffer.obs_shape)).astype(np.float32)
    for step in range(steps):
        next_obs = rng.normal(size=(n_envs, *buffer.obs_shape)).astype(np.float32)
        done = np.full(n_envs, step % episode == episode - 1)
        buffer.add(
            obs, next_obs, rng.uniform(-1, 1, (n_envs, buffer.action_dim)), rng.normal(size=n_envs), done, [{}] * n_envs
        )
        obs = next_obs


@pytest.mark.parametrize(("capacity", "steps", "n_envs"), [(2000, 300, 1), (400, 1000, 2), (2000, 1010, 2)])
def test_buffer_round_trip_restores_capacity_positions_and_samples(tmp_path, capacity, steps, n_envs):
    env = make_vec_env("Pendulum-v1", n_envs=n_envs)
    model = DBD("MlpPolicy", env, **{**TINY_ALGO_KWARGS, "buffer_size": capacity})
    fill(model.replay_buffer, steps, np.random.default_rng(0), n_envs)
    model.replay_buffer.pos[-1] -= 1  # streams of different lengths (as episodes that start at different steps)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    other = DBD("MlpPolicy", env, **{**TINY_ALGO_KWARGS, "buffer_size": capacity})
    other.load_replay_buffer(tmp_path / "buffer.pkl")
    saved, loaded = model.replay_buffer, other.replay_buffer
    assert loaded.observations.shape == saved.observations.shape == (capacity // n_envs, n_envs, 3)
    for field in ("pos", "full", "n_steps_added"):
        np.testing.assert_array_equal(getattr(loaded, field), getattr(saved, field))
    np.testing.assert_array_equal(loaded.stream_sizes(), saved.stream_sizes())
    for seed in range(3):
        np.random.seed(seed)
        expected = saved.sample(16)
        np.random.seed(seed)
        actual = loaded.sample(16)
        for field in expected._fields:
            assert th.equal(getattr(actual, field), getattr(expected, field)), field


def test_buffer_file_is_proportional_to_the_stored_entries(tmp_path):
    env = DummyVecEnv([lambda: IdentityEnvBox(low=-1, high=1, ep_length=50)])
    env.observation_space = spaces.Box(-1, 1, (64,), np.float32)  # 266 bytes an entry: the capacity is 26.6 MB
    model = DBD("MlpPolicy", env, **{**TINY_ALGO_KWARGS, "buffer_size": 100_000}, _init_setup_model=False)
    model._make_replay_buffer()
    buffer = model.replay_buffer
    fill(buffer, 1033, np.random.default_rng(0))
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    stored = buffer.size() * buffer.entry_nbytes
    assert buffer.nbytes == 100_000 * buffer.entry_nbytes
    assert stored < (tmp_path / "buffer.pkl").stat().st_size < stored + 20_000
    model.load_replay_buffer(tmp_path / "buffer.pkl")
    assert model.replay_buffer.observations.shape == (100_000, 1, 64)
    assert model.replay_buffer.size() == buffer.size()


SAVE_AND_MEASURE = textwrap.dedent(
    """
    import resource, sys
    import numpy as np
    from gymnasium import spaces
    from stable_baselines3.common.envs import FakeImageEnv
    from sb3_dbd import DBD
    env = FakeImageEnv(screen_height=64, screen_width=64, n_channels=3, discrete=False)
    model = DBD("CnnPolicy", env, buffer_size=20_000, sequence_length=8, _init_setup_model=False)
    model._make_replay_buffer()
    buffer = model.replay_buffer
    buffer._allocate(np.zeros((1, 3, 64, 64), np.uint8))
    buffer.observations[:15_000] = 7  # 184 MB stored of a 246 MB capacity
    buffer.pos[:] = 15_000
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    model.save_replay_buffer(sys.argv[1])
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before, 15_000 * buffer.entry_nbytes)  # KiB, bytes
    """
)


def test_saving_streams_to_the_file_without_a_copy_in_memory(tmp_path):
    path = tmp_path / "buffer.pkl"
    result = subprocess.run([sys.executable, "-c", SAVE_AND_MEASURE, str(path)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    extra_peak_kib, stored = (int(word) for word in result.stdout.split()[-2:])
    assert extra_peak_kib < 20 * 1024  # a copy of the stored entries would be 176 MiB
    assert stored < path.stat().st_size < stored + 100_000  # the spaces' bound arrays are the rest


def dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


@pytest.mark.parametrize("name", ["model.zip", "buffer.pkl", "run[1].zip"])
def test_a_save_removes_stale_temporaries_of_its_target_only(tmp_path, name):
    model = DBD("MlpPolicy", "Pendulum-v1", **TINY_ALGO_KWARGS)
    fill(model.replay_buffer, 50, np.random.default_rng(0))
    save = model.save if name.endswith(".zip") else model.save_replay_buffer
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        stale = tmp_path / f".{name}.{dead_pid()}.tmp"
        in_use = tmp_path / f".{name}.{alive.pid}.tmp"  # another process is writing it
        other_target = tmp_path / f".other.zip.{dead_pid()}.tmp"
        for path in (stale, in_use, other_target):
            path.write_bytes(b"half a file")
        save(tmp_path / name)
        assert not stale.exists() and in_use.exists() and other_target.exists()
        assert sorted(os.listdir(tmp_path)) == sorted([name, in_use.name, other_target.name])
    finally:
        alive.kill()
        alive.wait()


def test_failed_buffer_save_leaves_the_previous_file_and_no_temporary(tmp_path, monkeypatch):
    model = DBD("MlpPolicy", "Pendulum-v1", **TINY_ALGO_KWARGS)
    fill(model.replay_buffer, 50, np.random.default_rng(0))
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    original = (tmp_path / "buffer.pkl").read_bytes()
    fill(model.replay_buffer, 50, np.random.default_rng(1))

    def crash_half_way(buffer):
        raise OSError("disk full")

    monkeypatch.setattr(SequenceReplayBuffer, "__getstate__", crash_half_way)
    with pytest.raises(OSError, match="disk full"):
        model.save_replay_buffer(tmp_path / "buffer.pkl")
    assert (tmp_path / "buffer.pkl").read_bytes() == original
    assert os.listdir(tmp_path) == ["buffer.pkl"]


def test_load_that_would_add_or_drop_a_decoder_says_so_and_the_weights_can_be_copied(tmp_path):
    dbd = DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS)
    dbd.save(tmp_path / "dbd.zip")
    with pytest.raises(ValueError, match=r"without an observation decoder \(saved with reconstruction_coef=0\)"):
        DBD.load(tmp_path / "dbd.zip", reconstruction_coef=1.0)
    # The recipe the message gives: a new model with a decoder, the saved weights copied into it.
    hybrid = DBD("MlpPolicy", "Pendulum-v1", seed=1, reconstruction_coef=1.0, **TINY_ALGO_KWARGS)
    hybrid.policy.load_state_dict(DBD.load(tmp_path / "dbd.zip").policy.state_dict(), strict=False)
    th.testing.assert_close(hybrid.world_model.encoder.state_dict(), dbd.world_model.encoder.state_dict())
    assert hybrid.world_model.decoder is not None
    Dreamer("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS).save(tmp_path / "dreamer.zip")
    with pytest.raises(ValueError, match=r"with an observation decoder \(saved with reconstruction_coef=1.0\)"):
        Dreamer.load(tmp_path / "dreamer.zip", reconstruction_coef=0.0)
    assert DBD.load(tmp_path / "dbd.zip", reconstruction_coef=0.0).world_model.decoder is None  # as saved: fine
