"""Bad input is refused at the earliest point with a message naming what was wrong: hyperparameters at construction,
non-finite data when it is stored, mismatched files when they are loaded."""

import copy
import re
import subprocess
import sys
import warnings
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import yaml
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import FakeImageEnv
from stable_baselines3.common.vec_env import DummyVecEnv
from torch import nn

from conftest import TINY_ALGO_KWARGS, TINY_POLICY_KWARGS
from sb3_dbd import DBD, Dreamer
from sb3_dbd.buffers import SequenceReplayBuffer, available_memory
from sb3_dbd.zoo_keys import yaml_numbers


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
        (
            "gradient_steps",
            0,
            r"an integer in \[1, 2000000\] \(updates per round, at most 1000 per entry of buffer_size=2000\), or -1",
        ),
        ("gradient_steps", -2, r"an integer in \[1, 2000000\] .*, or -1"),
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
        ("learning_rate", -6e-4, r"a finite number in \[0, 1\]"),
        ("learning_rate", 2.0, r"a finite number in \[0, 1\]"),
        ("learning_rate", lambda _: -1e-3, r"a finite number in \[0, 1\] at every progress_remaining"),
        ("actor_learning_rate", -8e-5, r"a finite number in \[0, 1\]"),
        ("actor_learning_rate", 1e30, r"a finite number in \[0, 1\]"),
        ("actor_learning_rate", lambda _: 1e-4, r"a finite number in \[0, 1\] \(a constant"),
        ("critic_learning_rate", float("inf"), r"a finite number in \[0, 1\]"),
        ("batch_size", 10**12, "at most buffer_size=2000"),
        ("gradient_steps", 10**12, r"an integer in \[1, 2000000\]"),
        ("gradient_steps", 2_000_001, r"an integer in \[1, 2000000\]"),
        ("stats_window_size", -1, "an integer >= 1"),
        ("stats_window_size", 0, "an integer >= 1"),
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


@pytest.mark.parametrize("algo", [DBD, Dreamer])
@pytest.mark.parametrize(
    ("name", "value", "choices"),
    [
        ("bisim_pairing", "nearest", r"\('own_action', 'same_action'\)"),
        ("bisim_latent", "mode", r"\('mean', 'sample'\)"),
        ("bisim_latent", None, r"\('mean', 'sample'\)"),
    ],
)
def test_an_unknown_bisimulation_choice_fails_at_construction_naming_the_choices(algo, name, value, choices):
    with pytest.raises(ValueError, match=rf"^{name} must be one of {choices}, got {re.escape(repr(value))}$"):
        make(algo, **{name: value})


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
        critic_learning_rate=1.0,
        stats_window_size=1,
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


# ---------------------------------------------------------------------- values that used to pass
def test_a_schedule_is_checked_over_the_whole_run_not_only_at_its_start():
    with pytest.raises(ValueError, match=r"got -0\.0001\d* at progress_remaining=0\.45 from <function"):
        make(learning_rate=lambda progress: 1e-3 * (2 * progress - 1))  # negative in the second half of the run


def test_a_learning_rate_above_one_is_refused_with_the_reason():
    with pytest.raises(ValueError, match=r"got 1e\+30: 1 is the largest default of torch's optimizers, and one Adam step"):
        make(actor_learning_rate=1e30)


def test_an_update_that_cannot_fit_in_memory_is_refused_with_the_figures():
    with pytest.raises(ValueError) as error:
        make(imagination_horizon=10**12)
    message = str(error.value)
    gigabytes = (10**12 + 1) * 4 * 8 * (16 + 4) * 4 / 1e9  # (H + 1) x B x T states of deter + stoch floats
    assert message.startswith(f"One update needs at least {gigabytes:.3g} GB, more than the ")
    assert "GB of memory available on cpu" in message and "Lower batch_size (4), sequence_length (8)" in message


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("deter_size", 0, r"policy_kwargs\['deter_size'\] must be an integer >= 1 \(the width of the deterministic"),
        ("stoch_size", -1, r"policy_kwargs\['stoch_size'\] must be an integer >= 1 \(the width of the stochastic"),
        ("hidden_size", 0, r"policy_kwargs\['hidden_size'\] must be an integer >= 1 \(the width of the reward"),
        ("rssm_hidden_size", 2.5, r"policy_kwargs\['rssm_hidden_size'\] must be an integer >= 1"),
        ("cnn_depth", 0, r"policy_kwargs\['cnn_depth'\] must be an integer >= 1"),
        ("rssm_min_std", 0.0, r"policy_kwargs\['rssm_min_std'\] must be a finite number > 0"),
        ("net_arch", [64, 0], r"policy_kwargs\['net_arch'\] must be a list of layer widths, each an integer >= 1"),
        ("net_arch", {"pi": [-1]}, r"policy_kwargs\['net_arch'\]\['pi'\] must be a list of layer widths"),
    ],
)
def test_bad_network_sizes_are_refused_naming_the_size(key, value, expected):
    with pytest.raises(ValueError, match=rf"^{expected}.*, got "):
        make(policy_kwargs={**TINY_POLICY_KWARGS, key: value})


@pytest.mark.parametrize(
    ("name", "expected"), [("elu", nn.ELU), ("ReLU", nn.ReLU), ("leaky_relu", nn.LeakyReLU), ("nn.SiLU", nn.SiLU)]
)
def test_activation_names_are_accepted(tmp_path, name, expected):
    model = make(policy_kwargs={**TINY_POLICY_KWARGS, "activation_fn": name})
    assert model.policy.activation_fn is expected
    assert any(isinstance(module, expected) for module in model.actor.modules())
    model.save(tmp_path / "model")
    assert DBD.load(tmp_path / "model").policy.activation_fn is expected


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("eluu", r"activation_fn='eluu' is not an activation: use one of elu, relu, .* or a torch.nn class such as nn.ELU"),
        (nn.ELU(), r"activation_fn must be a torch.nn class such as nn.ELU \(the class, not an instance: nn.ELU\)"),
    ],
)
def test_an_unknown_activation_says_what_to_pass(value, expected):
    with pytest.raises(ValueError, match=expected):
        make(policy_kwargs={**TINY_POLICY_KWARGS, "activation_fn": value})


@pytest.mark.parametrize("algo", [DBD, Dreamer])
def test_a_keyword_typo_gets_a_did_you_mean(algo):
    with pytest.raises(TypeError, match=rf"^{algo.__name__}\(\) got an unexpected keyword argument: unknown key "):
        make(algo, bisim_coeff=0.1)
    with pytest.raises(TypeError, match=r"unknown key 'bisim_coeff' \(did you mean 'bisim_coef'\?\)\.$"):
        make(algo, bisim_coeff=0.1)
    with pytest.raises(TypeError, match=r"unknown key 'zzz'\. Valid keys: .*bisim_coef, .*tau"):
        make(algo, zzz=1)


def test_a_policy_kwargs_typo_gets_a_did_you_mean():
    with pytest.raises(TypeError, match=r"^Invalid policy_kwargs for MlpPolicy: unknown key 'deter_sise' \(did you mean"):
        make(policy_kwargs={**TINY_POLICY_KWARGS, "deter_sise": 8})
    with pytest.raises(TypeError, match=r"unknown key 'zzz'\. Valid keys: activation_fn, cnn_depth, deter_size, "):
        make(policy_kwargs={**TINY_POLICY_KWARGS, "zzz": 8})
    with pytest.raises(ValueError, match=r"^Set actor_learning_rate on the algorithm, not in policy_kwargs$"):
        make(policy_kwargs={**TINY_POLICY_KWARGS, "actor_learning_rate": 1e-4})


def test_cnn_policy_on_vector_observations_suggests_mlp_policy():
    with pytest.raises(
        ValueError, match=r"CnnPolicy needs image observations .* use MlpPolicy, e.g. DBD\(\"MlpPolicy\", env\)"
    ):
        DBD("CnnPolicy", "Pendulum-v1", **TINY_ALGO_KWARGS)


def test_yaml_numbers_turns_what_yaml_1_1_reads_as_text_into_numbers():
    block = yaml.safe_load("learning_rate: 1e-3\nn_timesteps: 5e5\nx: [1.5e3, {y: -2E+2}]\nname: 1e-3a\nlin: lin_1e-3\n")
    assert block["learning_rate"] == "1e-3" and block["x"][0] == "1.5e3"  # what YAML 1.1 gives
    numbers = yaml_numbers(block)
    expected = {"learning_rate": 1e-3, "n_timesteps": 500_000, "x": [1500.0, {"y": -200}], "name": "1e-3a", "lin": "lin_1e-3"}
    assert numbers == expected
    kinds = [type(value) for value in (numbers["learning_rate"], numbers["n_timesteps"], *numbers["x"], numbers["x"][1]["y"])]
    assert kinds == [float, int, float, dict, int]  # integers where written without a dot or a negative exponent


def test_the_zoo_reads_1e_minus_3_as_a_number(tmp_path):
    config = tmp_path / "numbers.yml"
    config.write_text(
        "Pendulum-v1:\n  policy: MlpPolicy\n  n_timesteps: 1e2\n  learning_rate: 1e-3\n  kl_free_nats: 5e-1\n"
        "  batch_size: 4\n  sequence_length: 8\n  learning_starts: 1e3\n  train_freq: 50\n  buffer_size: 2000\n"
        "  imagination_horizon: 5\n"
        "  policy_kwargs: dict(deter_size=16, stoch_size=4, rssm_hidden_size=16, hidden_size=16)\n"
    )
    command = [sys.executable, "-m", "sb3_dbd.zoo", "train", "--algo", "dbd", "--env", "Pendulum-v1"]
    command += ["--conf-file", str(config), "-f", "logs", "--num-threads", "1", "--eval-freq", "-1"]
    result = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    model = DBD.load(tmp_path / "logs" / "dbd" / "Pendulum-v1_1" / "Pendulum-v1.zip")
    assert model.num_timesteps == 100 and model.learning_rate(1.0) == 1e-3 and model.kl_free_nats == 0.5


# ---------------------------------------------------------------------- files and devices
def test_load_names_a_device_string_torch_does_not_know(tmp_path):
    make().save(tmp_path / "model")
    with pytest.raises(ValueError, match=r"^device='gpu' is not a torch device: use 'auto', 'cpu', 'cuda', 'cuda:<index>'"):
        DBD.load(tmp_path / "model", device="gpu")


@pytest.mark.parametrize("algo", [DBD, Dreamer])
def test_construction_names_a_device_string_torch_does_not_know(algo):
    with pytest.raises(ValueError, match=r"^device='gpu' is not a torch device: use 'auto', 'cpu', 'cuda', 'cuda:<index>'"):
        make(algo, device="gpu")


def rewritten(source, target, change):
    """A copy of the zip ``source`` in which ``change(name, data)`` replaces each member (None: left out)."""
    with zipfile.ZipFile(source) as original, zipfile.ZipFile(target, "w") as copy:
        for name in original.namelist():
            data = change(name, original.read(name))
            if data is not None:
                copy.writestr(name, data)
    return target


def test_a_truncated_data_member_is_named(tmp_path):
    make().save(tmp_path / "model.zip")
    truncated = rewritten(
        tmp_path / "model.zip", tmp_path / "t.zip", lambda name, data: data[:100] if name == "data" else data
    )
    with pytest.raises(ValueError, match=r"t\.zip: its data member \(the saved attributes, JSON\) is truncated or corrupt \("):
        DBD.load(truncated)


@pytest.mark.parametrize(
    "member", ["data", "policy.pth", "world_model.optimizer.pth", "actor.optimizer.pth", "critic.optimizer.pth"]
)
def test_a_missing_member_is_named(tmp_path, member):
    make().save(tmp_path / "model.zip")
    incomplete = rewritten(tmp_path / "model.zip", tmp_path / "m.zip", lambda name, data: None if name == member else data)
    with pytest.raises(
        ValueError, match=rf"m\.zip: the zip lacks {re.escape(member)}, which DBD saves: the file is incomplete$"
    ):
        DBD.load(incomplete)


# ---------------------------------------------------------------------- updates that would leave NaN
def snapshot(model):
    parameters = [tensor.detach().clone() for tensor in model.policy.state_dict().values()]
    optimizers = [copy.deepcopy(network.optimizer.state_dict()) for network in (model.world_model, model.actor, model.critic)]
    return parameters, optimizers


def assert_unchanged(model, before):
    parameters, optimizers = before
    for saved, tensor in zip(parameters, model.policy.state_dict().values(), strict=True):
        th.testing.assert_close(tensor, saved, rtol=0, atol=0, equal_nan=True)
    for saved, network in zip(optimizers, (model.world_model, model.actor, model.critic), strict=True):
        state = network.optimizer.state_dict()["state"]
        assert state.keys() == saved["state"].keys()
        for key, values in saved["state"].items():
            assert all(th.equal(values[name], state[key][name]) for name in values), key


def test_a_non_finite_behaviour_loss_leaves_the_world_model_of_that_update_unchanged_too():
    model = filled()
    model.train(gradient_steps=1, batch_size=4)  # optimizer states exist
    with th.no_grad():
        next(model.critic.parameters()).fill_(np.nan)  # the behaviour losses turn NaN, the world model's do not
    before = snapshot(model)
    with pytest.raises(ValueError, match=r"actor_loss=nan.*Parameters were not updated"):
        model.train(gradient_steps=1, batch_size=4)
    assert_unchanged(model, before)
    assert model._n_updates == 1


def test_an_update_that_leaves_a_parameter_non_finite_is_undone(monkeypatch):
    model = filled()
    model.train(gradient_steps=1, batch_size=4)
    step = model.critic.optimizer.step

    def step_to_infinity(*args, **kwargs):
        step(*args, **kwargs)
        with th.no_grad():
            next(model.critic.parameters())[0, 0] = np.inf

    monkeypatch.setattr(model.critic.optimizer, "step", step_to_infinity)
    before = snapshot(model)
    with pytest.raises(ValueError, match=r"^Update 2 made critic\.0\.weight non-finite \(NaN or inf\) although its losses"):
        model.train(gradient_steps=1, batch_size=4)
    assert_unchanged(model, before)
    monkeypatch.undo()
    model.train(gradient_steps=1, batch_size=4)  # training goes on from the restored state
    assert model._n_updates == 2
