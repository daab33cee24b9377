"""The bisimulation term of DBD's world model (sb3_dbd.bisimulation): the default form, the paper's eq. (3), and the
variants of its target, coordinates and distance."""

import json
import pathlib
import zipfile

import numpy as np
import pytest
import torch as th
from conftest import TINY_ALGO_KWARGS
from torch.nn import functional as F

from sb3_dbd import DBD, Dreamer
from sb3_dbd.bisimulation import BISIM_PAIRINGS, bisimulation_term
from sb3_dbd.removed_options import ADDED_OPTIONS
from sb3_dbd.type_aliases import RSSMState, SequenceReplayBufferSamples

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


def term(model: DBD, batch, posterior, prior_mean, prior_std, seed: int = 3, **variant) -> th.Tensor:
    """The model's bisimulation term; ``variant`` overrides its target, normalization, max_norm or distance."""
    options = dict(
        target=model.bisim_target,
        normalization=model.bisim_normalization,
        max_norm=model.bisim_max_norm,
        distance=model.bisim_distance,
    )
    th.manual_seed(seed)
    with th.no_grad():
        return bisimulation_term(
            model.world_model.rssm, posterior, prior_mean, prior_std, batch, model.gamma,
            pairing=model.bisim_pairing, latent=model.bisim_latent, reward_scale=model.bisim_reward_scale,
            reward_head=model.world_model.reward, **{**options, **variant},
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


@pytest.mark.parametrize("pairing", BISIM_PAIRINGS)
def test_the_mean_target_predicts_the_next_states_from_the_posterior_mean(pairing):
    model = trained_model(bisim_target="mean", bisim_pairing=pairing)
    batch, posterior, prior_mean, prior_std, permutation, has_next = pairs(model)
    rssm, gamma = model.world_model.rssm, model.gamma
    mean = posterior.mean[:, :-1][has_next]
    deter = posterior.deter[:, :-1][has_next]
    reward = 100.0 * batch.rewards[:, 1:][has_next]
    action = batch.actions[:, 1:][has_next]
    with th.no_grad():
        # h' = f(h_t, μ_t, a_t) and p(s' | h'), for the row and (under the row's action) for the partner
        next_mean, next_std = rssm.prior(rssm.transition(deter, mean, action))
        if pairing == "same_action":
            partner_deter = rssm.transition(deter[permutation], mean[permutation], action)
            partner_next_mean, partner_next_std = rssm.prior(partner_deter)
            partner_reward = 100.0 * model.world_model.reward(th.cat([partner_next_mean, partner_deter], dim=-1))
        else:
            partner_next_mean, partner_next_std = next_mean[permutation], next_std[permutation]
            partner_reward = reward[permutation]
    target = (1 - gamma) * (reward - partner_reward).abs() + gamma * w2(
        next_mean, next_std, partner_next_mean, partner_next_std
    )
    expected = ((mean - mean[permutation]).abs().sum(-1) - target).pow(2).mean()
    th.testing.assert_close(term(model, batch, posterior, prior_mean, prior_std), expected)
    assert not th.allclose(expected, term(model, batch, posterior, prior_mean, prior_std, target="sample"))


def identical_states(model: DBD, noise_scale: float, length: int = 4):
    """
    One window of ``length`` equal states (same ``h``, same ``μ``, same action and reward), whose posterior samples
    differ by ``noise_scale`` times Gaussian noise, with the filter's prior from those samples.
    """
    rssm = model.world_model.rssm
    generator = th.Generator().manual_seed(0)
    deter = th.randn(1, 1, rssm.deter_size, generator=generator).repeat(1, length, 1)
    mean = th.randn(1, 1, rssm.stoch_size, generator=generator).repeat(1, length, 1)
    std = th.full_like(mean, 0.5)
    stoch = mean + noise_scale * std * th.randn(mean.shape, generator=generator)
    actions = th.full((1, length, 1), 0.3)
    zeros = th.zeros(1, length)
    batch = SequenceReplayBufferSamples(th.zeros(1, length, 3), actions, th.full((1, length), -2.0), zeros, zeros)
    with th.no_grad():
        filtered_mean, filtered_std = rssm.prior(rssm.transition(deter[0, :-1], stoch[0, :-1], actions[0, 1:]))
    first = th.zeros(1, rssm.stoch_size)
    prior_mean, prior_std = th.cat([first, filtered_mean])[None], th.cat([first + 1.0, filtered_std])[None]
    return RSSMState(deter, stoch, mean, std), prior_mean, prior_std, batch


@pytest.mark.parametrize("pairing", BISIM_PAIRINGS)
def test_the_mean_target_of_identical_states_is_zero_whatever_their_sample_noise(pairing):
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS)

    def loss(noise_scale: float, target: str) -> float:
        posterior, prior_mean, prior_std, batch = identical_states(model, noise_scale)
        with th.no_grad():
            return bisimulation_term(
                model.world_model.rssm, posterior, prior_mean, prior_std, batch, 0.99, pairing=pairing,
                # same_action predicts the partner's reward: a zero reward scale leaves the transition part alone
                reward_scale=0.0 if pairing == "same_action" else 100.0,
                reward_head=model.world_model.reward, target=target,
            ).item()  # fmt: skip

    # The regularised means are equal (distance 0), so the loss is the squared target.
    for noise_scale in (0.0, 1.0, 10.0):
        assert loss(noise_scale, "mean") == pytest.approx(0.0, abs=1e-12)
    assert loss(0.0, "sample") == pytest.approx(0.0, abs=1e-12)
    assert loss(1.0, "sample") > 1e-6  # the samples' noise moves the sampled target


def normalised(x: th.Tensor, normalization: str, radius: float | None) -> tuple[th.Tensor, th.Tensor]:
    """``(x − m)·c`` and ``c`` of each row, written out: LayerNorm without affine parameters, or the cap at ``radius``."""
    if normalization == "layer_norm":
        shift = x.mean(-1, keepdim=True)
        scale = 1.0 / ((x - shift).pow(2).mean(-1, keepdim=True) + 1e-5).sqrt()
    else:
        shift = th.zeros_like(x[:, :1])
        scale = (radius / x.norm(dim=-1, keepdim=True)).clamp(max=1.0)
    return (x - shift) * scale, scale


@pytest.mark.parametrize("normalization, radius", [("layer_norm", None), ("max_norm", 0.38)])
def test_the_metric_is_computed_in_normalised_coordinates(normalization, radius):
    model = trained_model(bisim_normalization=normalization, bisim_max_norm=radius)
    batch, posterior, prior_mean, prior_std, permutation, has_next = pairs(model)
    latent, _ = normalised(posterior.mean[:, :-1][has_next], normalization, radius)
    reward = batch.rewards[:, 1:][has_next]
    # Each next-state Gaussian by the map of its own mean: mean (μ − m)·c, standard deviation σ·c.
    next_mean, scale = normalised(prior_mean[:, 1:][has_next], normalization, radius)
    next_std = prior_std[:, 1:][has_next] * scale
    target = (reward - reward[permutation]).abs() + model.gamma * w2(
        next_mean, next_std, next_mean[permutation], next_std[permutation]
    )
    expected = ((latent - latent[permutation]).abs().sum(-1) - target).pow(2).mean()
    th.testing.assert_close(term(model, batch, posterior, prior_mean, prior_std), expected)
    assert not th.allclose(expected, term(model, batch, posterior, prior_mean, prior_std, normalization="none", max_norm=None))
    if normalization == "max_norm":
        assert (posterior.mean.norm(dim=-1) > radius).any() and (posterior.mean.norm(dim=-1) < radius).any()


def test_the_cosine_distance_compares_the_directions_of_the_latents_and_of_the_next_state_means():
    model = trained_model(bisim_distance="cosine", bisim_reward_scale=1.0)
    batch, posterior, prior_mean, prior_std, permutation, has_next = pairs(model)
    gamma = model.gamma
    mean = posterior.mean[:, :-1][has_next]
    reward = batch.rewards[:, 1:][has_next]
    next_mean = prior_mean[:, 1:][has_next]
    # SimSR: 1 − cos of the latents toward (1 − γ)·|Δr| + γ·(1 − cos) of the next-state means; no standard deviation.
    target = (1 - gamma) * (reward - reward[permutation]).abs() + gamma * (
        1.0 - F.cosine_similarity(next_mean, next_mean[permutation], dim=-1)
    )
    expected = ((1.0 - F.cosine_similarity(mean, mean[permutation], dim=-1)) - target).pow(2).mean()
    th.testing.assert_close(term(model, batch, posterior, prior_mean, prior_std), expected)
    # Invariant to a positive rescaling of every posterior mean (the stds play no part either).
    scaled = posterior._replace(mean=3.0 * posterior.mean)
    th.testing.assert_close(term(model, batch, scaled, 2.0 * prior_mean, 5.0 * prior_std), expected)


#: One run per variant, each with a setting it combines with.
VARIANTS = [
    dict(bisim_target="mean"),
    dict(bisim_target="mean", bisim_pairing="same_action"),
    dict(bisim_normalization="layer_norm"),
    dict(bisim_normalization="max_norm", bisim_max_norm=2.0, bisim_latent="sample"),
    dict(bisim_distance="cosine", bisim_reward_scale=1.0),
    dict(bisim_target="mean", bisim_normalization="layer_norm", bisim_distance="cosine", bisim_pairing="same_action"),
]


@pytest.mark.parametrize("variant", VARIANTS)
def test_each_variant_learns_with_finite_losses_and_is_saved_with_the_model(tmp_path, variant):
    model = trained_model(**variant)
    assert model._n_updates > 0
    for name in ("bisim_loss", "world_model_loss"):
        assert np.isfinite(model.logger.name_to_value[f"train/{name}"]), name
    model.save(tmp_path / "model.zip")
    loaded = DBD.load(tmp_path / "model.zip", device="cpu")
    assert {name: getattr(loaded, name) for name in variant} == variant


def test_the_hybrid_takes_the_variants():
    variant = dict(bisim_target="mean", bisim_normalization="max_norm", bisim_max_norm=1.5, bisim_distance="cosine")
    model = Dreamer("MlpPolicy", "Pendulum-v1", seed=0, bisim_coef=0.5, **variant, **TINY_ALGO_KWARGS)
    model.learn(120)
    assert {name: getattr(model, name) for name in variant} == variant
    for name in ("bisim_loss", "reconstruction_loss"):
        assert np.isfinite(model.logger.name_to_value[f"train/{name}"]), name


def test_a_model_saved_before_the_variants_loads_with_their_defaults():
    path = pathlib.Path(__file__).parent / "data" / "dbd_pendulum.zip"
    with zipfile.ZipFile(path) as archive:
        saved = json.loads(archive.read("data"))
    names = ("bisim_target", "bisim_normalization", "bisim_max_norm", "bisim_distance")
    assert not any(name in saved for name in names)
    model = DBD.load(path, device="cpu")
    assert tuple(getattr(model, name) for name in names) == ("sample", "none", None, "l1")
    # Whatever the constructor's defaults are: the values such a model was trained with, unless load is told otherwise.
    assert {name: getattr(model, name) for name in (*names, "auxiliary_losses")} == ADDED_OPTIONS
    told = DBD.load(path, device="cpu", bisim_normalization="layer_norm")
    assert (told.bisim_normalization, told.bisim_target) == ("layer_norm", "sample")
