"""The bisimulation term of DBD's world model (sb3_dbd.bisimulation): the default form and the paper's eq. (3)."""

import json
import pathlib
import zipfile

import pytest
import torch as th
from conftest import TINY_ALGO_KWARGS

from sb3_dbd import DBD
from sb3_dbd.bisimulation import bisimulation_term
from sb3_dbd.removed_options import ADDED_OPTIONS

#: The paper's eq. (3) as written: the reparameterised sample, reward scale 1, both states under the row's action.
PAPER = dict(bisim_latent="sample", bisim_reward_scale=1.0, bisim_pairing="same_action")


def trained_model(**kwargs) -> DBD:
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **kwargs, **TINY_ALGO_KWARGS)
    model.learn(120)
    return model


def pairs(model: DBD, seed: int = 3):
    """A batch, its posterior and prior, the permutation the term draws under ``seed``, and the rows with a successor."""
    batch = model.replay_buffer.sample(4)
    with th.no_grad():
        _, posterior = model._world_model_losses(batch)
        prior_mean, prior_std = model.world_model.rssm.prior(posterior.deter)
    has_next = batch.is_first[:, 1:] == 0
    th.manual_seed(seed)
    permutation = th.randperm(int(has_next.sum()))
    return batch, posterior, prior_mean, prior_std, permutation, has_next


def term(model: DBD, batch, posterior, prior_mean, prior_std, seed: int = 3) -> th.Tensor:
    """The model's bisimulation term, its permutation drawn under ``seed``."""
    th.manual_seed(seed)
    with th.no_grad():
        return bisimulation_term(
            model.world_model.rssm, posterior, prior_mean, prior_std, batch, model.gamma,
            pairing=model.bisim_pairing, latent=model.bisim_latent, reward_scale=model.bisim_reward_scale,
            reward_head=model.world_model.reward,
        )  # fmt: skip


def w2(mean_a, std_a, mean_b, std_b) -> th.Tensor:
    """2-Wasserstein distance of diagonal Gaussians, written out."""
    return ((mean_a - mean_b).pow(2).sum(-1) + (std_a - std_b).pow(2).sum(-1)).sqrt()


def test_the_default_is_dbcs_released_form_on_the_posterior_mean():
    model = trained_model()
    assert (model.bisim_latent, model.bisim_reward_scale, model.bisim_pairing) == ("mean", 100.0, "own_action")
    batch, posterior, prior_mean, prior_std, permutation, has_next = pairs(model)
    mean = posterior.mean[:, :-1][has_next]
    reward = batch.rewards[:, 1:][has_next]
    next_mean, next_std = prior_mean[:, 1:][has_next], prior_std[:, 1:][has_next]
    # |Δr| + γ·W2 of each state's own next state: (1 − γ)·100 = 1 at γ = 0.99.
    target = (reward - reward[permutation]).abs() + model.gamma * w2(
        next_mean, next_std, next_mean[permutation], next_std[permutation]
    )
    distance = (mean - mean[permutation]).abs().sum(-1)
    expected = (distance - target).pow(2).mean()
    th.testing.assert_close(term(model, batch, posterior, prior_mean, prior_std), expected)


def test_the_papers_setting_computes_eq3():
    model = trained_model(**PAPER)
    batch, posterior, prior_mean, prior_std, permutation, has_next = pairs(model)
    rssm, gamma = model.world_model.rssm, model.gamma
    sample = posterior.stoch[:, :-1][has_next]
    deter = posterior.deter[:, :-1][has_next]
    reward = batch.rewards[:, 1:][has_next]
    action = batch.actions[:, 1:][has_next]
    next_mean, next_std = prior_mean[:, 1:][has_next], prior_std[:, 1:][has_next]
    with th.no_grad():
        # The partner s'_i = s_j under the row's action a_i: its next state and its reward, both from the model.
        partner_deter = rssm.transition(deter[permutation], sample[permutation], action)
        partner_next_mean, partner_next_std = rssm.prior(partner_deter)
        partner_reward = model.world_model.reward(th.cat([partner_next_mean, partner_deter], dim=-1))
    target = (1 - gamma) * (reward - partner_reward).abs() + gamma * w2(
        next_mean, next_std, partner_next_mean, partner_next_std
    )
    expected = ((sample - sample[permutation]).abs().sum(-1) - target).pow(2).mean()
    th.testing.assert_close(term(model, batch, posterior, prior_mean, prior_std), expected)
    # The partner's stored reward, earned under its own action a_j, is not what the metric uses.
    stored = (1 - gamma) * (reward - reward[permutation]).abs() + gamma * w2(
        next_mean, next_std, partner_next_mean, partner_next_std
    )
    assert not th.allclose(expected, ((sample - sample[permutation]).abs().sum(-1) - stored).pow(2).mean())


def test_same_action_pairing_needs_the_reward_head():
    model = trained_model(**PAPER)
    batch, posterior, prior_mean, prior_std, _, _ = pairs(model)
    with pytest.raises(ValueError, match="needs the `reward_head`"):
        bisimulation_term(model.world_model.rssm, posterior, prior_mean, prior_std, batch, model.gamma, pairing="same_action")


def test_latent_mean_spread_is_logged_beside_the_sample_norm():
    model = trained_model()
    spread = model.logger.name_to_value["train/latent_mean_spread"]
    norm = model.logger.name_to_value["train/latent_l1_norm"]
    assert spread > 0 and norm > 0 and spread != norm


def test_a_model_saved_before_the_auxiliary_losses_loads_without_them():
    path = pathlib.Path(__file__).parent / "data" / "dbd_pendulum.zip"
    with zipfile.ZipFile(path) as archive:
        assert "auxiliary_losses" not in json.loads(archive.read("data"))
    # Whatever the constructor's defaults are: the values such a model was trained with, unless load is told otherwise.
    model = DBD.load(path, device="cpu")
    assert {name: getattr(model, name) for name in ADDED_OPTIONS} == ADDED_OPTIONS
    assert ADDED_OPTIONS == {"auxiliary_losses": None, "image_shift": 0}
    assert len(model.world_model.auxiliary) == 0
    told = DBD.load(path, device="cpu", auxiliary_losses={})
    assert told.auxiliary_losses == {}
