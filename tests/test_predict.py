import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import FakeImageEnv
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv

from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD


@pytest.fixture(scope="module")
def model():
    return DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS)


def test_single_and_vectorised_observations(model):
    obs = np.array([1.0, 0.0, 0.5], np.float32)
    action, state = model.predict(obs)
    assert action.shape == (1,) and model.action_space.contains(action.astype(np.float32))
    assert [s.shape for s in state] == [(1, 16), (1, 4), (1, 1)]
    actions, state = model.predict(np.stack([obs] * 3))
    assert actions.shape == (3, 1) and [s.shape for s in state] == [(3, 16), (3, 4), (3, 1)]
    assert np.all(np.abs(actions) <= 2.0)  # env scale: Pendulum's bounds are ±2


def test_episode_start_resets_only_its_env(model):
    obs = np.random.default_rng(0).normal(size=(2, 3)).astype(np.float32)
    _, state = model.predict(obs, deterministic=True)
    fresh, fresh_state = model.predict(obs, state=None, deterministic=True)
    reset, _ = model.predict(obs, state=state, episode_start=np.array([True, False]), deterministic=True)
    carried, carried_state = model.predict(obs, state=state, episode_start=np.array([False, False]), deterministic=True)
    np.testing.assert_array_equal(reset[0], fresh[0])
    np.testing.assert_array_equal(reset[1], carried[1])
    assert not np.allclose(fresh_state[0][1], carried_state[0][1])  # the latent really carries information


def test_predict_is_pure(model):
    obs = np.zeros((1, 3), np.float32)
    state = model.policy.initial_state(1)
    state = (state[0] + 0.5, state[1] + 0.5, state[2] + 0.5)
    copies = [s.copy() for s in state]
    first = model.predict(obs, state=state, episode_start=np.array([False]), deterministic=True)[0]
    second = model.predict(obs, state=state, episode_start=np.array([False]), deterministic=True)[0]
    np.testing.assert_array_equal(first, second)
    for original, copy in zip(state, copies, strict=True):
        np.testing.assert_array_equal(original, copy)


def test_predict_acts_in_eval_mode_and_switches_only_once(model, monkeypatch):
    model.policy.set_training_mode(True)  # as train() leaves it
    switches = []
    set_training_mode = model.policy.set_training_mode
    monkeypatch.setattr(model.policy, "set_training_mode", lambda mode: switches.append(mode) or set_training_mode(mode))
    obs = np.zeros((1, 3), np.float32)
    first, _ = model.predict(obs, deterministic=True)
    assert not any(module.training for module in model.policy.modules())
    second, _ = model.predict(obs, deterministic=True)
    assert switches == [False]  # the second call finds every module in eval mode already
    np.testing.assert_array_equal(first, second)


def test_bad_state_raises(model):
    with pytest.raises(ValueError, match="shapes"):
        model.predict(np.zeros((2, 3), np.float32), state=model.policy.initial_state(1))
    with pytest.raises(ValueError, match=r"tuple \(h, s, a_prev\)"):
        model.predict(np.zeros(3, np.float32), state=np.zeros(3))


def test_evaluate_policy_threads_the_state():
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS)
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    seen = []
    predict = model.predict

    def spy(obs, state=None, episode_start=None, deterministic=False):
        seen.append(state is None)
        return predict(obs, state=state, episode_start=episode_start, deterministic=deterministic)

    model.predict = spy
    rewards, lengths = evaluate_policy(model, env, n_eval_episodes=2, return_episode_rewards=True)
    assert len(rewards) == 2 and lengths == [200, 200]
    assert seen[0] and not any(seen[1:])  # fresh state once, then the returned state every step


def test_image_observations_channel_last_are_accepted():
    env = FakeImageEnv(screen_height=64, screen_width=64, n_channels=3, discrete=False)
    model = DBD("CnnPolicy", env, **TINY_ALGO_KWARGS)
    obs, _ = env.reset()
    assert obs.shape == (64, 64, 3)
    action, state = model.predict(obs, deterministic=True)
    assert action.shape == env.action_space.shape and state[0].shape == (1, 16)


# Versions of stable-baselines3's tests/test_predict.py (test_auto_wrap, test_predict) with DBD in place of SAC/TD3.
@pytest.mark.parametrize("env_id", ["Pendulum-v1", "MountainCarContinuous-v0"])
def test_sb3_auto_wrap(env_id):
    model = DBD("MlpPolicy", gym.make(env_id), **{**TINY_ALGO_KWARGS, "learning_starts": 50, "train_freq": 8})
    model.learn(100)
    assert model.get_env().num_envs == 1 and model._n_updates > 0


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "MountainCarContinuous-v0"])
def test_sb3_predict(env_id):
    env = gym.make(env_id)
    vec_env = DummyVecEnv([lambda: gym.make(env_id) for _ in range(2)])
    model = DBD("MlpPolicy", env_id, **TINY_ALGO_KWARGS)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs)
    assert isinstance(action, np.ndarray) and action.shape == env.action_space.shape
    assert env.action_space.contains(action.astype(env.action_space.dtype))
    vec_env_obs = vec_env.reset()
    actions, _ = model.predict(vec_env_obs)
    assert actions.shape == (2, *env.action_space.shape)
    assert all(env.action_space.contains(a.astype(env.action_space.dtype)) for a in actions)
    deterministic = [model.predict(vec_env_obs, deterministic=True)[0] for _ in range(2)]
    np.testing.assert_array_equal(*deterministic)


def test_a_nan_observation_and_a_wrong_number_of_episode_starts_are_named(model):
    observations = np.zeros((2, 3), dtype=np.float32)
    observations[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"1 NaN or infinite entries \(env \[1\], observation shape \(3,\)\)"):
        model.predict(observations)
    with pytest.raises(ValueError, match=r"one flag per env, 2 for this observation batch; got shape \(3,\)"):
        model.predict(np.zeros((2, 3), dtype=np.float32), episode_start=np.array([True, False, True]))
    actions, _ = model.predict(np.zeros((2, 3), dtype=np.float32), episode_start=[True, False])
    assert actions.shape == (2, 1)
