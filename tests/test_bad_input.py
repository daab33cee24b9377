"""Bad input is refused at the earliest point with a message naming what was wrong: hyperparameters at construction,
non-finite data when it is stored, mismatched files when they are loaded."""

import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import FakeImageEnv
from stable_baselines3.common.vec_env import DummyVecEnv

from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD, Dreamer
from sb3_dbd.buffers import SequenceReplayBuffer, available_memory


def make(algo=DBD, env="Pendulum-v1", **kwargs):
    return algo("MlpPolicy", env, **{**TINY_ALGO_KWARGS, **kwargs})


@pytest.mark.parametrize(
    ("name", "value", "expected"),
    [
        ("max_grad_norm", -1.0, "a finite number > 0"),
        ("max_grad_norm", 0.0, "a finite number > 0"),
        ("max_grad_norm", float("nan"), "a finite number > 0"),
        ("batch_size", 0, "an integer >= 1"),
        ("batch_size", -1, "an integer >= 1"),
        ("batch_size", 2.5, "an integer >= 1"),
        ("sequence_length", 1, "an integer >= 2"),
        ("buffer_size", 0, "an integer >= 1"),
        ("buffer_size", 1e5, "an integer >= 1"),
        ("learning_starts", -1, "an integer >= 0"),
        ("imagination_horizon", 0, "an integer >= 1"),
        ("target_update_interval", 0, "an integer >= 1"),
        ("gradient_steps", 0, "an integer >= 1, or -1"),
        ("gradient_steps", -2, "an integer >= 1, or -1"),
        ("train_freq", 0, "an integer >= 1 or a tuple"),
        ("train_freq", (4, "epoch"), "an integer >= 1 or a tuple"),
        ("train_freq", (0, "step"), "an integer >= 1 or a tuple"),
        ("gamma", 1.5, r"in \[0, 1\]"),
        ("gamma", -0.1, r"in \[0, 1\]"),
        ("td_lambda", 1.01, r"in \[0, 1\]"),
        ("kl_balance", float("nan"), r"in \[0, 1\]"),
        ("tau", 0.0, r"in \(0, 1\]"),
        ("return_scale_decay", 1.0, r"in \[0, 1\)"),
        ("bisim_gamma", 1.0, r"in \[0, 1\) or None"),
        ("learning_rate", -6e-4, "a finite number >= 0"),
        ("learning_rate", lambda _: -1e-3, "a finite number >= 0"),
        ("actor_learning_rate", -8e-5, "a finite number >= 0"),
        ("critic_learning_rate", float("inf"), "a finite number >= 0"),
        ("kl_free_nats", -1.0, "a finite number >= 0"),
        ("kl_coef", float("inf"), "a finite number >= 0"),
        ("reward_coef", -1.0, "a finite number >= 0"),
        ("bisim_coef", -0.5, "a finite number >= 0"),
        ("reconstruction_coef", -1.0, "a finite number >= 0"),
        ("bisim_reward_scale", -1.0, "a finite number >= 0"),
        ("actor_entropy_coef", -1e-3, "a finite number >= 0"),
        ("exploration_noise", -0.3, "a finite number >= 0"),
    ],
)
def test_out_of_range_hyperparameters_fail_at_construction_naming_the_argument_and_range(name, value, expected):
    with pytest.raises(ValueError, match=rf"^{name} must be {expected}.*, got "):
        make(**{name: value})


def test_dreamer_with_gamma_above_one_fails_at_construction():
    with pytest.raises(ValueError, match=r"gamma must be in \[0, 1\], got 1.5"):
        make(Dreamer, gamma=1.5)


def test_sequence_length_is_checked_before_the_options_compared_with_it():
    with pytest.raises(ValueError, match=r"^sequence_length must be an integer >= 2, got 0$"):
        make(sequence_length=0)


def test_gamma_one_is_refused_only_where_the_bisimulation_metric_uses_it():
    with pytest.raises(ValueError, match="gamma=1 cannot be the discount of the bisimulation metric"):
        make(gamma=1.0)
    assert make(gamma=1.0, bisim_gamma=0.9).gamma == 1.0
    assert make(Dreamer, gamma=1.0).gamma == 1.0


def test_range_boundaries_are_accepted():
    model = make(
        gamma=0.0,
        td_lambda=1.0,
        kl_balance=1.0,
        tau=1.0,
        return_scale_decay=0.0,
        gradient_steps=-1,
        train_freq=(1, "episode"),
        learning_starts=0,
        kl_free_nats=0.0,
        exploration_noise=0.0,
        bisim_gamma=0.0,
        buffer_size=np.int64(2000),
        learning_rate=lambda progress: 1e-3 * progress,
        actor_learning_rate=0.0,  # a frozen actor, as rl_zoo3's enjoy loads models
    )
    assert model.train_freq.frequency == 1 and model.train_freq.unit.value == "episode"


class CorruptAt(gym.Wrapper):
    """Pendulum whose reward (or first observation value) becomes ``value`` at step ``step`` (1-based)."""

    def __init__(self, env, step, value, field):
        super().__init__(env)
        self.step_count, self.bad_step, self.value, self.field = 0, step, value, field

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.step_count += 1
        if self.step_count == self.bad_step:
            if self.field == "reward":
                reward = self.value
            else:
                obs = obs.copy()
                obs[0] = self.value
        return obs, reward, terminated, truncated, info


@pytest.mark.parametrize(("field", "value", "what"), [("reward", float("nan"), "reward"), ("obs", np.inf, "next observation")])
def test_non_finite_rewards_and_observations_fail_when_stored_naming_env_and_step(field, value, what):
    env = DummyVecEnv([lambda: gym.make("Pendulum-v1"), lambda: CorruptAt(gym.make("Pendulum-v1"), 7, value, field)])
    model = make(env=env, learning_starts=1000)
    with pytest.raises(ValueError, match=rf"^Non-finite {what} \({value}\) from env 1 at step 7 "):
        model.learn(20)
    assert model.replay_buffer.n_steps_added == 6  # nothing of step 7 was stored
    assert model.replay_buffer.pos.tolist() == [7, 7]  # a first entry and six steps per env
    assert model._n_updates == 0


def test_non_finite_first_observation_is_refused_by_the_buffer():
    buffer = SequenceReplayBuffer(100, spaces.Box(-1, 1, (2,)), spaces.Box(-1, 1, (1,)), sequence_length=4, n_envs=2)
    obs = np.array([[0.0, 0.0], [np.nan, 0.0]], np.float32)
    with pytest.raises(ValueError, match=r"Non-finite first observation \(nan\) from env 1 at step 1 "):
        buffer.add(obs, np.zeros((2, 2)), np.zeros((2, 1)), np.zeros(2), np.zeros(2), [{}, {}])
    assert buffer.size() == 0 and buffer.n_steps_added == 0


def test_buffer_larger_than_the_available_memory_warns_with_the_figure():
    image = spaces.Box(0, 255, (3, 64, 64), np.uint8)
    action = spaces.Box(-1, 1, (1,), np.float32)
    capacity = 2 * available_memory() // 12_299 + 1
    with pytest.warns(UserWarning, match=r"needs \d+\.\d\d GB at its capacity of .* GB of memory available") as record:
        buffer = SequenceReplayBuffer(capacity, image, action, sequence_length=8)
    assert buffer.entry_nbytes == 3 * 64 * 64 + 4 + 4 + 3  # image, action, reward and three flags
    assert f"{buffer.capacity_nbytes / 1e9:.2f} GB" in str(record[0].message)
    assert buffer.nbytes == 0  # nothing was allocated
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        SequenceReplayBuffer(10_000, image, action, sequence_length=8)


def test_load_replay_buffer_checks_the_observation_and_action_spaces(tmp_path):
    vector = make(learning_starts=1000)
    vector.learn(20)
    vector.save_replay_buffer(tmp_path / "vector.pkl")
    pixels = DBD(
        "CnnPolicy", FakeImageEnv(screen_height=64, screen_width=64, n_channels=3, discrete=False), **TINY_ALGO_KWARGS
    )
    own = pixels.replay_buffer
    with pytest.raises(ValueError, match=r"holds observations of shape \(3,\) \(float32\).*shape \(3, 64, 64\) \(uint8\)"):
        pixels.load_replay_buffer(tmp_path / "vector.pkl")
    assert pixels.replay_buffer is own
    two_envs = make(env=make_vec_env("Pendulum-v1", n_envs=2))
    with pytest.raises(ValueError, match=r"from 1 env\(s\); .* from 2 env\(s\)"):
        two_envs.load_replay_buffer(tmp_path / "vector.pkl")


def test_load_of_a_sac_zip_says_it_holds_a_sac_model(tmp_path):
    SAC("MlpPolicy", "Pendulum-v1", buffer_size=100).save(tmp_path / "sac")
    with pytest.raises(ValueError, match=r"sac\.zip holds a SAC model .* not a DBD model: load it with SAC\.load"):
        DBD.load(tmp_path / "sac.zip")
    with pytest.raises(ValueError, match="not a Dreamer model"):
        Dreamer.load(tmp_path / "sac")


def filled(**kwargs):
    model = make(learning_starts=1000, **kwargs)
    model.learn(40)
    return model


def test_non_finite_loss_from_non_finite_inputs_says_so():
    model = filled()
    model.replay_buffer.rewards[:] = np.nan  # as an old buffer file or bad normalisation statistics could hold
    before = [p.detach().clone() for p in model.policy.parameters()]
    with pytest.raises(ValueError, match=re.escape("The inputs were non-finite: the sampled rewards hold NaN or inf")):
        model.train(gradient_steps=1, batch_size=4)
    assert all(th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))


def test_non_finite_loss_from_finite_inputs_advises_on_the_optimisation():
    model = filled()
    with th.no_grad():
        next(model.world_model.reward_head.parameters()).fill_(np.nan)
    with pytest.raises(ValueError, match=r"reward_loss=nan.*The inputs were finite: try a lower learning rate"):
        model.train(gradient_steps=1, batch_size=4)
