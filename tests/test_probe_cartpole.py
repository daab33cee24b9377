"""scripts/probe_cartpole.py: what a cartpole model's state knows about the pole's lean."""

import math
import runpy
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack

from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "probe_cartpole.py"
PIXEL_ID = "sb3_dbd/cartpole-balance-video-train-v0"


@pytest.fixture(scope="module")
def probe():
    return runpy.run_path(str(SCRIPT))  # the script's functions, without running main()


class _StateVectorCartpole(gym.Env):
    """Observations laid out as dm_control cartpole's flattened state: [x, cos θ, sin θ, ẋ, ω]."""

    observation_space = spaces.Box(-np.inf, np.inf, (5,), np.float64)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self):
        self.theta = 0.0

    def _observation(self):
        return np.array([0.5, math.cos(self.theta), math.sin(self.theta), -1.0, 2.0])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.theta = 3 * math.pi / 4
        return self._observation(), {}

    def step(self, action):
        self.theta = -math.pi / 6
        return self._observation(), 0.0, False, False, {}


def test_quantities_match_hand_computed_values_and_unwind_the_angle(probe):
    states = np.array([[1.0, math.pi / 2, 0.0, -2.0], [-0.3, 2 * math.pi + math.pi / 6, 5.0, 3.0]])
    quantities = probe["cartpole_quantities"](states)
    assert tuple(quantities) == probe["QUANTITIES"]
    np.testing.assert_allclose(quantities["x"], [1.0, -0.3])
    np.testing.assert_allclose(quantities["sin θ"], [1.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(quantities["|sin θ|"], [1.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(quantities["cos θ"], [0.0, math.sqrt(3) / 2], atol=1e-12)
    np.testing.assert_allclose(quantities["ω"], [-2.0, 3.0])
    np.testing.assert_allclose(quantities["|ω|"], [2.0, 3.0])
    with pytest.raises(ValueError, match=r"shape \(N, 4\)"):
        probe["cartpole_quantities"](np.zeros((3, 5)))


def test_probe_tells_the_lean_from_its_size(probe):
    rng = np.random.default_rng(0)
    n = 2000
    theta = np.where(np.arange(n) < 1500, rng.uniform(-0.5, 0.5, n), rng.uniform(2.5, 3.5, n))  # 1500 upright
    omega = rng.normal(size=n)
    states = np.stack([rng.normal(size=n), theta, rng.normal(size=n), omega], axis=1)
    sees_the_lean = np.stack([np.sin(theta), np.abs(omega)], axis=1) + 1e-3 * rng.normal(size=(n, 2))
    table, n_upright = probe["probe_table"](sees_the_lean, states)
    assert n_upright == 1500
    assert table["sin θ"][1] > 0.99 and table["|ω|"][1] > 0.99
    assert abs(table["ω"][1]) < 0.05 and abs(table["x"][0]) < 0.05  # independent of what the latent holds
    sees_the_size = np.abs(sees_the_lean)
    table, _ = probe["probe_table"](sees_the_size, states)
    assert table["|sin θ|"][1] > 0.99 and abs(table["sin θ"][1]) < 0.05  # a symmetric lean is invisible to |sin θ|


def test_probe_needs_enough_upright_steps(probe):
    states = np.zeros((50, 4))
    states[:, 1] = math.pi  # never upright
    table, n_upright = probe["probe_table"](np.random.default_rng(0).normal(size=(50, 3)), states)
    assert n_upright == 0 and all(math.isnan(upright) for _, upright in table.values())


def test_state_vector_observations_give_the_physical_state(probe):
    env = probe["StateFromObservation"](_StateVectorCartpole())
    _, info = env.reset(seed=0)
    np.testing.assert_allclose(info["state"], [0.5, 3 * math.pi / 4, -1.0, 2.0])
    *_, info = env.step(np.zeros(1))
    np.testing.assert_allclose(info["state"], [0.5, -math.pi / 6, -1.0, 2.0])
    with pytest.raises(ValueError, match="flattened state vector of 5 entries"):
        probe["StateFromObservation"](gym.make("Pendulum-v1"))


def test_script_stacks_frames_as_the_model_was_trained(tmp_path, monkeypatch, capsys):
    env = VecFrameStack(DummyVecEnv([lambda: gym.make(PIXEL_ID, max_episode_steps=20)]), 2)
    DBD("CnnPolicy", env, seed=0, **TINY_ALGO_KWARGS).save(tmp_path / "model.zip")
    argv = ["probe_cartpole.py", str(tmp_path / "model.zip"), "--env", PIXEL_ID, "--env-kwargs", "{'max_episode_steps': 20}"]
    monkeypatch.setattr(sys, "argv", [*argv, "--steps", "40"])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    assert "40 steps of its policy" in capsys.readouterr().out


def test_script_prints_one_row_per_quantity(tmp_path, monkeypatch, capsys):
    model = DBD("CnnPolicy", gym.make(PIXEL_ID, max_episode_steps=20), seed=0, **TINY_ALGO_KWARGS)
    model.save(tmp_path / "model.zip")
    argv = ["probe_cartpole.py", str(tmp_path / "model.zip"), "--env", PIXEL_ID, "--env-kwargs", "{'max_episode_steps': 20}"]
    monkeypatch.setattr(sys, "argv", [*argv, "--steps", "60"])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    lines = capsys.readouterr().out.strip().splitlines()
    assert "60 steps of its policy" in lines[0] and "near upright" in lines[0]
    rows = [line.rsplit(maxsplit=2) for line in lines[2:]]
    assert [name.strip() for name, _, _ in rows] == ["x", "sin θ", "|sin θ|", "cos θ", "ω", "|ω|"]
    assert all(float(everywhere) <= 1.0 for _, everywhere, _ in rows)
