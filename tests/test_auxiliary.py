import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import FakeImageEnv

from conftest import TINY_ALGO_KWARGS, TINY_POLICY_KWARGS
from sb3_dbd import DBD, Dreamer
from sb3_dbd.dbd import DEFAULT_AUXILIARY_LOSSES
from sb3_dbd.auxiliary import (
    AUXILIARY_LOSSES,
    AuxiliaryLoss,
    ReturnPrediction,
    SelfPrediction,
    check_auxiliary_losses,
    open_loop_features,
)
from sb3_dbd.losses import n_step_returns, self_prediction_loss


def self_prediction(horizon, **params):
    return {"auxiliary_losses": {"self_prediction": {"horizon": horizon, **params}}}


def pendulum():
    return make_vec_env("Pendulum-v1", n_envs=1, seed=0)


def received_gradient(module) -> bool:
    return any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())


def test_open_loop_features_roll_the_prior_under_the_recorded_actions():
    model = DBD("MlpPolicy", pendulum(), seed=0, **TINY_ALGO_KWARGS)
    model.learn(120)
    batch = model.replay_buffer.sample(3)
    with th.no_grad():
        _, posterior = model._world_model_losses(batch)
        th.manual_seed(5)
        features = open_loop_features(model.world_model.rssm, posterior, batch.actions, 2)
        # Step by step from one start (b, t) = (1, 4): a_4 and a_5 are stored with o_5 and o_6.
        rssm = model.world_model.rssm
        th.manual_seed(5)
        noise = th.randn(2, *posterior.stoch.flatten(0, 1).shape)
        index = 1 * batch.actions.shape[1] + 4
        deter, stoch = posterior.deter[1, 4][None], posterior.stoch[1, 4][None]
        for k in range(2):
            deter = rssm.transition(deter, stoch, batch.actions[1, 5 + k][None])
            mean, std = rssm.prior(deter)
            stoch = mean + std * noise[k, index][None]
            th.testing.assert_close(features[k, index], th.cat([stoch, deter], dim=-1)[0])
    assert features.shape == (2, 3 * batch.actions.shape[1], rssm.feature_dim)


def test_self_prediction_term_predicts_the_embeddings_reached_open_loop_and_trains_the_dynamics_and_encoder():
    env = FakeImageEnv(screen_height=64, screen_width=64, n_channels=3, discrete=False)
    model = DBD("CnnPolicy", env, seed=0, **self_prediction(2, coef=3.0), **TINY_ALGO_KWARGS)
    model.learn(120)
    assert np.isfinite(model.logger.name_to_value["train/self_prediction_loss"])
    term = model.world_model.auxiliary["self_prediction"]
    assert isinstance(term, SelfPrediction) and (term.horizon, term.coef) == (2, 3.0)
    batch = model.replay_buffer.sample(4)
    th.manual_seed(0)
    losses, posterior = model._world_model_losses(batch)
    embed = model.world_model.embed(model.policy.preprocess(batch.observations))
    th.manual_seed(5)
    features = open_loop_features(model.world_model.rssm, posterior, batch.actions, 2)
    expected = self_prediction_loss(term.head(features).view(2, *embed.shape), embed, batch.is_first)
    th.manual_seed(5)
    th.testing.assert_close(term.loss(batch, posterior, embed, model.world_model), expected)
    # Weighted by its coef in the world-model loss.
    weighted = model._weighted_world_model_loss(losses)
    term.coef = 0.0
    th.testing.assert_close(weighted - model._weighted_world_model_loss(losses), 3.0 * losses["self_prediction_loss"])
    # Its gradient reaches the head, the RSSM and, through the start states, the encoder; not the reward head.
    model.world_model.zero_grad(set_to_none=True)
    losses["self_prediction_loss"].backward()
    for name, module in [("encoder", model.world_model.encoder), ("head", term.head), ("rssm", model.world_model.rssm)]:
        assert received_gradient(module), name
    assert all(p.grad is None for p in model.world_model.reward_head.parameters())


def test_one_update_logs_the_self_prediction_loss_of_its_batch():
    # bisim_coef=0: the update draws only the filter's and the rollout's noise, so both can be replayed here.
    model = DBD("MlpPolicy", pendulum(), seed=0, bisim_coef=0.0, **self_prediction(2), **TINY_ALGO_KWARGS)
    model.learn(120)
    batch = model.replay_buffer.sample(4)
    world_model, term = model.world_model, model.world_model.auxiliary["self_prediction"]
    th.manual_seed(11)
    with th.no_grad():
        embed = world_model.embed(model.policy.preprocess(batch.observations))
        posterior, _, _ = world_model.rssm.observe(embed, batch.actions, batch.is_first)
        features = open_loop_features(world_model.rssm, posterior, batch.actions, 2)
        expected = self_prediction_loss(term.head(features).view(2, *embed.shape), embed, batch.is_first)
    model.replay_buffer.sample = lambda batch_size, env=None: batch  # train() on this batch
    th.manual_seed(11)
    model.train(gradient_steps=1, batch_size=4)
    assert model.logger.name_to_value["train/self_prediction_loss"] == pytest.approx(expected.item(), rel=1e-6)
    assert 0.0 < expected.item() < 2.0


def test_dbd_self_predicts_five_steps_by_default_and_dreamer_has_no_auxiliary_term():
    model = DBD("MlpPolicy", pendulum(), seed=0, **TINY_ALGO_KWARGS)
    model.learn(120)
    assert model.auxiliary_losses == DEFAULT_AUXILIARY_LOSSES == {"self_prediction": {"horizon": 5}}
    assert list(model.world_model.auxiliary) == ["self_prediction"]
    assert model.world_model.auxiliary["self_prediction"].coef == 1
    assert np.isfinite(model.logger.name_to_value["train/self_prediction_loss"])
    model.auxiliary_losses["self_prediction"]["horizon"] = 3  # the model's own copy, not the default
    assert DEFAULT_AUXILIARY_LOSSES == {"self_prediction": {"horizon": 5}}
    for algo, kwargs in ((Dreamer, {}), (DBD, {"auxiliary_losses": {}}), (DBD, {"auxiliary_losses": None})):
        model = algo("MlpPolicy", pendulum(), seed=0, **kwargs, **TINY_ALGO_KWARGS)
        model.learn(120)
        assert len(model.world_model.auxiliary) == 0 and "train/self_prediction_loss" not in model.logger.name_to_value


@pytest.mark.parametrize("algo", [DBD, Dreamer])
def test_heads_are_optimised_and_saved_with_the_world_model(tmp_path, algo):
    policy_kwargs = {**TINY_POLICY_KWARGS, "net_arch": {"self_prediction": [8]}}
    kwargs = {**TINY_ALGO_KWARGS, "policy_kwargs": policy_kwargs}
    model = algo("MlpPolicy", pendulum(), seed=0, **self_prediction(1, coef=0.5), **kwargs)
    head = model.world_model.auxiliary["self_prediction"].head
    assert [m.out_features for m in head if isinstance(m, th.nn.Linear)] == [8, model.world_model.encoder.features_dim]
    optimised = {id(p) for group in model.world_model.optimizer.param_groups for p in group["params"]}
    assert all(id(p) in optimised for p in head.parameters())
    before = [p.detach().clone() for p in head.parameters()]
    model.learn(150)
    assert any(not th.equal(a, b) for a, b in zip(before, head.parameters(), strict=True))
    model.save(tmp_path / "model.zip")
    loaded = algo.load(tmp_path / "model.zip", device="cpu")
    assert loaded.auxiliary_losses == {"self_prediction": {"horizon": 1, "coef": 0.5}}
    restored = loaded.world_model.auxiliary["self_prediction"]
    assert (restored.horizon, restored.coef) == (1, 0.5)
    for saved, copy in zip(head.parameters(), restored.head.parameters(), strict=True):
        assert th.equal(saved, copy)


@pytest.mark.parametrize(
    "config, match",
    [
        ({"self_prediciton": {"horizon": 2}}, r"Unknown auxiliary loss 'self_prediciton'.*Did you mean 'self_prediction'\?"),
        (
            {"overshooting": {"horizon": 2}},
            r"Unknown auxiliary loss 'overshooting'; known: \['return_prediction', 'self_prediction'\]",
        ),
        ({"self_prediction": {"horizn": 2}}, r"Unknown parameter 'horizn' of auxiliary loss 'self_prediction'.*'horizon'\?"),
        ({"self_prediction": {}}, r"auxiliary_losses\['self_prediction'\] needs \['horizon'\]"),
        ({"self_prediction": {"horizon": 0}}, r"\['horizon'\] must be an integer >= 1, got 0"),
        ({"self_prediction": {"horizon": 2.5}}, r"\['horizon'\] must be an integer >= 1, got 2.5"),
        ({"self_prediction": {"horizon": True}}, r"\['horizon'\] must be an integer >= 1, got True"),
        ({"self_prediction": {"horizon": 8}}, r"\['horizon'\] \(8\) must be shorter than sequence_length \(8\)"),
        ({"self_prediction": {"horizon": 2, "coef": -1.0}}, r"\['coef'\] must be a finite number >= 0, got -1.0"),
        ({"self_prediction": {"horizon": 2, "coef": float("nan")}}, r"\['coef'\] must be a finite number >= 0, got nan"),
        ({"self_prediction": {"horizon": 2, "coef": "1"}}, r"\['coef'\] must be a finite number >= 0, got '1'"),
        ({"self_prediction": 5}, r"auxiliary_losses\['self_prediction'\] must be a dict of its parameters, got 5"),
        (["self_prediction"], r"auxiliary_losses must be a dict such as"),
    ],
)
def test_bad_auxiliary_losses_raise_at_construction(config, match):
    with pytest.raises(ValueError, match=match):
        DBD("MlpPolicy", "Pendulum-v1", auxiliary_losses=config, **TINY_ALGO_KWARGS)


def test_registry_and_check_without_a_window():
    assert AUXILIARY_LOSSES == {"self_prediction": SelfPrediction, "return_prediction": ReturnPrediction}
    check_auxiliary_losses(None)
    check_auxiliary_losses({"self_prediction": {"horizon": 100}})  # no sequence_length: the horizon is not bounded
    with pytest.raises(ValueError, match="shorter than sequence_length"):
        check_auxiliary_losses({"self_prediction": {"horizon": 100}}, sequence_length=50)


class EmbeddingScale(AuxiliaryLoss):
    """A term written against the interface only: ``(mean ‖head(e)‖₂ − target)²`` over the windows' embeddings."""

    name = "embedding_scale"

    def __init__(self, dims, coef=1.0, *, target=1.0):
        super().__init__(dims, coef)
        self.target = target
        self.head = th.nn.Linear(dims.embed_dim, 2)

    def loss(self, batch, posterior, embed, world_model):
        return (self.head(embed).norm(dim=-1).mean() - self.target) ** 2


def test_a_registered_term_is_built_checked_optimised_and_logged(monkeypatch):
    monkeypatch.setitem(AUXILIARY_LOSSES, EmbeddingScale.name, EmbeddingScale)
    config = {"embedding_scale": {"target": 3.0, "coef": 0.1}, "self_prediction": {"horizon": 1}}
    model = DBD("MlpPolicy", pendulum(), seed=0, auxiliary_losses=config, **TINY_ALGO_KWARGS)
    term = model.world_model.auxiliary["embedding_scale"]
    assert list(model.world_model.auxiliary) == ["embedding_scale", "self_prediction"]
    assert (term.target, term.coef, term.head.in_features) == (3.0, 0.1, model.world_model.encoder.features_dim)
    optimised = {id(p) for group in model.world_model.optimizer.param_groups for p in group["params"]}
    assert all(id(p) in optimised for p in term.head.parameters())
    model.learn(120)
    assert np.isfinite(model.logger.name_to_value["train/embedding_scale_loss"])
    batch = model.replay_buffer.sample(4)
    losses, _ = model._world_model_losses(batch)
    weighted = model._weighted_world_model_loss(losses)
    term.coef = 0.0
    th.testing.assert_close(weighted - model._weighted_world_model_loss(losses), 0.1 * losses["embedding_scale_loss"])
    with pytest.raises(ValueError, match=r"Unknown parameter 'targt' .* \['coef', 'target'\]\. Did you mean 'target'\?"):
        DBD("MlpPolicy", "Pendulum-v1", auxiliary_losses={"embedding_scale": {"targt": 1.0}}, **TINY_ALGO_KWARGS)


def test_return_prediction_regresses_the_discounted_mean_of_the_rewards_that_followed():
    config = {"return_prediction": {"horizon": 3, "gamma": 0.9}}
    model = DBD("MlpPolicy", pendulum(), seed=0, bisim_coef=0.0, auxiliary_losses=config, **TINY_ALGO_KWARGS)
    model.learn(120)
    term = model.world_model.auxiliary["return_prediction"]
    assert isinstance(term, ReturnPrediction) and (term.horizon, term.gamma) == (3, 0.9)
    batch = model.replay_buffer.sample(4)
    losses, posterior = model._world_model_losses(batch)
    returns, known = n_step_returns(batch.rewards, batch.is_first, 3, 0.9)
    mean = returns / (1 + 0.9 + 0.81)
    predicted = term.head(th.cat([posterior.stoch, posterior.deter], -1)).squeeze(-1)
    expected = (0.5 * (predicted - mean).pow(2) * known).sum() / known.sum()
    th.testing.assert_close(losses["return_prediction_loss"], expected)
    assert known.sum() == 4 * (8 - 3)  # windows of 8 within one 200-step episode: the last 3 states lack rewards
    model.world_model.zero_grad(set_to_none=True)
    losses["return_prediction_loss"].backward()
    for name, module in [("encoder", model.world_model.encoder), ("head", term.head), ("rssm", model.world_model.rssm)]:
        assert received_gradient(module), name
    assert all(p.grad is None for p in model.world_model.reward_head.parameters())


@pytest.mark.parametrize(
    "config, match",
    [
        ({"return_prediction": {"horizon": 8}}, r"\['horizon'\] \(8\) must be shorter than sequence_length \(8\)"),
        ({"return_prediction": {}}, r"needs \['horizon'\]"),
        ({"return_prediction": {"horizon": 0}}, r"\['horizon'\] must be an integer >= 1, got 0"),
        ({"return_prediction": {"horizon": 2, "gamma": 1.5}}, r"\['gamma'\] must be a number in \[0, 1\], got 1.5"),
        ({"return_prediction": {"horizon": 2, "gama": 0.9}}, "Did you mean 'gamma'"),
    ],
)
def test_bad_latent_and_return_prediction_parameters_raise_at_construction(config, match):
    with pytest.raises(ValueError, match=match):
        DBD("MlpPolicy", "Pendulum-v1", auxiliary_losses=config, **TINY_ALGO_KWARGS)
