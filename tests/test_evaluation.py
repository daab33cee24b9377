"""Evaluation helpers, the held-out evaluation callback and scripts/evaluate.py."""

import json
import runpy
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import VecFrameStack

from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD
from sb3_dbd.callbacks import HeldOutEvalCallback, _mirror_wrappers, ProgressCSVCallback, training_env_id, training_env_kwargs
from sb3_dbd.evaluation import (
    collect_latents,
    evaluate,
    evaluate_returns,
    frames_stacked,
    heldout_env_id,
    representation_metrics,
    stack_frames_as_trained,
)

REPO = Path(__file__).resolve().parents[1]
EPISODE_LENGTH = 7
PIXEL_TEST_ID = "sb3_dbd/cartpole-balance-video-test-v0"


class CounterEnv(gym.Env):
    """Reward 1 per step, episodes of 7 steps; obs and ``info["state"]`` both encode ``(t, episode)``."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, length: int = EPISODE_LENGTH, render_mode=None):
        self.render_mode = render_mode
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.length = length
        self.episode = -1
        self.t = 0

    def _state(self):
        return np.array([self.t, self.episode], dtype=np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        return self._state().astype(np.float32), {"state": self._state()}

    def step(self, action):
        self.t += 1
        return self._state().astype(np.float32), 1.0, False, self.t >= self.length, {"state": self._state()}


for split in ("train", "test"):
    gym.register(f"tests/counter-video-{split}-v0", entry_point=CounterEnv)


@pytest.fixture(scope="module")
def counter_model():
    return DBD("MlpPolicy", CounterEnv(), seed=0, **TINY_ALGO_KWARGS)


@pytest.mark.parametrize(
    "train_id, expected",
    [
        ("sb3_dbd/cartpole-swingup-video-train-v0", "sb3_dbd/cartpole-swingup-video-test-v0"),
        ("sb3_dbd/cartpole-swingup-video-test-v0", "sb3_dbd/cartpole-swingup-video-test-v0"),
        ("sb3_dbd/cup-catch-v0", "sb3_dbd/cup-catch-video-test-v0"),
        ("tests/counter-video-train-v0", "tests/counter-video-test-v0"),
    ],
)
def test_heldout_env_id(train_id, expected):
    assert heldout_env_id(train_id) == expected
    assert expected in gym.registry


def test_heldout_env_id_fails_clearly():
    with pytest.raises(ValueError, match="eval_env_id"):
        heldout_env_id("Pendulum-v1")


def test_evaluate_returns_discounts_per_episode(counter_model):
    gamma = 0.9
    results = evaluate_returns(counter_model, CounterEnv(), n_eval_episodes=3, gamma=gamma)
    np.testing.assert_allclose(results.returns, [EPISODE_LENGTH] * 3)
    np.testing.assert_allclose(results.discounted_returns, [(1 - gamma**EPISODE_LENGTH) / (1 - gamma)] * 3)
    np.testing.assert_array_equal(results.lengths, [EPISODE_LENGTH] * 3)
    # The model's gamma by default, and episodes spread over a VecEnv.
    vec_results = evaluate_returns(counter_model, make_vec_env(CounterEnv, n_envs=2), n_eval_episodes=5)
    assert len(vec_results.returns) == 5
    np.testing.assert_allclose(vec_results.discounted_returns, (1 - counter_model.gamma**EPISODE_LENGTH) / (1 - 0.99))


def test_collect_latents_is_aligned_with_states(counter_model):
    n_steps = 2 * EPISODE_LENGTH + 3  # crosses two automatic resets
    latents, states = collect_latents(counter_model, CounterEnv(), n_steps=n_steps)
    assert latents.shape == (n_steps, 4) and states.shape == (n_steps, 2)
    # Row k is the k-th observation: t runs 0..6 in each episode, starting again after every reset.
    np.testing.assert_array_equal(states[:, 0], np.arange(n_steps) % EPISODE_LENGTH)
    np.testing.assert_array_equal(states[:, 1], np.arange(n_steps) // EPISODE_LENGTH)
    # The latent is the posterior state[1] that predict() returns for the same observation.
    state, obs = None, np.zeros((1, 2), dtype=np.float32)
    _, state = counter_model.predict(obs, state=state, episode_start=np.ones(1, dtype=bool), deterministic=True)
    np.testing.assert_allclose(latents[0], state[1][0], rtol=1e-5, atol=1e-6)

    full, _ = collect_latents(counter_model, make_vec_env(CounterEnv, n_envs=2), n_steps=5, feature="full")
    assert full.shape == (5, 4 + 16)  # [s, h]
    with pytest.raises(ValueError, match="feature"):
        collect_latents(counter_model, CounterEnv(), n_steps=5, feature="h")


def test_collect_latents_on_pixel_env():
    env = gym.make(PIXEL_TEST_ID, max_episode_steps=30)
    model = DBD("CnnPolicy", env, seed=0, **TINY_ALGO_KWARGS)
    latents, states = collect_latents(model, env, n_steps=12)
    assert latents.shape == (12, 4)
    assert states.shape == (12, 4)  # cartpole: cart position, pole angle and their velocities
    results = evaluate(model, env, n_eval_episodes=1, collect_latents=True)
    assert results.latents.shape[0] == results.states.shape[0] == results.lengths[0] == 30
    env.close()


def test_representation_metrics_subsample():
    rng = np.random.default_rng(0)
    states = rng.normal(size=(300, 3))
    metrics = representation_metrics(states @ rng.normal(size=(3, 5)), states, max_samples=100)
    assert set(metrics) == {"rank_correlation", "order_distance", "linear_probe_r2"}
    assert metrics["linear_probe_r2"] > 0.99 and metrics["rank_correlation"] > 0.5


def test_heldout_callback_logs_and_writes(tmp_path):
    env = make_vec_env("tests/counter-video-train-v0", n_envs=1, seed=0)
    assert training_env_id(env) == "tests/counter-video-train-v0"
    model = DBD("MlpPolicy", env, seed=0, **TINY_ALGO_KWARGS)
    model.set_logger(configure(None, [""]))
    callback = HeldOutEvalCallback(eval_freq=60, n_eval_episodes=2, log_path=str(tmp_path), verbose=0)
    model.learn(150, callback=[callback, ProgressCSVCallback(str(tmp_path))])
    assert callback.eval_env_id == "tests/counter-video-test-v0"

    progress = pd.read_csv(tmp_path / "progress.csv")
    keys = ["mean_reward", "std_reward", "mean_discounted_reward", "mean_ep_length"]
    keys += ["rank_correlation", "order_distance", "linear_probe_r2"]
    for key in keys:
        assert f"eval/heldout/{key}" in progress.columns, key
    rows = progress.dropna(subset=["eval/heldout/mean_reward"])
    assert rows["time/total_timesteps"].tolist() == [60, 120, 150]  # every 60 steps, and at the end
    np.testing.assert_allclose(rows["eval/heldout/mean_reward"], EPISODE_LENGTH)

    with np.load(tmp_path / "heldout_evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [60, 120, 150])
        assert data["results"].shape == data["ep_lengths"].shape == data["discounted_results"].shape == (3, 2)
    with np.load(tmp_path / "latents.npz") as data:
        assert data["latents"].shape == (2 * EPISODE_LENGTH, 4)
        assert data["states"].shape == (2 * EPISODE_LENGTH, 2)


def test_training_env_kwargs_are_those_beyond_the_registration():
    train_id = "sb3_dbd/cartpole-balance-video-train-v0"
    assert training_env_kwargs(make_vec_env(train_id, n_envs=1)) == {}
    env = make_vec_env(train_id, n_envs=1, env_kwargs={"action_repeat": 8, "size": 48, "max_episode_steps": 30})
    assert training_env_kwargs(env) == {"action_repeat": 8, "size": 48, "max_episode_steps": 30}
    # What chooses the distractors, and the seed, is never handed on to a held-out env.
    env = make_vec_env(train_id, n_envs=1, env_kwargs={"split": "test", "distractor": "none", "seed": 3})
    assert training_env_kwargs(env) == {}
    assert training_env_kwargs(make_vec_env(CounterEnv, n_envs=1)) == {}  # not made from an id


def test_heldout_callback_builds_the_eval_env_like_the_training_env():
    env = make_vec_env("tests/counter-video-train-v0", n_envs=1, seed=0, env_kwargs={"length": 4})
    model = DBD("MlpPolicy", env, seed=0, **TINY_ALGO_KWARGS)
    model.set_logger(configure(None, [""]))
    callback = HeldOutEvalCallback(eval_freq=40, n_eval_episodes=2, representation_metrics=False, verbose=0)
    model.learn(40, callback=callback)
    assert callback.eval_env_kwargs == {"length": 4}
    np.testing.assert_array_equal(callback.evaluations_length[-1], [4, 4])  # the held-out episodes are 4 steps too

    explicit = HeldOutEvalCallback(
        eval_freq=40, n_eval_episodes=1, representation_metrics=False, eval_env_kwargs={}, verbose=0
    )
    model.learn(40, callback=explicit)
    np.testing.assert_array_equal(explicit.evaluations_length[-1], [EPISODE_LENGTH])  # {} means the registered env


def test_heldout_eval_env_stacks_frames_like_the_training_env():
    training_env = VecFrameStack(make_vec_env(CounterEnv, n_envs=1), 2)
    eval_env = _mirror_wrappers(training_env, make_vec_env(CounterEnv, n_envs=1))
    assert isinstance(eval_env, VecFrameStack) and eval_env.stacked_obs.n_stack == 2
    assert eval_env.observation_space == training_env.observation_space


def test_heldout_callback_without_metrics_or_files():
    model = DBD("MlpPolicy", CounterEnv(), seed=0, **TINY_ALGO_KWARGS)
    model.set_logger(configure(None, [""]))
    callback = HeldOutEvalCallback(
        eval_env_id="tests/counter-video-test-v0", eval_freq=50, n_eval_episodes=1, representation_metrics=False, verbose=0
    )
    model.learn(100, callback=callback)
    assert callback.evaluations_timesteps == [50, 100]
    assert callback.last_results.latents is None
    assert "eval/heldout/rank_correlation" not in model.logger.name_to_value


def test_heldout_callback_needs_a_counterpart():
    model = DBD("MlpPolicy", CounterEnv(), seed=0, **TINY_ALGO_KWARGS)  # env made from a class: no id
    with pytest.raises(ValueError, match="eval_env_id"):
        model.learn(10, callback=HeldOutEvalCallback(verbose=0))


def test_frames_stacked_from_the_model_channels():
    image = spaces.Box(0, 255, (64, 64, 3), np.uint8)
    stacked = spaces.Box(0, 255, (9, 64, 64), np.uint8)  # three frames, transposed as SB3 stores them
    assert frames_stacked(stacked, image) == 3
    assert frames_stacked(spaces.Box(0, 255, (3, 64, 64), np.uint8), image) == 1
    assert frames_stacked(spaces.Box(-1, 1, (5,)), spaces.Box(-1, 1, (5,))) == 1
    with pytest.raises(ValueError, match="not a stack"):
        frames_stacked(spaces.Box(0, 255, (4, 64, 64), np.uint8), image)


def test_stack_frames_as_trained_wraps_only_where_the_model_takes_a_stack():
    env = make_vec_env("sb3_dbd/cartpole-balance-video-train-v0", n_envs=1, env_kwargs={"max_episode_steps": 5})
    stacked_space = spaces.Box(0, 255, (9, 64, 64), np.uint8)
    stacked = stack_frames_as_trained(env, stacked_space)
    assert isinstance(stacked, VecFrameStack) and stacked.observation_space.shape == (64, 64, 9)
    assert stack_frames_as_trained(env, stacked_space, frame_stack=3).observation_space.shape == (64, 64, 9)
    assert stack_frames_as_trained(env, spaces.Box(0, 255, (3, 64, 64), np.uint8)) is env
    with pytest.raises(ValueError, match=r"takes 3 stacked frame\(s\) .* not 2: pass 3"):
        stack_frames_as_trained(env, stacked_space, frame_stack=2)
    env.close()


def test_evaluate_script_writes_json(tmp_path, monkeypatch, capsys):
    env = gym.make("sb3_dbd/cartpole-balance-video-train-v0", max_episode_steps=20)
    model = DBD("CnnPolicy", env, seed=0, **TINY_ALGO_KWARGS)
    model_path = tmp_path / "model.zip"
    model.save(model_path)
    (tmp_path / "run.json").write_text(json.dumps({"algo": "dbd", "env_id": "sb3_dbd/cartpole-balance-video-train-v0"}))
    # The held-out env by default: 3 episodes, cut to 20 steps so that the test stays fast.
    gym.register("tests/cartpole-balance-short-v0", entry_point=lambda: gym.make(PIXEL_TEST_ID, max_episode_steps=20))
    monkeypatch.setattr(sys, "argv", ["evaluate.py", str(model_path), "-n", "3", "--env", "tests/cartpole-balance-short-v0"])
    runpy.run_path(str(REPO / "scripts" / "evaluate.py"), run_name="__main__")
    report = json.loads((tmp_path / "evaluation_tests-cartpole-balance-short-v0.json").read_text())
    assert report["n_episodes"] == 3 and report["ep_length"]["mean"] == 20
    assert report["gamma"] == model.gamma and report["deterministic"] is True
    assert report["train_env_id"] == "sb3_dbd/cartpole-balance-video-train-v0"
    returns, discounted = np.array(report["returns"]), np.array(report["discounted_returns"])
    assert report["return"]["mean"] == pytest.approx(returns.mean())
    assert report["discounted_return"]["std"] == pytest.approx(discounted.std())
    assert np.all(discounted <= returns + 1e-9)
    assert "discounted return" in capsys.readouterr().out


def test_evaluate_script_default_env_is_heldout(tmp_path):
    sys.path.insert(0, str(REPO / "scripts"))
    try:
        import evaluate as evaluate_script
    finally:
        sys.path.pop(0)
    (tmp_path / "run.json").write_text(json.dumps({"algo": "dreamer", "env_id": "sb3_dbd/walker-walk-video-train-v0"}))
    trained = evaluate_script.read_trained_env(tmp_path / "model.zip")
    assert heldout_env_id(trained.env_id) == "sb3_dbd/walker-walk-video-test-v0" and trained.algo == "dreamer"
    assert evaluate_script.read_trained_env(tmp_path / "sub" / "nothing" / "model.zip") == evaluate_script.TrainedEnv()


def test_evaluate_script_stacks_frames_and_passes_env_kwargs(tmp_path, monkeypatch):
    """A model trained on 2 stacked frames is evaluated on 2 stacked frames, in the env made with ``--env-kwargs``."""
    env = VecFrameStack(make_vec_env(PIXEL_TEST_ID, n_envs=1, env_kwargs=dict(max_episode_steps=10)), 2)
    model_path = tmp_path / "model.zip"
    DBD("CnnPolicy", env, seed=0, **TINY_ALGO_KWARGS).save(model_path)
    argv = ["evaluate.py", str(model_path), "-n", "2", "--env", PIXEL_TEST_ID]
    monkeypatch.setattr(sys, "argv", [*argv, "--env-kwargs", "{'max_episode_steps': 10, 'action_repeat': 8}"])
    runpy.run_path(str(REPO / "scripts" / "evaluate.py"), run_name="__main__")
    report = json.loads((tmp_path / "evaluation_sb3_dbd-cartpole-balance-video-test-v0.json").read_text())
    assert report["frame_stack"] == 2 and report["env_kwargs"] == {"max_episode_steps": 10, "action_repeat": 8}
    assert report["ep_length"]["mean"] == 10
    # At most 1 per physics step: above 2 per agent step the action repeat was 8, not the default 2.
    assert 20 < min(report["returns"]) <= 80 + 1e-6


def test_evaluate_script_finds_a_run_folders_final_model_and_says_what_it_looked_for(tmp_path):
    sys.path.insert(0, str(REPO / "scripts"))
    try:
        import evaluate as evaluate_script
    finally:
        sys.path.pop(0)
    run = tmp_path / "sb3_dbd-cartpole-balance-video-train-v0_1"
    run.mkdir()
    with pytest.raises(
        SystemExit, match=r"folder without the run's final model sb3_dbd-cartpole-balance-video-train-v0\.zip; it holds no"
    ):
        evaluate_script.resolve_model(run)
    (run / "rl_model_100_steps.zip").write_bytes(b"")
    (run / "best_model.zip").write_bytes(b"")
    with pytest.raises(SystemExit, match=r"its models: best_model\.zip, rl_model_100_steps\.zip \(pass one of them\)"):
        evaluate_script.resolve_model(run)
    final = run / "sb3_dbd-cartpole-balance-video-train-v0.zip"
    final.write_bytes(b"")
    assert evaluate_script.resolve_model(run) == final
    assert evaluate_script.resolve_model(run / "best_model") == run / "best_model.zip"  # SB3's paths without .zip
    with pytest.raises(SystemExit, match=r"no model file .*nothing \(looked for .*nothing and .*nothing\.zip\)"):
        evaluate_script.resolve_model(run / "nothing")
