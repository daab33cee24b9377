"""DeepMind Control tasks observed from states, the distractor dimensions, and the state ids' zoo blocks."""

import argparse
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml
from dm_control import suite
from gymnasium.utils.env_checker import check_env as gymnasium_check_env
from stable_baselines3.common.env_checker import check_env

import sb3_dbd  # noqa: F401  (registers the ids)
from sb3_dbd.envs import STATE_ENV_IDS, STATE_TASKS, DistractorDims, make_dmc_env, make_state_env
from sb3_dbd.envs.distractors import GaussianNoise, RandomWalk, Sines
from sb3_dbd.envs.dmc import resolve_domain

REPO = Path(__file__).resolve().parents[1]
DISTRACTED_IDS = {
    "gaussian": "sb3_dbd/cartpole-swingup_sparse-state-noise32-v0",
    "random_walk": "sb3_dbd/cartpole-swingup_sparse-state-randomwalk32-v0",
    "sine": "sb3_dbd/cartpole-swingup_sparse-state-sine32-v0",
}
# The task's observation keys, in the order of its observation spec (docs/envs.md).
OBSERVATION_KEYS = {
    "cartpole": ("position", "velocity"),
    "walker": ("orientations", "height", "velocity"),
    "cheetah": ("position", "velocity"),
    "finger": ("position", "velocity", "touch"),
    "reacher": ("position", "to_target", "velocity"),
    "cup": ("position", "velocity"),
    "pendulum": ("orientation", "velocity"),
}


def rollout(env, actions, seed=3):
    """Observations, rewards and states of one episode from ``reset(seed=seed)``."""
    observation, info = env.reset(seed=seed)
    observations, rewards, states = [observation], [], [info["state"]]
    for action in actions:
        observation, reward, _, _, info = env.step(action)
        observations.append(observation)
        rewards.append(reward)
        states.append(info["state"])
    return np.array(observations), np.array(rewards), np.array(states)


def flat(observation) -> np.ndarray:
    return np.concatenate([np.asarray(value).ravel() for value in observation.values()])


def test_state_ids():
    names = [f"{domain}-{task}" for domain, task in STATE_TASKS]
    assert names == [
        "cartpole-swingup",
        "cartpole-balance",
        "walker-walk",
        "cheetah-run",
        "finger-spin",
        "reacher-easy",
        "cup-catch",
        "cartpole-swingup_sparse",
        "pendulum-swingup",
    ]
    assert STATE_ENV_IDS == (*(f"sb3_dbd/{name}-state-v0" for name in names), *DISTRACTED_IDS.values())
    assert gym.spec(DISTRACTED_IDS["random_walk"]).kwargs == {
        "domain": "cartpole",
        "task": "swingup_sparse",
        "distractor": "random_walk",
        "distractor_dims": 32,
    }
    assert gym.spec("sb3_dbd/cup-catch-state-v0").kwargs == {"domain": "cup", "task": "catch"}


@pytest.mark.parametrize("env_id", STATE_ENV_IDS)
def test_check_env(env_id):
    env = gym.make(env_id)
    check_env(env, warn=True)
    with warnings.catch_warnings():  # unbounded boxes (velocities) and the wrappers of gym.make are expected
        warnings.simplefilter("ignore", UserWarning)
        gymnasium_check_env(env)
    n = 37 if env_id in DISTRACTED_IDS.values() else None
    assert env.observation_space.dtype == np.float32 and len(env.observation_space.shape) == 1
    assert n is None or env.observation_space.shape == (n,)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, env.action_space.shape, np.float32)
    env.close()


@pytest.mark.parametrize(("domain", "task"), STATE_TASKS)
def test_observation_is_the_task_observation_in_spec_order(domain, task):
    env = make_state_env(domain, task, action_repeat=1)
    reference = suite.load(resolve_domain(domain), task, task_kwargs={"random": 5})
    spec = reference.observation_spec()
    assert env.observation_keys == tuple(spec) == OBSERVATION_KEYS[domain]
    size = sum(int(np.prod(array.shape)) for array in spec.values())
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (size,), np.float32)
    assert len(env.observation_names) == size
    observation, info = env.reset(seed=5)
    np.testing.assert_array_equal(observation, flat(reference.reset().observation).astype(np.float32))
    action = np.full(env.action_space.shape, 0.3, dtype=np.float32)
    for _ in range(3):
        observation, *_, info = env.step(action)
        expected = flat(reference.step(action).observation)
    assert observation.dtype == np.float32 and observation.shape == (size,)
    np.testing.assert_array_equal(observation, expected.astype(np.float32))
    np.testing.assert_array_equal(info["state"], reference.physics.get_state())
    assert info["state"].dtype == np.float64 and len(env.state_names) == len(info["state"])
    env.close()


def test_cartpole_observation_names_and_state():
    env = make_state_env("cartpole", "swingup_sparse")
    assert env.observation_names == ("position[0]", "position[1]", "position[2]", "velocity[0]", "velocity[1]")
    observation, info = env.reset(seed=0)
    cart, angle, cart_velocity, angular_velocity = info["state"]  # qpos:slider, qpos:hinge_1, qvel:slider, qvel:hinge_1
    expected = [cart, np.cos(angle), np.sin(angle), cart_velocity, angular_velocity]
    np.testing.assert_allclose(observation, expected, rtol=1e-6, atol=1e-6)
    walker = make_state_env("walker", "walk")
    assert walker.observation_names[13:16] == ("orientations[13]", "height", "velocity[0]")


def test_rewards_summed_over_action_repeat_and_time_limit():
    actions = np.random.default_rng(0).uniform(-1, 1, (125, 1)).astype(np.float32)
    env = make_state_env("cartpole", "swingup", action_repeat=8)
    observations, rewards, _ = rollout(env, actions)
    assert env.unwrapped.action_repeat == 8 and env.metadata["render_fps"] == round(1 / (0.01 * 8))
    reference = suite.load("cartpole", "swingup", task_kwargs={"random": 3})
    reference.reset()
    for action, reward, observation in zip(actions[:20], rewards, observations[1:], strict=False):
        expected = sum(reference.step(action).reward for _ in range(8))
        assert reward == pytest.approx(expected, abs=1e-12)
        np.testing.assert_array_equal(observation, flat(reference._task.get_observation(reference.physics)).astype(np.float32))
    env.reset(seed=3)
    for action in actions[:-1]:
        _, _, terminated, truncated, _ = env.step(action)
        assert not terminated and not truncated
    _, _, terminated, truncated, _ = env.step(actions[-1])  # 125 x 8 = the suite's 1000 environment steps
    assert truncated and not terminated
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(actions[0])
    assert gym.make("sb3_dbd/pendulum-swingup-state-v0", action_repeat=4).unwrapped.action_repeat == 4
    assert gym.make("sb3_dbd/pendulum-swingup-state-v0").unwrapped.action_repeat == 2  # as the pixel ids


@pytest.mark.parametrize("distractor", ["none", *DISTRACTED_IDS])
def test_seeding_reproduces_episodes(distractor):
    kwargs = {} if distractor == "none" else {"distractor": distractor, "distractor_dims": 8}
    actions = np.random.default_rng(1).uniform(-1, 1, (30, 1)).astype(np.float32)
    first, second = (rollout(make_state_env("cartpole", "swingup_sparse", **kwargs), actions) for _ in range(2))
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a, b)
    env = make_state_env("cartpole", "swingup_sparse", seed=11, **kwargs)
    initial = env.reset()[0]
    np.testing.assert_array_equal(initial, make_state_env("cartpole", "swingup_sparse", seed=11, **kwargs).reset()[0])
    assert not np.array_equal(env.reset()[0], initial)  # later resets continue the random streams
    assert not np.array_equal(env.reset(seed=12)[0], initial)


@pytest.mark.parametrize("distractor", list(DISTRACTED_IDS))
def test_distractors_leave_the_task_alone_and_ignore_the_agent(distractor):
    actions = np.random.default_rng(2).uniform(-1, 1, (20, 1)).astype(np.float32)
    clean = rollout(make_state_env("cartpole", "swingup_sparse"), actions)
    env = gym.make(DISTRACTED_IDS[distractor])
    observations, rewards, states = rollout(env, actions)
    assert observations.shape == (21, 37) and observations.dtype == np.float32
    np.testing.assert_array_equal(observations[:, :5], clean[0])  # the task's observation first
    np.testing.assert_array_equal(rewards, clean[1])
    np.testing.assert_array_equal(states, clean[2])  # info["state"] is the clean physical state
    assert env.get_wrapper_attr("observation_names")[4:7] == ("velocity[1]", "distractor[0]", "distractor[1]")
    other_actions = rollout(env, -actions)[0]  # the distractor does not depend on what the agent does
    np.testing.assert_array_equal(other_actions[:, 5:], observations[:, 5:])
    assert not np.array_equal(other_actions[:, :5], observations[:, :5])


def autocorrelation(values: np.ndarray, lag: int) -> float:
    """Lag-``lag`` correlation of ``(time, dims)`` values, pooled over the dimensions."""
    centred = values - values.mean(axis=0)
    return float((centred[lag:] * centred[:-lag]).sum() / (centred**2).sum())


def run_process(process, n_steps: int, seed: int = 0) -> np.ndarray:
    first = process.reset(np.random.default_rng(seed))
    return np.array([first, *(process.step() for _ in range(n_steps - 1))])


def test_gaussian_is_white_standard_noise():
    values = run_process(GaussianNoise(64), 2000)  # 128,000 values
    assert values.shape == (2000, 64)
    assert abs(values.mean()) < 0.02 and abs(values.var() - 1.0) < 0.02
    assert abs(autocorrelation(values, 1)) < 0.02
    correlation = np.corrcoef(values.T)[np.triu_indices(64, 1)]
    assert np.abs(correlation).max() < 0.12  # 4.5 standard errors of 1/sqrt(2000)


def test_random_walk_is_autocorrelated_and_bounded():
    process = RandomWalk(64)
    values = run_process(process, 5000)
    assert process.rho == 0.99
    assert autocorrelation(values, 1) > 0.97 and autocorrelation(values, 10) > 0.8
    assert abs(values.var() - 1.0) < 0.15 and np.abs(values).max() < 6  # O(1) however long
    increments = np.diff(values, axis=0)
    assert increments.var() == pytest.approx(2 * (1 - 0.99), rel=0.05)
    # Predictable from its past: the best linear prediction rho * x_t leaves 2% of the variance.
    residual = values[1:] - 0.99 * values[:-1]
    assert residual.var() / values.var() < 0.03
    assert abs(autocorrelation(residual, 1)) < 0.02


def test_sine_follows_its_formula_and_is_drawn_at_reset():
    env = make_state_env("cartpole", "swingup_sparse", distractor="sine", distractor_dims=16)
    action = np.zeros(1, dtype=np.float32)
    observations = [env.reset(seed=4)[0], *(env.step(action)[0] for _ in range(50))]
    process = env.process
    t = np.arange(51)[:, None]
    expected = np.sin(2 * np.pi * process.frequencies * t + process.phases)
    np.testing.assert_allclose(np.array(observations)[:, 5:], expected, atol=1e-6)
    assert np.all((process.frequencies >= 0.01) & (process.frequencies <= 0.1))
    assert np.all((process.phases >= 0) & (process.phases < 2 * np.pi))
    phases = process.phases.copy()
    env.reset()
    assert not np.allclose(process.phases, phases)  # new phases every episode
    env.reset(seed=4)
    np.testing.assert_array_equal(process.phases, phases)  # the same for the same seed
    sines = run_process(Sines(3, min_frequency=0.05, max_frequency=0.05), 41)
    np.testing.assert_allclose(sines[10], -sines[0], atol=1e-12)  # 0.05 cycles per step: a period of 20 steps
    np.testing.assert_allclose(sines[20], sines[0], atol=1e-12)


def test_render():
    env = make_state_env("pendulum", "swingup", render_mode="rgb_array", render_size=32)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8 and frame.std() > 0
    env.close()
    quiet = make_state_env("pendulum", "swingup")
    quiet.reset(seed=0)
    with pytest.warns(UserWarning, match="without a render_mode"):
        assert quiet.render() is None


def test_bad_arguments_raise_clear_errors():
    with pytest.raises(ValueError, match=r"distractor_dims must be 0 or more, got -3"):
        make_state_env("cartpole", "swingup_sparse", distractor="gaussian", distractor_dims=-3)
    with pytest.raises(ValueError, match=r"distractor must be 'none' or one of \('gaussian', 'random_walk', 'sine'\)"):
        make_state_env("cartpole", "swingup_sparse", distractor="pink", distractor_dims=4)
    with pytest.raises(ValueError, match=r"distractor='sine' needs distractor_dims > 0"):
        make_state_env("cartpole", "swingup_sparse", distractor="sine")
    with pytest.raises(ValueError, match=r"distractor_dims=4 needs a distractor: pass distractor='gaussian'"):
        make_state_env("cartpole", "swingup_sparse", distractor_dims=4)
    with pytest.raises(TypeError, match=r"distractor_dims must be an integer, got 2.5"):
        make_state_env("cartpole", "swingup_sparse", distractor="gaussian", distractor_dims=2.5)
    with pytest.raises(ValueError, match=r"Unknown dm_control task 'cartpole'-'jump'; expected one of: .*swingup_sparse"):
        make_state_env("cartpole", "jump")
    with pytest.raises(ValueError, match=r"Unknown dm_control task 'cartpol'-'swingup'; expected one of: .*pendulum-swingup"):
        gym.make("sb3_dbd/cartpole-swingup-state-v0", domain="cartpol")
    with pytest.raises(ValueError, match="action_repeat must be a positive integer"):
        make_state_env("cartpole", "swingup", action_repeat=0)
    with pytest.raises(ValueError, match="DistractorDims needs a 1-D float32 Box observation space"):
        DistractorDims(make_dmc_env("cartpole", "swingup", size=16), 4)
    with pytest.raises(ValueError, match=r"rho must be in \[0, 1\)"):
        RandomWalk(4, rho=1.0)
    with pytest.raises(ValueError, match=r"Need 0 < min_frequency <= max_frequency <= 0\.5"):
        Sines(4, min_frequency=0.2, max_frequency=0.1)
    with pytest.raises(RuntimeError, match="call reset"):
        GaussianNoise(2).step()


# ------------------------------------------------------------------------------------------------ zoo blocks

CONFIGS = ["dbd", "dreamer", "hybrid", "dbd_cpu", "dreamer_cpu", "hybrid_cpu"]


@pytest.mark.parametrize("name", CONFIGS)
def test_every_config_has_a_state_block_per_state_id(name, tmp_path):
    import rl_zoo3

    from sb3_dbd.zoo import ExperimentManager, register

    register()
    path = REPO / "zoo_configs" / f"{name}.yml"
    blocks = yaml.safe_load(path.read_text())
    assert set(STATE_ENV_IDS) <= set(blocks), sorted(set(STATE_ENV_IDS) - set(blocks))
    algo = name.removesuffix("_cpu")
    for env_id in STATE_ENV_IDS:
        manager = ExperimentManager(argparse.Namespace(), algo, env_id, str(tmp_path), config=str(path))
        hyperparams, _ = manager.read_hyperparameters()
        hyperparams, _, callbacks, _ = manager._preprocess_hyperparams(hyperparams)
        action_repeat = manager.env_kwargs["action_repeat"]
        assert manager.eval_env_kwargs == manager.env_kwargs == {"action_repeat": action_repeat}
        assert hyperparams["policy"] == "MlpPolicy" and callbacks == []
        # Dreamer v1's 100 updates per 1,000 frames
        ratio = hyperparams["gradient_steps"] / (hyperparams["train_freq"] * action_repeat)
        assert ratio == pytest.approx(0.1), env_id
        assert hyperparams["learning_starts"] * action_repeat == 5000
        if algo in ("dbd", "hybrid"):  # the decoder-free prior trains
            assert (hyperparams["kl_free_nats"], hyperparams["kl_balance"]) == (0.0, 0.8)
        assert hyperparams["reconstruction_coef"] == (0.0 if algo == "dbd" else 1.0)
    if name.endswith("_cpu"):  # small networks; the block builds a model on the distracted state task
        assert (hyperparams["batch_size"], hyperparams["sequence_length"]) == (16, 32)
        env = gym.make(env_id, **manager.env_kwargs)
        model = rl_zoo3.ALGOS[algo](env=env, **hyperparams)
        policy = model.policy
        assert (policy.deter_size, policy.stoch_size, policy.hidden_size) == (64, 16, 64)
        assert model.observation_space.shape == (37,) and (model.world_model.decoder is None) == (algo == "dbd")
        env.close()
