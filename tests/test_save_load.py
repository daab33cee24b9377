import os
import signal
import subprocess
import sys
import textwrap
import time
import zipfile

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.env_util import make_vec_env

from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD, Dreamer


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
    from stable_baselines3.common.callbacks import CheckpointCallback
    sys.path.insert(0, {tests!r})
    from conftest import TINY_ALGO_KWARGS
    from sb3_dbd import DBD
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS)
    checkpoint = CheckpointCallback(100, {folder!r}, save_replay_buffer=True)
    model.learn(1_000_000, callback=checkpoint)
    """
)


def test_resume_after_sigkill_from_the_last_checkpoint(tmp_path):
    folder = tmp_path / "checkpoints"
    script = TRAIN_FOREVER.format(tests=os.path.dirname(__file__), folder=str(folder))
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not (folder / "rl_model_replay_buffer_300_steps.pkl").exists():
            assert process.poll() is None, process.stderr.read().decode()
            assert time.monotonic() < deadline, "no checkpoint written in time"
            time.sleep(0.2)
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    assert not [name for name in os.listdir(folder) if name.endswith(".tmp")]
    steps = max(
        int(name.split("_")[2]) for name in os.listdir(folder) if name.startswith("rl_model_") and "buffer" not in name
    )
    model = DBD.load(folder / f"rl_model_{steps}_steps.zip", env=make_vec_env("Pendulum-v1", n_envs=1))
    model.load_replay_buffer(folder / f"rl_model_replay_buffer_{steps}_steps.pkl")
    assert model.num_timesteps == steps
    assert len(model.world_model.optimizer.state_dict()["state"]) > 0
    assert model.replay_buffer.size() >= steps
    model.learn(100, reset_num_timesteps=False)
    assert model.num_timesteps == steps + 100
