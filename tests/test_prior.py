"""The prior p(s_t | h_t), which imagination rolls forward, trains under DBD's defaults; a starved prior shows and warns."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th

import sb3_dbd  # noqa: F401  (registers the sb3_dbd/... env ids)
from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD, Dreamer
from sb3_dbd.dbd import KL_FLOOR_WARNING_UPDATES

#: The architecture of the repro: a decoder-free model at the width of the CPU configs.
REPRO_POLICY_KWARGS = dict(deter_size=64, stoch_size=16, rssm_hidden_size=64, hidden_size=64, cnn_depth=8)


def prior_parameters(model: DBD) -> list[th.Tensor]:
    return [parameter.detach().clone() for parameter in model.world_model.rssm.prior_net.parameters()]


def distracted_swingup_model(**kwargs) -> DBD:
    env = gym.make("sb3_dbd/cartpole-swingup-video-train-v0", action_repeat=8)
    return DBD(
        "CnnPolicy",
        env,
        batch_size=8,
        sequence_length=16,
        learning_starts=200,
        train_freq=50,
        gradient_steps=10,
        buffer_size=1000,
        policy_kwargs=REPRO_POLICY_KWARGS,
        seed=0,
        **kwargs,
    )


# The KL alone under Dreamer v1's: without the default self-prediction, which rolls the prior too.
DREAMER_V1_KL = {"kl_free_nats": 3.0, "kl_balance": 0.5, "auxiliary_losses": {}}


@pytest.mark.parametrize("kl", [{}, DREAMER_V1_KL], ids=["defaults", "dreamer-v1-kl"])
def test_the_prior_trains_under_the_defaults_and_not_under_dreamer_v1_free_nats(kl):
    model = distracted_swingup_model(**kl)
    before = prior_parameters(model)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the starved run warns only after KL_FLOOR_WARNING_UPDATES updates
        model.learn(400)
    assert model._n_updates == 40
    moved = [not th.equal(old, new) for old, new in zip(before, prior_parameters(model), strict=True)]
    if kl:  # Dreamer v1's 3 free nats without a decoder: the KL sits under the floor, the prior stays where it started
        assert not any(moved)
        assert model.logger.name_to_value["train/kl_below_floor"] == 1.0
        assert model.logger.name_to_value["train/prior_grad_norm"] == 0.0
    else:
        assert all(moved)
        assert model.logger.name_to_value["train/kl_below_floor"] == 0.0
        assert model.logger.name_to_value["train/prior_grad_norm"] > 0.0


def test_defaults_are_the_balanced_kl_without_free_nats_and_dreamer_keeps_dreamer_v1s():
    model = DBD("MlpPolicy", "Pendulum-v1", **TINY_ALGO_KWARGS)
    assert (model.kl_free_nats, model.kl_balance, model.kl_coef) == (0.0, 0.8, 1.0)
    baseline = Dreamer("MlpPolicy", "Pendulum-v1", **TINY_ALGO_KWARGS)
    assert (baseline.kl_free_nats, baseline.kl_balance) == (3.0, 0.5)


def test_kl_below_floor_is_the_fraction_of_clamped_updates():
    model = DBD("MlpPolicy", "Pendulum-v1", **TINY_ALGO_KWARGS, kl_free_nats=1e6, seed=0)
    model.learn(150)  # two train() calls of gradient_steps=2
    assert model.logger.name_to_value["train/kl_below_floor"] == 1.0
    model.kl_free_nats = 0.0
    model.train(4, batch_size=4)
    assert model.logger.name_to_value["train/kl_below_floor"] == 0.0
    model.kl_free_nats = float(model.logger.name_to_value["train/kl_loss"])  # about half of the updates below it
    model.train(200, batch_size=4)
    assert 0.0 < model.logger.name_to_value["train/kl_below_floor"] < 1.0


def filled_pendulum(**kwargs) -> DBD:
    model = DBD("MlpPolicy", "Pendulum-v1", **{**TINY_ALGO_KWARGS, "learning_starts": 1000}, seed=0, **kwargs)
    model.learn(60)  # fills the buffer, no update yet
    assert model._n_updates == 0
    return model


def test_a_kl_that_never_leaves_its_floor_warns_once_naming_the_fix():
    model = filled_pendulum(kl_free_nats=1e6)
    model.train(KL_FLOOR_WARNING_UPDATES - 1, batch_size=4)
    with pytest.warns(UserWarning, match=r"kl_free_nats=1000000.0 in all of the first 100 updates.*Set kl_free_nats=0"):
        model.train(5, batch_size=4)  # crosses update 100
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.train(5, batch_size=4)  # once only


@pytest.mark.parametrize("kwargs", [{}, {"kl_free_nats": 0.01, "kl_balance": 0.5}])
def test_no_warning_when_the_kl_leaves_its_floor_or_the_prior_has_no_floor(kwargs):
    model = filled_pendulum(**kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.train(KL_FLOOR_WARNING_UPDATES + 5, batch_size=4)
    if kwargs:
        assert model.logger.name_to_value["train/kl_below_floor"] < 1.0


def test_prior_grad_norm_is_the_prior_networks_gradient_before_the_clip():
    model = filled_pendulum(max_grad_norm=1e-6)
    model.train(1, batch_size=4)
    grads = [p.grad for p in model.world_model.rssm.prior_net.parameters()]
    clipped = float(th.linalg.vector_norm(th.stack([g.norm() for g in grads])))
    logged = model.logger.name_to_value["train/prior_grad_norm"]
    assert clipped <= 1e-6 * (1 + 1e-4) < logged  # the clip scaled the stored gradients, the log kept their norm
    np.testing.assert_allclose(clipped / logged, 1e-6 / model.logger.name_to_value["train/model_grad_norm"], rtol=1e-4)
