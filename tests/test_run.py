import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import FakeImageEnv, IdentityEnv, SimpleMultiObsEnv
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecFrameStack

from conftest import TINY_ALGO_KWARGS, TINY_POLICY_KWARGS
from sb3_dbd import DBD, Dreamer
from sb3_dbd.buffers import SequenceReplayBuffer
from sb3_dbd.bisimulation import bisimulation_term
from sb3_dbd.losses import bisimulation_loss, symexp, symlog

LOSS_KEYS = ["world_model_loss", "reward_loss", "kl_loss", "actor_loss", "value_loss", "imagined_return"]


def image_env():
    return FakeImageEnv(screen_height=64, screen_width=64, n_channels=3, discrete=False)


def logged(model, key):
    return model.logger.name_to_value[f"train/{key}"]


def received_gradient(module) -> bool:
    """Whether a nonzero gradient reached some parameter of ``module``."""
    return any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())


@pytest.mark.parametrize("n_envs", [1, 2])
def test_mlp_policy_learns_on_pendulum(n_envs):
    model = DBD("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0), seed=0, **TINY_ALGO_KWARGS)
    model.learn(200 * n_envs)
    assert model.num_timesteps == 200 * n_envs
    assert model._n_updates > 0
    for key in [*LOSS_KEYS, "bisim_loss"]:
        assert np.isfinite(logged(model, key)), key
    assert "train/reconstruction_loss" not in model.logger.name_to_value
    assert model.world_model.decoder is None


@pytest.mark.parametrize("n_envs", [1, 2])
@pytest.mark.parametrize("algo, extra", [(DBD, {}), (Dreamer, {}), (DBD, {"reconstruction_coef": 1.0})])
def test_cnn_policy_on_images(algo, extra, n_envs):
    env = make_vec_env(image_env, n_envs=n_envs)
    model = algo("CnnPolicy", env, seed=0, **TINY_ALGO_KWARGS, **extra)
    model.learn(150 * n_envs)
    keys = set(model.logger.name_to_value)
    has_decoder = model.reconstruction_coef > 0
    assert ("train/reconstruction_loss" in keys) == has_decoder
    assert ("train/bisim_loss" in keys) == (model.bisim_coef > 0)
    assert (model.world_model.decoder is not None) == has_decoder


def test_cnn_policy_on_stacked_frames():
    # SB3's VecFrameStack (rl_zoo3's frame_stack) stacks frames on the channel axis: the encoder sees 3 × 3 channels.
    env = VecFrameStack(make_vec_env(image_env, n_envs=1), 3)
    model = DBD("CnnPolicy", env, seed=0, **TINY_ALGO_KWARGS)
    model.learn(150)
    assert model.observation_space.shape == (9, 64, 64)
    assert model.world_model.encoder.cnn[0].in_channels == 9
    assert model.replay_buffer.observations.shape[2:] == (9, 64, 64)
    action, state = model.predict(env.reset(), deterministic=True)
    assert action.shape == (1, *env.action_space.shape) and state is not None
    mean, _ = evaluate_policy(model, env, n_eval_episodes=1)
    assert np.isfinite(mean)


def test_dreamer_defaults_are_the_reconstruction_baseline():
    model = Dreamer("MlpPolicy", "Pendulum-v1", **TINY_ALGO_KWARGS)
    assert model.bisim_coef == 0.0 and model.reconstruction_coef == 1.0
    dbd = DBD("MlpPolicy", "Pendulum-v1", **TINY_ALGO_KWARGS)
    assert dbd.reconstruction_coef == 0.0 and dbd.bisim_coef > 0


@pytest.mark.parametrize("pairing, bisim_gamma", [("same_action", None), ("own_action", 0.9)])
def test_bisim_pairings_and_train_freq_forms(pairing, bisim_gamma):
    for train_freq in [50, (50, "step"), (1, "episode")]:
        kwargs = {**TINY_ALGO_KWARGS, "train_freq": train_freq}
        model = DBD("MlpPolicy", "Pendulum-v1", bisim_pairing=pairing, bisim_gamma=bisim_gamma, **kwargs)
        model.learn(250)
        assert np.isfinite(logged(model, "bisim_loss"))


@pytest.mark.parametrize("bisim_latent", ["sample", "mean"])
def test_bisim_latent_picks_the_regularised_latent(bisim_latent):
    # With own-action pairing the bisimulation term depends on the posterior noise only through the regularised
    # latent: changing the samples (same means) changes the loss for "sample" and leaves it for "mean".
    model = DBD(
        "MlpPolicy",
        "Pendulum-v1",
        seed=0,
        bisim_pairing="own_action",
        bisim_latent=bisim_latent,
        bisim_reward_scale=1.0,
        **TINY_ALGO_KWARGS,
    )
    model.learn(120)
    batch = model.replay_buffer.sample(4)
    with th.no_grad():
        _, posterior = model._world_model_losses(batch)
        prior_mean, prior_std = model.world_model.rssm.prior(posterior.deter)
    resampled = posterior._replace(stoch=posterior.mean + posterior.std * th.randn_like(posterior.std))

    def term(state):
        th.manual_seed(1)
        return bisimulation_term(
            model.world_model.rssm, state, prior_mean, prior_std, batch, model.gamma,
            pairing=model.bisim_pairing, latent=model.bisim_latent, reward_scale=model.bisim_reward_scale,
        )  # fmt: skip

    changed = not th.allclose(term(posterior), term(resampled))
    assert changed == (bisim_latent == "sample")
    has_next = batch.is_first[:, 1:] == 0
    regularised = (posterior.stoch if bisim_latent == "sample" else posterior.mean)[:, :-1][has_next]
    th.manual_seed(1)
    permutation = th.randperm(regularised.shape[0])
    reward = batch.rewards[:, 1:][has_next]
    next_mean, next_std = prior_mean[:, 1:][has_next], prior_std[:, 1:][has_next]
    expected = bisimulation_loss(
        regularised,
        regularised[permutation],
        reward,
        reward[permutation],
        next_mean,
        next_std,
        next_mean[permutation],
        next_std[permutation],
        model.gamma,
    )
    th.testing.assert_close(term(posterior), expected)
    # bisim_reward_scale multiplies the rewards of the metric
    model.bisim_reward_scale = 3.0
    scaled = bisimulation_loss(
        regularised,
        regularised[permutation],
        3.0 * reward,
        3.0 * reward[permutation],
        next_mean,
        next_std,
        next_mean[permutation],
        next_std[permutation],
        model.gamma,
    )
    th.testing.assert_close(term(posterior), scaled)
    assert not th.allclose(scaled, expected)


def test_sac_style_net_arch_and_continuation_switch():
    kwargs = {**TINY_ALGO_KWARGS, "policy_kwargs": dict(net_arch=[16], use_continuation=False, **TINY_POLICY_KWARGS)}
    model = DBD("MlpPolicy", "Pendulum-v1", **kwargs)
    model.learn(150)
    assert model.world_model.continuation_head is None
    linear_layers = [m for m in model.actor.net if isinstance(m, th.nn.Linear)]
    assert [layer.out_features for layer in linear_layers] == [16, 2]
    dict_arch = {**TINY_POLICY_KWARGS, "net_arch": dict(pi=[8, 8], qf=[12])}
    model = DBD("MlpPolicy", "Pendulum-v1", **{**TINY_ALGO_KWARGS, "policy_kwargs": dict_arch})
    assert [m.out_features for m in model.critic if isinstance(m, th.nn.Linear)] == [12, 1]


class TerminatingEnv(gym.Env):
    """A vector env whose episodes terminate (not a time limit) after 5 steps."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(3, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.full(3, self.t / 5, np.float32), 1.0, self.t == 5, False, {}


def test_no_continuation_head_by_default_as_dreamer_v1_on_dmc(recwarn):
    model = DBD("MlpPolicy", "Pendulum-v1", **TINY_ALGO_KWARGS)
    assert model.world_model.continuation_head is None and model.policy_kwargs["use_continuation"] is False
    model.learn(250)  # Pendulum's episodes end at its time limit (200 steps): truncation, no warning
    assert "continuation_loss" not in model.logger.name_to_value
    assert not [w for w in recwarn if "continuation head" in str(w.message)]


def test_an_env_that_terminates_without_a_continuation_head_warns_once():
    model = DBD("MlpPolicy", TerminatingEnv(), **TINY_ALGO_KWARGS)
    with pytest.warns(UserWarning, match=r"terminated \(step 5\).*use_continuation=True") as record:
        model.learn(20)
    assert len([w for w in record if "continuation head" in str(w.message)]) == 1
    with_head = {**TINY_ALGO_KWARGS, "policy_kwargs": {**TINY_POLICY_KWARGS, "use_continuation": True}}
    model = DBD("MlpPolicy", TerminatingEnv(), **with_head)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        model.learn(20)
    assert model.world_model.continuation_head is not None


def test_default_hyperparameters_are_dreamer_v1():
    model = DBD("MlpPolicy", "Pendulum-v1", policy_kwargs=TINY_POLICY_KWARGS, buffer_size=100)
    expected = dict(
        learning_rate=6e-4,
        actor_learning_rate=8e-5,
        critic_learning_rate=8e-5,
        batch_size=50,
        sequence_length=50,
        imagination_horizon=15,
        gamma=0.99,
        td_lambda=0.95,
        gradient_steps=100,
        kl_free_nats=0.0,  # Dreamer v1: 3.0, under which a decoder-free prior does not train (test_prior.py)
        kl_balance=0.8,
        exploration_noise=0.3,
        max_grad_norm=100.0,
        learning_starts=2500,
    )
    for name, value in expected.items():
        assert getattr(model, name) == value, name
    assert model.train_freq.frequency == 500
    assert isinstance(model.replay_buffer, SequenceReplayBuffer)
    policy = DBD("CnnPolicy", image_env(), buffer_size=100).policy
    assert (policy.deter_size, policy.stoch_size, policy.rssm_hidden_size, policy.hidden_size) == (200, 30, 200, 400)
    assert policy.world_model.rssm.min_std == 0.1
    assert policy.world_model.encoder.features_dim == 1024  # Dreamer v1 at 64×64, depth 32


def test_unsupported_spaces_raise_clear_errors():
    with pytest.raises(ValueError, match="Box"):
        DBD("MlpPolicy", IdentityEnv(4), **TINY_ALGO_KWARGS)
    with pytest.raises(ValueError, match="MultiInputPolicy"):
        DBD("MlpPolicy", SimpleMultiObsEnv(), **TINY_ALGO_KWARGS)
    with pytest.raises(ValueError, match="does not support Dict observations"):
        DBD("MultiInputPolicy", SimpleMultiObsEnv(discrete_actions=False), **TINY_ALGO_KWARGS)
    with pytest.raises(ValueError, match="image observations"):
        DBD("CnnPolicy", "Pendulum-v1", **TINY_ALGO_KWARGS)
    with pytest.raises(ValueError, match="too small"):
        DBD("CnnPolicy", FakeImageEnv(screen_height=32, screen_width=32, n_channels=3, discrete=False), **TINY_ALGO_KWARGS)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"bisim_pairing": "nearest"}, "bisim_pairing"),
        ({"bisim_latent": "mode"}, "bisim_latent"),
        ({"kl_balance": 1.2}, "kl_balance"),
        ({"bisim_reward_scale": -1.0}, "bisim_reward_scale"),
        ({"bisim_coef": -1.0}, "bisim_coef"),
        ({"bisim_gamma": 1.0}, "bisim_gamma"),
        ({"td_lambda": 1.5}, "td_lambda"),
        ({"imagination_horizon": 0}, "imagination_horizon"),
        (
            {"policy_kwargs": {**TINY_POLICY_KWARGS, "auxiliary_losses": {}}},
            r"Set auxiliary_losses on the algorithm, not in policy_kwargs",
        ),
        ({"policy_kwargs": {**TINY_POLICY_KWARGS, "use_decoder": True}}, r"Set reconstruction_coef > 0 instead of"),
        (
            {"policy_kwargs": {**TINY_POLICY_KWARGS, "rssm_min_std": 0.0}},
            r"policy_kwargs\['rssm_min_std'\] must be a finite number > 0 \(the floor of the RSSM's standard deviations\), "
            r"got 0.0",
        ),
        ({"replay_buffer_kwargs": {"sequence_length": 3}}, "sequence_length"),
        ({"tau": 0.0}, "tau"),
        ({"target_update_interval": 0}, "target_update_interval"),
    ],
)
def test_bad_hyperparameters_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DBD("MlpPolicy", "Pendulum-v1", **{**TINY_ALGO_KWARGS, **kwargs})


def test_rssm_min_std_bounds_the_prior_and_posterior_stds():
    policy_kwargs = {**TINY_POLICY_KWARGS, "rssm_min_std": 0.02}
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **{**TINY_ALGO_KWARGS, "policy_kwargs": policy_kwargs})
    rssm = model.world_model.rssm
    with th.no_grad():
        for layer in (rssm.prior_net[-1], rssm.posterior_out[-1]):  # std logits far below zero: softplus ≈ 0
            layer.bias[rssm.stoch_size :] = -30.0
        deter = th.randn(64, rssm.deter_size)
        _, prior_std = rssm.prior(deter)
        _, posterior_std = rssm.posterior(deter, rssm.posterior_embed(th.randn(64, model.world_model.encoder.features_dim)))
    for std in (prior_std, posterior_std):
        assert std.min() >= 0.02 and std.max() < 0.03


def test_latent_is_carried_during_warmup_with_the_action_taken():
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **{**TINY_ALGO_KWARGS, "learning_starts": 1000})
    model.learn(30)
    h, s, last_action = model._last_latent
    buffer = model.replay_buffer
    newest = (buffer.pos[0] - 1) % buffer.buffer_size
    np.testing.assert_allclose(last_action, buffer.actions[newest], atol=1e-6)
    assert np.abs(h).sum() > 0 and np.abs(s).sum() > 0


def test_eval_callback_mid_training_does_not_disturb_the_training_latent(tmp_path):
    eval_env = make_vec_env("Pendulum-v1", n_envs=1, seed=1)
    callback = EvalCallback(eval_env, eval_freq=120, n_eval_episodes=1, warn=False, log_path=str(tmp_path), verbose=0)
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS)
    model.learn(250, callback=callback)
    assert len(callback.evaluations_results) == 2
    buffer = model.replay_buffer
    newest = (buffer.pos[0] - 1) % buffer.buffer_size
    np.testing.assert_allclose(model._last_latent[2], buffer.actions[newest], atol=1e-6)


def test_same_seed_gives_identical_parameters():
    def train():
        model = DBD("MlpPolicy", "Pendulum-v1", seed=3, **TINY_ALGO_KWARGS)
        model.learn(200)
        return model.policy.state_dict()

    first, second = train(), train()
    for key in first:
        assert th.equal(first[key], second[key]), key


def test_non_finite_loss_stops_training_without_touching_parameters():
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS)
    model.learn(120)
    model.replay_buffer.rewards[:] = np.nan
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    updates = model._n_updates
    with pytest.raises(ValueError, match=rf"Non-finite loss at update {updates + 1}: .*reward_loss=nan"):
        model.train(gradient_steps=1, batch_size=4)
    for key, value in model.policy.state_dict().items():
        assert th.equal(value, before[key]), key


def test_learns_with_gymnasium_env_instance_and_progress_bar():
    model = DBD("MlpPolicy", gym.make("Pendulum-v1"), **TINY_ALGO_KWARGS)
    model.learn(150, progress_bar=True)
    assert model.num_timesteps == 150


def test_actor_loss_trains_the_actor_through_a_frozen_world_model():
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS)
    model.learn(120)
    batch = model.replay_buffer.sample(4)
    _, posterior = model._world_model_losses(batch)
    behavior = model._behavior_losses(posterior)
    for module in (model.world_model, model.actor, model.critic):
        module.zero_grad(set_to_none=True)
    # Each loss's gradient for its own network (DBD._step): the critic's one pass serves both losses.
    model._step(model.actor.optimizer, model.actor, behavior["actor_loss"], retain_graph=True)
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.actor.parameters())
    assert all(p.grad is None for p in model.world_model.parameters())
    assert all(p.grad is None for p in model.critic.parameters())
    assert all(p.requires_grad for p in model.world_model.parameters())  # unfrozen again afterwards
    model._step(model.critic.optimizer, model.critic, behavior["value_loss"])
    assert all(p.grad is not None for p in model.critic.parameters())
    assert all(p.grad is None for p in model.world_model.parameters())


def test_return_normalisation_and_entropy_bonus_enter_the_actor_loss_exactly():
    kwargs = {**TINY_ALGO_KWARGS, "policy_kwargs": {**TINY_POLICY_KWARGS, "use_continuation": False}}
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, normalize_returns=True, return_scale_decay=0.5, **kwargs)
    model.learn(120)
    assert model.actor.return_scale.item() > 0  # Pendulum's returns spread: the running range grew from 0
    assert logged(model, "return_scale") > 0
    model.imagination_horizon = 1  # one imagined step: every state weighs 1 in the actor loss
    _, posterior = model._world_model_losses(model.replay_buffer.sample(4))

    def behavior(normalize, entropy_coef):
        model.normalize_returns, model.actor_entropy_coef = normalize, entropy_coef
        model.actor.return_scale.fill_(3.0)
        th.manual_seed(0)
        return model._behavior_losses(posterior)

    plain, normalized, with_bonus = behavior(False, 0.0), behavior(True, 0.0), behavior(True, 0.1)
    scale = model.actor.return_scale.clamp(min=1.0)  # S = 0.5·3 + 0.5·range(returns), the same in each call
    assert scale > 1.0
    assert th.allclose(normalized["actor_loss"], plain["actor_loss"] / scale, rtol=1e-5)
    assert th.allclose(with_bonus["actor_loss"], normalized["actor_loss"] - 0.1 * normalized["actor_entropy"], rtol=1e-5)
    assert th.allclose(with_bonus["value_loss"], plain["value_loss"])  # the critic's target is never normalised


def parameters(module):
    return [p.detach().clone() for p in module.parameters()]


def test_default_has_no_target_critic_dreamer_v1():
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS)
    initial = parameters(model.critic_target)
    model.learn(200)
    assert not model.uses_target_critic
    assert all(th.equal(a, b) for a, b in zip(parameters(model.critic_target), initial, strict=True))
    assert not any(th.equal(a, b) for a, b in zip(parameters(model.critic), initial, strict=True))


def test_polyak_target_critic_follows_the_critic_exactly():
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, tau=0.25, **TINY_ALGO_KWARGS)
    model.learn(120)
    assert model.uses_target_critic
    assert all(not p.requires_grad for p in model.critic_target.parameters())
    target_before = parameters(model.critic_target)
    model.train(gradient_steps=1, batch_size=4)
    for target, critic, before in zip(parameters(model.critic_target), parameters(model.critic), target_before, strict=True):
        th.testing.assert_close(target, 0.25 * critic + 0.75 * before)


def test_hard_target_update_every_interval_and_bootstrap_uses_the_target():
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, target_update_interval=2, **TINY_ALGO_KWARGS)
    model.learn(110)  # one train() call: 2 gradient steps, so the target was copied once
    assert model._n_updates == 2
    assert all(th.equal(a, b) for a, b in zip(parameters(model.critic_target), parameters(model.critic), strict=True))
    model.train(gradient_steps=1, batch_size=4)  # update 3: no copy
    assert not any(th.equal(a, b) for a, b in zip(parameters(model.critic_target), parameters(model.critic), strict=True))
    _, posterior = model._world_model_losses(model.replay_buffer.sample(4))
    th.manual_seed(0)
    with_target = model._behavior_losses(posterior)
    model.target_update_interval = 1  # tau=1, interval=1: the critic bootstraps itself
    th.manual_seed(0)
    without_target = model._behavior_losses(posterior)
    assert not th.allclose(with_target["imagined_return"], without_target["imagined_return"])
    model.critic_target.load_state_dict(model.critic.state_dict())
    model.target_update_interval = 2
    th.manual_seed(0)
    synced = model._behavior_losses(posterior)
    th.testing.assert_close(synced["imagined_return"], without_target["imagined_return"])


def test_symlog_critic_bootstraps_with_symexp_and_regresses_in_symlog_space():
    kwargs = {**TINY_ALGO_KWARGS, "policy_kwargs": {**TINY_POLICY_KWARGS, "use_continuation": False}}
    with pytest.warns(UserWarning, match="target critic"):
        DBD("MlpPolicy", "Pendulum-v1", symlog_values=True, **kwargs)
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, symlog_values=True, target_update_interval=1000, **kwargs)
    model.learn(120)
    model.imagination_horizon = 1  # returns = r_1 + γ·V(s_1), value loss over the start states only
    _, posterior = model._world_model_losses(model.replay_buffer.sample(4))
    th.manual_seed(0)
    behavior = model._behavior_losses(posterior)
    th.manual_seed(0)
    start = posterior.deter.detach().flatten(0, 1), posterior.stoch.detach().flatten(0, 1)
    features, _ = model.world_model.rssm.imagine(*start, lambda f: model.actor.sample(f)[0], 1)
    with th.no_grad():
        bootstrap = symexp(model.critic_target(features[1]).squeeze(-1))  # the target critic, inverted
        returns = model.world_model.reward(features[1]) + model.gamma * bootstrap
        expected_value_loss = (0.5 * (model.critic(features[0]).squeeze(-1) - symlog(returns)).pow(2)).mean()
    th.testing.assert_close(behavior["imagined_return"], returns.mean())
    th.testing.assert_close(behavior["value_loss"], expected_value_loss)


def test_rollout_is_imagination_with_the_actions_fixed():
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS)
    rssm = model.world_model.rssm
    deter, stoch = th.randn(6, rssm.deter_size), th.randn(6, rssm.stoch_size)
    actions = th.rand(4, 6, 1) * 2 - 1
    step = iter(actions)
    th.manual_seed(3)
    imagined, _ = rssm.imagine(deter, stoch, lambda features: next(step), 4)
    th.manual_seed(3)
    rolled = rssm.rollout(deter, stoch, actions)
    assert rolled.shape == (4, 6, model.world_model.rssm.feature_dim)
    th.testing.assert_close(rolled, imagined[1:])


def test_learning_resumes_after_load_without_the_replay_buffer(tmp_path, capsys):
    # The sequence of the report: save, load without the buffer, continue with a small train_freq.
    kwargs = {**TINY_ALGO_KWARGS, "train_freq": 4, "sequence_length": 8}
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **kwargs)
    model.learn(120)
    model.save(tmp_path / "model.zip")
    loaded = DBD.load(tmp_path / "model.zip", env=make_vec_env("Pendulum-v1", n_envs=1, seed=1), verbose=1)
    assert loaded.num_timesteps > loaded.learning_starts and loaded.replay_buffer.size() == 0
    updates = loaded._n_updates
    loaded.learn(200, reset_num_timesteps=False)
    assert loaded.replay_buffer.size() > 8 and loaded._n_updates > updates
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("Updates wait for a full window")]
    assert lines == [
        f"Updates wait for a full window: the longest env stream of the replay buffer holds 5 of the sequence_length=8 "
        f"entries (step {model.num_timesteps + 4})."
    ]


def test_train_waits_until_a_stream_holds_one_window():
    env = make_vec_env("Pendulum-v1", n_envs=2)
    model = DBD("MlpPolicy", env, seed=0, **{**TINY_ALGO_KWARGS, "learning_starts": 0, "train_freq": 3})
    model.learn(6)  # three steps per env: streams of four entries (with the first observation), train() called once
    assert model.replay_buffer.stream_sizes().tolist() == [4, 4] and model._n_updates == 0
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    model.train(gradient_steps=2, batch_size=4)
    assert model._n_updates == 0 and all(th.equal(v, before[k]) for k, v in model.policy.state_dict().items())
    model.learn(6, reset_num_timesteps=False)  # streams of 7: still no window of 8
    assert model._n_updates == 0
    model.learn(6, reset_num_timesteps=False)  # streams of 10
    assert model.replay_buffer.stream_sizes().tolist() == [10, 10] and model._n_updates == 2


def test_a_linear_schedule_never_gives_an_update_a_negative_rate():
    # train_freq 25: learn(110) collects to 125 steps, past the total, where a linear schedule of SB3's raw progress
    # (1 − 125/110 < 0) would be negative: the last round of updates runs at the schedule's end instead.
    kwargs = {**TINY_ALGO_KWARGS, "learning_starts": 50, "train_freq": 25}
    rates = []

    def linear(progress_remaining: float) -> float:
        rates.append(progress_remaining * 1e-3)
        return rates[-1]

    env = make_vec_env("Pendulum-v1", n_envs=1, seed=0)
    model = DBD("MlpPolicy", env, seed=0, learning_rate=linear, actor_learning_rate=3e-4, **kwargs)
    model.learn(110)
    assert model.num_timesteps == 125 and model._current_progress_remaining == 0.0
    assert min(rates) == 0.0 and model.world_model.optimizer.param_groups[0]["lr"] == 0.0
    logged = model.logger.name_to_value
    assert logged["train/learning_rate"] == 0.0 and logged["train/actor_learning_rate"] == 3e-4
    assert logged["train/critic_learning_rate"] == model.critic_learning_rate
