"""scripts/probe_action_scale.py: returns with a policy's pushes shrunk toward the centre of the action space."""

import runpy
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack

from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "probe_action_scale.py"


@pytest.fixture(scope="module")
def probe():
    return runpy.run_path(str(SCRIPT))  # the script's functions, without running main()


class _ActionRecordingEnv(gym.Env):
    """Episodes of 4 steps; the reward is minus the distance of the action from the centre (1) of ``[-2, 4]``."""

    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.Box(-2.0, 4.0, (1,), np.float32)

    def __init__(self):
        self.actions: list[float] = []
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.uniform(-1, 1, 2).astype(np.float32), {}

    def step(self, action):
        self.actions.append(float(action[0]))
        self.t += 1
        observation = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return observation, -abs(float(action[0]) - 1.0), False, self.t == 4, {}


class _StateSpy:
    """A real model whose ``predict`` calls are recorded, to see the latent that the probe hands back."""

    def __init__(self, model):
        self.model, self.policy, self.calls = model, model.policy, []

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        self.calls.append((observation.copy(), state, np.array(episode_start)))
        return self.model.predict(observation, state=state, episode_start=episode_start, deterministic=deterministic)


def test_shrink_moves_actions_toward_the_centre(probe):
    space = spaces.Box(-2.0, 4.0, (2,), np.float32)
    np.testing.assert_allclose(probe["shrink"](np.array([4.0, -2.0]), space, 0.5), [2.5, -0.5])
    np.testing.assert_allclose(probe["shrink"](np.array([4.0, -2.0]), space, 0.0), [1.0, 1.0])
    np.testing.assert_allclose(probe["shrink"](np.array([3.0, 0.0]), space, 1.0), [3.0, 0.0])
    with pytest.raises(ValueError, match=r"scale must be in \[0, 1\], got 1.5"):
        probe["shrink"](np.zeros(2), space, 1.5)


@pytest.mark.parametrize("scale", [1.0, 0.25, 0.0])
def test_random_baseline_returns_and_pushes_are_those_the_env_saw(probe, scale):
    raw = _ActionRecordingEnv()
    result = probe["run_episodes"](DummyVecEnv([lambda: raw]), scale, n_episodes=3, seed=0)
    taken = np.array(raw.actions)
    assert len(taken) == 12 and result.returns.shape == (3,)
    np.testing.assert_allclose(result.returns, -np.abs(taken - 1.0).reshape(3, 4).sum(axis=1), rtol=1e-6)
    np.testing.assert_allclose(result.mean_push, np.mean(np.abs(taken - 1.0) / 3.0), rtol=1e-6)
    assert np.all(np.abs(taken - 1.0) <= 3.0 * scale + 1e-6)
    if scale == 0.0:
        assert result.mean_push == 0.0 and np.all(result.returns == 0.0)
    else:
        assert result.mean_push > 0.1 * scale  # the uniform pushes are not all at the centre


def test_the_policy_acts_shrunk_and_its_latent_carries_the_action_taken(probe):
    raw = _ActionRecordingEnv()
    env = DummyVecEnv([lambda: raw])
    model = DBD("MlpPolicy", env, seed=0, **TINY_ALGO_KWARGS)
    spy = _StateSpy(model)
    result = probe["run_episodes"](env, 0.5, n_episodes=2, model=spy)

    taken = np.array(raw.actions)
    assert len(taken) == 8 and len(spy.calls) == 8
    # Every state after the first of an episode carries the previous step's action as taken, in [-1, 1] units.
    for step in (1, 2, 3, 5, 6, 7):
        np.testing.assert_allclose(spy.calls[step][1][2], [[(taken[step - 1] - 1.0) / 3.0]], rtol=1e-5, atol=1e-6)
    # The actions taken are half of the policy's own: replay the policy on the same inputs to see them.
    for step, (observation, state, episode_start) in enumerate(spy.calls):
        own, _ = model.predict(observation, state=state, episode_start=episode_start, deterministic=True)
        np.testing.assert_allclose(taken[step], 1.0 + 0.5 * (own[0, 0] - 1.0), rtol=1e-5, atol=1e-6)
    assert np.abs(taken - 1.0).max() > 1e-3  # the untrained policy pushes, so the check above has something to check
    np.testing.assert_allclose(result.returns, -np.abs(taken - 1.0).reshape(2, 4).sum(axis=1), rtol=1e-6)


def test_run_episodes_takes_a_single_env(probe):
    env = DummyVecEnv([_ActionRecordingEnv, _ActionRecordingEnv])
    with pytest.raises(ValueError, match="single env, got 2"):
        probe["run_episodes"](env, 1.0, n_episodes=1)


def test_main_stacks_frames_as_the_model_was_trained(tmp_path, monkeypatch, capsys):
    pixel_id, env_kwargs = "sb3_dbd/cartpole-balance-video-test-v0", {"max_episode_steps": 6}
    model = DBD(
        "CnnPolicy", VecFrameStack(make_vec_env(pixel_id, n_envs=1, env_kwargs=env_kwargs), 2), seed=0, **TINY_ALGO_KWARGS
    )
    model.save(tmp_path / "model.zip")
    argv = ["probe_action_scale.py", str(tmp_path / "model.zip"), "--env", pixel_id, "--env-kwargs", repr(env_kwargs)]
    monkeypatch.setattr(sys, "argv", [*argv, "--scales", "1", "0", "--episodes", "1"])
    runpy.run_path(str(SCRIPT), run_name="__main__")  # the stack of two is found from the model's 6 channels
    rows = [line.split() for line in capsys.readouterr().out.strip().splitlines()[2:]]
    assert [row[0] for row in rows] == ["1.00", "0.00"]
    assert float(rows[1][4]) == 0.0 and float(rows[1][8]) == 0.0  # at scale 0 neither policy pushes

    monkeypatch.setattr(sys, "argv", [*argv, "--frame-stack", "1"])
    with pytest.raises(SystemExit):
        runpy.run_path(str(SCRIPT), run_name="__main__")
    assert "takes 2 stacked frame(s)" in capsys.readouterr().err
