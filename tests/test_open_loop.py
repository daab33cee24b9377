"""Open-loop prediction error of the world model (sb3_dbd.open_loop) and the callback that logs it."""

import runpy
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import VecFrameStack
from torch import nn

from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD
from sb3_dbd.callbacks import OpenLoopErrorCallback
from sb3_dbd.open_loop import OpenLoopError, latent_signal_to_noise, open_loop_error

CONTEXT, HORIZON = 3, 4
REPO = Path(__file__).resolve().parents[1]
PIXEL_ID = "sb3_dbd/cartpole-balance-video-train-v0"


@pytest.fixture(scope="module")
def pendulum_model():
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **{**TINY_ALGO_KWARGS, "learning_starts": 10_000})
    model.learn(450)  # two episodes and a half, no updates: the buffer holds two episode starts
    return model


def _constant_reward_head(model: DBD, value: float) -> None:
    last = [module for module in model.world_model.reward_head.modules() if isinstance(module, nn.Linear)][-1]
    with th.no_grad():
        last.weight.zero_()
        last.bias.fill_(value)


def _expected_constant_error(model: DBD, value: float, n_windows: int, seed: int) -> np.ndarray:
    """Mean |value − r| per open-loop step over the same windows, leaving out steps after an episode start."""
    np.random.seed(seed)
    time_indices, env_indices = model.replay_buffer.window_indices(n_windows, CONTEXT + HORIZON)
    rewards = model.replay_buffer.rewards[time_indices, env_indices][:, CONTEXT:]
    first = model.replay_buffer.is_first[time_indices, env_indices][:, CONTEXT:]
    valid = np.cumsum(first, axis=1) == 0
    return (np.abs(value - rewards) * valid).sum(axis=0) / valid.sum(axis=0)


def test_shapes_and_ranges(pendulum_model):
    errors = open_loop_error(pendulum_model, n_windows=32, context=CONTEXT, horizon=HORIZON)
    for field in (errors.open_loop_reward, errors.filtered_reward, errors.reward_spread, errors.latent):
        assert field.shape == (HORIZON,)
        assert np.all(np.isfinite(field)) and np.all(field >= 0)
    assert errors.n_windows == 32
    assert np.isfinite(errors.latent_signal_to_noise) and errors.latent_signal_to_noise > 0
    assert open_loop_error(pendulum_model, n_windows=8, context=CONTEXT).open_loop_reward.shape == (
        pendulum_model.imagination_horizon,
    )


def test_constant_reward_head_error_is_the_mean_absolute_deviation(pendulum_model):
    # A reward head that predicts 1.5 everywhere: open-loop and filtered errors are both mean |1.5 − r| over the
    # steps before any episode start in each window, whatever the dynamics.
    state = {key: value.clone() for key, value in pendulum_model.world_model.reward_head.state_dict().items()}
    try:
        _constant_reward_head(pendulum_model, 1.5)
        np.random.seed(3)
        errors = open_loop_error(pendulum_model, n_windows=200, context=CONTEXT, horizon=HORIZON)
        expected = _expected_constant_error(pendulum_model, 1.5, 200, seed=3)
    finally:
        pendulum_model.world_model.reward_head.load_state_dict(state)
    np.testing.assert_allclose(errors.open_loop_reward, expected, rtol=1e-5)
    np.testing.assert_allclose(errors.filtered_reward, expected, rtol=1e-5)


def _prior_mean_rollout_error(model: DBD, n_windows: int, seed: int) -> np.ndarray:
    """The open-loop reward error of the prior's means, rolled by hand from the posterior after CONTEXT steps."""
    np.random.seed(seed)
    time_indices, env_indices = model.replay_buffer.window_indices(n_windows, CONTEXT + HORIZON)
    batch = model.replay_buffer._get_samples((time_indices, env_indices))
    world_model, rssm = model.world_model, model.world_model.rssm
    with th.no_grad():
        posterior, _, _ = rssm.observe(world_model.embed(batch.observations), batch.actions, batch.is_first)
        deter, stoch = posterior.deter[:, CONTEXT - 1], posterior.stoch[:, CONTEXT - 1]
        errors = []
        for step in range(CONTEXT, CONTEXT + HORIZON):
            deter = rssm.transition(deter, stoch, batch.actions[:, step])
            stoch, _ = rssm.prior(deter)
            errors.append((world_model.reward(th.cat([stoch, deter], dim=-1)) - batch.rewards[:, step]).abs())
    valid = (th.cumsum(batch.is_first[:, CONTEXT:], dim=1) == 0).numpy()
    return (th.stack(errors, dim=1).numpy() * valid).sum(axis=0) / valid.sum(axis=0)


def test_prior_means_roll_forward_without_noise(pendulum_model):
    pendulum_model.policy.set_training_mode(False)
    by_seed = []
    for torch_seed in (0, 1):
        np.random.seed(3)  # the same windows
        th.manual_seed(torch_seed)  # different posterior samples at the start, different prior samples after it
        by_seed.append(open_loop_error(pendulum_model, 32, CONTEXT, HORIZON, sample=False).open_loop_reward)
    th.manual_seed(0)
    np.testing.assert_allclose(by_seed[0], _prior_mean_rollout_error(pendulum_model, 32, seed=3), rtol=1e-5)
    assert not np.allclose(by_seed[0], by_seed[1])  # the start state is still a posterior sample
    np.random.seed(3)
    th.manual_seed(0)
    sampled = open_loop_error(pendulum_model, 32, CONTEXT, HORIZON).open_loop_reward
    assert not np.allclose(sampled, by_seed[0])


def test_leaves_the_random_state_as_it_was(pendulum_model):
    np.random.seed(5)
    th.manual_seed(5)
    first = open_loop_error(pendulum_model, n_windows=16, context=CONTEXT, horizon=HORIZON)
    numpy_draw, torch_draw = np.random.rand(), th.rand(1)
    np.random.seed(5)
    th.manual_seed(5)
    np.testing.assert_array_equal(np.random.rand(), numpy_draw)
    th.testing.assert_close(th.rand(1), torch_draw)
    # and the same random state gives the same measurement
    np.random.seed(5)
    th.manual_seed(5)
    np.testing.assert_array_equal(open_loop_error(pendulum_model, 16, CONTEXT, HORIZON).latent, first.latent)


def test_leaves_the_training_mode_as_it_was(pendulum_model):
    pendulum_model.policy.set_training_mode(False)
    open_loop_error(pendulum_model, n_windows=4, context=CONTEXT, horizon=HORIZON)
    assert not pendulum_model.policy.training


@pytest.mark.parametrize("context, horizon", [(0, 3), (2, 0)])
def test_bad_context_or_horizon(pendulum_model, context, horizon):
    with pytest.raises(ValueError, match="context and horizon must be at least 1"):
        open_loop_error(pendulum_model, context=context, horizon=horizon)


def test_too_long_windows(pendulum_model):
    with pytest.raises(ValueError, match="Cannot sample sequences of length 5003"):
        open_loop_error(pendulum_model, context=3, horizon=5000)


def _train(tmp_path, callbacks) -> DBD:
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(300, callback=callbacks, log_interval=1)
    return model


def test_callback_logs_and_leaves_training_unchanged(tmp_path):
    with_callback = _train(tmp_path / "with", [OpenLoopErrorCallback(eval_freq=50, n_windows=8, context=2)])
    without = _train(tmp_path / "without", [])
    log = pd.read_csv(tmp_path / "with" / "progress.csv")
    for key in (
        "open_loop_reward_error",
        "filtered_reward_error",
        "reward_spread",
        "open_loop_latent_error",
        "latent_signal_to_noise",
    ):
        values = log[f"model/{key}"].dropna()
        assert len(values) > 0 and np.all(values >= 0), key
    for (name, a), b in zip(with_callback.policy.state_dict().items(), without.policy.state_dict().values(), strict=True):
        th.testing.assert_close(a, b, rtol=0, atol=0, msg=name)


def test_callback_bad_arguments():
    with pytest.raises(ValueError, match="eval_freq must be at least 1"):
        OpenLoopErrorCallback(eval_freq=0)
    with pytest.raises(TypeError, match="needs a DBD or Dreamer model"):
        SAC("MlpPolicy", "Pendulum-v1", learning_starts=10).learn(20, callback=OpenLoopErrorCallback(eval_freq=5))


def test_summary_averages_the_horizon(pendulum_model):
    errors = open_loop_error(pendulum_model, n_windows=16, context=CONTEXT, horizon=HORIZON)
    assert errors.summary() == {
        "open_loop_reward_error": pytest.approx(float(np.mean(errors.open_loop_reward))),
        "filtered_reward_error": pytest.approx(float(np.mean(errors.filtered_reward))),
        "reward_spread": pytest.approx(float(np.mean(errors.reward_spread))),
        "open_loop_latent_error": pytest.approx(float(errors.latent[-1])),
        "latent_signal_to_noise": errors.latent_signal_to_noise,
    }


def test_latent_signal_to_noise_matches_hand_computed_value():
    mean = th.tensor([[0.0, 0.0], [1.0, 2.0], [0.0, 4.0]])
    std = th.tensor([[0.5, 0.5], [0.5, 0.5], [1.0, 2.0]])
    partner = th.tensor([1, 2, 0])
    # Pair distances |0−1|+|0−2| = 3, |1−0|+|2−4| = 3, |0−0|+|4−0| = 4: mean 10/3. Noise: √(2/π)·(1 + 1 + 3)/3.
    expected = (10 / 3) / (np.sqrt(2 / np.pi) * 5 / 3)
    assert latent_signal_to_noise(mean, std, partner).item() == pytest.approx(expected)
    # The noise term is E‖σ ⊙ ε‖₁.
    noise = (std * th.randn(200_000, 3, 2, generator=th.Generator().manual_seed(0))).abs().sum(-1).mean()
    assert (10 / 3) / noise.item() == pytest.approx(expected, rel=1e-2)
    with pytest.raises(ValueError, match="partner of shape"):
        latent_signal_to_noise(mean, std, th.tensor([0, 1]))


def test_open_loop_script_prints_one_row_per_step(tmp_path, monkeypatch, capsys):
    model = DBD("CnnPolicy", gym.make(PIXEL_ID, max_episode_steps=20), seed=0, **TINY_ALGO_KWARGS)
    model.save(tmp_path / "model.zip")
    argv = ["open_loop.py", str(tmp_path / "model.zip"), "--env", PIXEL_ID, "--env-kwargs", "{'max_episode_steps': 20}"]
    argv += ["--steps", "60", "--windows", "8", "--context", "2", "--horizon", "3"]
    monkeypatch.setattr(sys, "argv", argv)
    runpy.run_path(str(REPO / "scripts" / "open_loop.py"), run_name="__main__")
    lines = capsys.readouterr().out.strip().splitlines()
    assert "60 steps of its policy" in lines[0] and "8 windows" in lines[0]
    assert lines[1].startswith("latent signal-to-noise ") and float(lines[1].split()[2]) > 0
    rows = np.array([line.split() for line in lines[3:]], dtype=float)
    assert rows.shape == (3, 5)  # k, open-loop error, posterior error, spread, latent error
    np.testing.assert_array_equal(rows[:, 0], [1, 2, 3])
    assert np.isfinite(rows).all() and (rows[:, 1:] >= 0).all()


def test_open_loop_script_imports_gym_packages_and_collects_random_actions(tmp_path, monkeypatch, capsys):
    spec = gym.spec(PIXEL_ID)
    (tmp_path / "alias_envs.py").write_text(
        "import gymnasium as gym\n"
        f"gym.register('test/open-loop-alias-v0', entry_point={spec.entry_point!r}, kwargs={spec.kwargs!r}, "
        "max_episode_steps=20)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    model = DBD("CnnPolicy", gym.make(PIXEL_ID, max_episode_steps=20), seed=0, **TINY_ALGO_KWARGS)
    model.save(tmp_path / "model.zip")
    argv = ["open_loop.py", str(tmp_path / "model.zip"), "--env", "test/open-loop-alias-v0", "--gym-packages", "alias_envs"]
    argv += ["--random-actions"]
    monkeypatch.setattr(sys, "argv", [*argv, "--steps", "60", "--windows", "8", "--context", "2", "--horizon", "3"])
    runpy.run_path(str(REPO / "scripts" / "open_loop.py"), run_name="__main__")
    assert "60 steps of random actions on test/open-loop-alias-v0" in capsys.readouterr().out


def test_open_loop_script_stacks_frames_and_rolls_prior_means(tmp_path, monkeypatch, capsys):
    env = VecFrameStack(make_vec_env(PIXEL_ID, n_envs=1, env_kwargs={"max_episode_steps": 20}), 2)
    model = DBD("CnnPolicy", env, seed=0, **TINY_ALGO_KWARGS)
    assert model.observation_space.shape[0] == 6
    model.save(tmp_path / "model.zip")
    argv = ["open_loop.py", str(tmp_path / "model.zip"), "--env", PIXEL_ID, "--env-kwargs", "{'max_episode_steps': 20}"]
    argv += ["--prior-mean", "--steps", "60", "--windows", "8", "--context", "2", "--horizon", "3"]
    monkeypatch.setattr(sys, "argv", argv)  # the stack of two is found from the model's 6 channels
    runpy.run_path(str(REPO / "scripts" / "open_loop.py"), run_name="__main__")
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].endswith("open loop on prior means")
    assert np.array([line.split() for line in lines[3:]], dtype=float).shape == (3, 5)

    monkeypatch.setattr(sys, "argv", [*argv, "--frame-stack", "3"])
    with pytest.raises(SystemExit):
        runpy.run_path(str(REPO / "scripts" / "open_loop.py"), run_name="__main__")
    error = capsys.readouterr().err
    assert "takes 2 stacked frame(s)" in error and "not 3: pass 2" in error


def test_relative_reward_error_is_one_for_the_median_and_more_for_any_other_constant(pendulum_model):
    state = {key: value.clone() for key, value in pendulum_model.world_model.reward_head.state_dict().items()}
    np.random.seed(5)
    time_indices, env_indices = pendulum_model.replay_buffer.window_indices(200, CONTEXT + HORIZON)
    rewards = pendulum_model.replay_buffer.rewards[time_indices, env_indices][:, CONTEXT:]
    valid = np.cumsum(pendulum_model.replay_buffer.is_first[time_indices, env_indices][:, CONTEXT:], axis=1) == 0
    median = float(th.as_tensor(rewards[valid]).median())  # torch's median: the lower middle value, as the module's
    relative = {}
    try:
        for value in (median, median - 0.5, median + 2.0):
            _constant_reward_head(pendulum_model, value)
            np.random.seed(5)
            errors = open_loop_error(pendulum_model, n_windows=200, context=CONTEXT, horizon=HORIZON)
            relative[value] = [errors.relative_reward_error(k) for k in range(1, HORIZON + 1)]
    finally:
        pendulum_model.world_model.reward_head.load_state_dict(state)
    np.testing.assert_allclose(relative[median], 1.0, rtol=1e-5)
    assert all(error > 1.0 for value in (median - 0.5, median + 2.0) for error in relative[value])
    # By hand: the constant's error over steps 1 and 2, over the median's (the spread) over the same steps.
    by_hand = _expected_constant_error(pendulum_model, median + 2.0, 200, seed=5)[:2].sum()
    by_hand /= _expected_constant_error(pendulum_model, median, 200, seed=5)[:2].sum()
    np.testing.assert_allclose(relative[median + 2.0][1], by_hand, rtol=1e-5)


def test_relative_reward_error_is_nan_where_no_reward_differs_from_the_median():
    # Steps 1 and 2 never see a reward other than the median (0): no scale to read the error against.
    errors = OpenLoopError(
        open_loop_reward=np.array([0.2, 0.1, 0.3]),
        filtered_reward=np.array([0.1, 0.1, 0.1]),
        reward_spread=np.array([0.0, 0.0, 0.5]),
        latent=np.zeros(3),
        n_windows=4,
        latent_signal_to_noise=1.0,
    )
    assert np.isnan(errors.relative_reward_error(1)) and np.isnan(errors.relative_reward_error(2))
    assert errors.relative_reward_error(3) == pytest.approx(0.6 / 0.5)


def test_relative_reward_error_rejects_steps_outside_the_horizon(pendulum_model):
    errors = open_loop_error(pendulum_model, n_windows=8, context=CONTEXT, horizon=HORIZON)
    for steps in (0, HORIZON + 1):
        with pytest.raises(ValueError, match=rf"steps must be in \[1, {HORIZON}\] \(the horizon\), got {steps}"):
            errors.relative_reward_error(steps)


def test_open_loop_error_draws_from_the_buffer_it_is_given(pendulum_model):
    other = DBD("MlpPolicy", "Pendulum-v1", seed=1, **{**TINY_ALGO_KWARGS, "learning_starts": 10_000})
    other.learn(300)
    np.random.seed(2)
    own = open_loop_error(other, n_windows=16, context=CONTEXT, horizon=HORIZON)
    np.random.seed(2)
    given = open_loop_error(pendulum_model, n_windows=16, context=CONTEXT, horizon=HORIZON, buffer=other.replay_buffer)
    np.testing.assert_array_equal(given.reward_spread, own.reward_spread)  # the same windows of the same rewards
    assert not np.array_equal(given.open_loop_reward, own.open_loop_reward)  # read by another model
