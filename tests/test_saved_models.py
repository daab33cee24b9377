"""Models saved before the option clean-up (tests/data/, saved with the tiny networks of conftest.py on Pendulum-v1)."""

import json
import pathlib
import re
import zipfile

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD
from sb3_dbd.removed_options import REMOVED_OPTIONS, migrate_saved_options

DATA = pathlib.Path(__file__).parent / "data"


def replay_stored_rollout(model, name):
    """Deterministic actions and final latent of the rollout stored next to the model, as the model gives them now."""
    stored = np.load(DATA / f"{name}.npz")
    actions, state = [], None
    for obs, start in zip(stored["observations"], stored["episode_starts"], strict=True):
        action, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
        actions.append(action)
    return stored, np.stack(actions), state


@pytest.mark.parametrize("name", ["dbd_pendulum", "dbd_pendulum_self_prediction"])
def test_model_saved_before_the_clean_up_predicts_as_before_and_keeps_training(name):
    model = DBD.load(DATA / f"{name}.zip", env=make_vec_env("Pendulum-v1", n_envs=1, seed=0), device="cpu")
    stored, actions, state = replay_stored_rollout(model, name)
    # Equal up to float32 rounding: the stored rollout was computed on a CPU without AVX-512, and other vector
    # kernels sum in another order (differences of about 1e-8 after the rollout's 12 steps).
    np.testing.assert_allclose(actions, stored["actions"], rtol=1e-5, atol=1e-6)
    for array, key in zip(state, ("deter", "stoch", "prev_action"), strict=True):
        np.testing.assert_allclose(array, stored[key], rtol=1e-5, atol=1e-6)
    assert not any(option in vars(model) for option in (*REMOVED_OPTIONS, "self_prediction_horizon"))
    # Saved when the continuation head was built by default: it keeps it (and its trained weights).
    assert model.policy_kwargs["use_continuation"] is True and model.world_model.continuation_head is not None
    assert model._n_updates == 2 and len(model.world_model.optimizer.state_dict()["state"]) > 0
    # Saved when Dreamer v1's KL was the default: it keeps its stored settings, not today's defaults (0 and 0.8).
    assert (model.kl_free_nats, model.kl_balance) == (3.0, 0.5)
    model.learn(60, reset_num_timesteps=False)
    assert model._n_updates > 2
    assert np.isfinite(model.logger.name_to_value["train/world_model_loss"])


def test_self_prediction_of_an_old_model_moves_into_auxiliary_losses_with_its_head():
    model = DBD.load(DATA / "dbd_pendulum_self_prediction.zip", device="cpu")
    assert model.auxiliary_losses == {"self_prediction": {"horizon": 2, "coef": 1.0}}
    with zipfile.ZipFile(DATA / "dbd_pendulum_self_prediction.zip") as archive:
        with archive.open("policy.pth") as file:
            saved = th.load(file, map_location="cpu")
        with archive.open("world_model.optimizer.pth") as file:
            saved_moments = th.load(file, map_location="cpu")["state"]
    old_head = {key: value for key, value in saved.items() if key.startswith("world_model.self_prediction_head.")}
    assert len(old_head) == 6  # three linear layers
    head = model.world_model.auxiliary["self_prediction"].head.state_dict()
    for key, value in old_head.items():
        assert th.equal(head[key.removeprefix("world_model.self_prediction_head.")], value)
    # The head's Adam moments are restored too: the world model's parameters keep their order.
    moments = model.world_model.optimizer.state_dict()["state"]
    head_ids = {id(p) for p in model.world_model.auxiliary.parameters()}
    indices = [i for i, p in enumerate(model.world_model.parameters()) if id(p) in head_ids]
    assert len(indices) == 6 and indices[-1] == len(moments) - 1
    for i, p in zip(indices, model.world_model.auxiliary.parameters(), strict=True):
        assert moments[i]["exp_avg"].shape == p.shape and th.equal(moments[i]["exp_avg"], saved_moments[i]["exp_avg"])


def test_model_saved_with_a_removed_option_fails_to_load_naming_it():
    with pytest.raises(ValueError, match=r"saved with overshooting_horizon=2: that option has been removed .* Retrain it"):
        DBD.load(DATA / "dbd_pendulum_overshooting.zip", device="cpu")


@pytest.mark.parametrize(
    "saved, named",
    [
        ({"overshooting_horizon": 5, "overshooting_coef": 1.0}, "overshooting_horizon=5"),
        ({"latent_overshooting_horizon": 3}, "latent_overshooting_horizon=3"),
        ({"inverse_dynamics_coef": 10.0}, "inverse_dynamics_coef=10.0"),
        ({"bisim_latent_distance": "l2"}, "bisim_latent_distance='l2'"),
        ({"bisim_target": "mean"}, "bisim_target='mean'"),
        ({"bisim_normalization": "max_norm", "bisim_max_norm": 2.0}, "bisim_normalization='max_norm'"),
        ({"bisim_normalization": "layer_norm", "bisim_max_norm": None}, "bisim_normalization='layer_norm'"),
        ({"bisim_distance": "cosine"}, "bisim_distance='cosine'"),
        ({"auxiliary_losses": {"inverse_dynamics": {"coef": 1.0}}}, "auxiliary_losses['inverse_dynamics']"),
    ],
)
def test_every_removed_option_that_was_used_is_named(saved, named):
    with pytest.raises(ValueError, match=f"saved with {re.escape(named)}:"):
        migrate_saved_options(dict(saved))


def saved_with(tmp_path: pathlib.Path, **attributes) -> pathlib.Path:
    """A tiny DBD saved now, with ``attributes`` written into its saved data as an earlier version would have."""
    path = tmp_path / "model.zip"
    DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS).save(path)
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    members["data"] = json.dumps({**json.loads(members["data"]), **attributes}).encode()
    with zipfile.ZipFile(path, "w") as archive:
        for name, content in members.items():
            archive.writestr(name, content)
    return path


def test_a_model_saved_with_the_bisimulation_variants_left_off_loads_and_one_that_used_them_is_refused(tmp_path):
    left_off = dict(bisim_target="sample", bisim_normalization="none", bisim_max_norm=None, bisim_distance="l1")
    model = DBD.load(saved_with(tmp_path, **left_off), device="cpu")
    assert not any(hasattr(model, name) for name in left_off) and model.bisim_latent == "mean"
    with pytest.raises(ValueError, match=r"saved with bisim_distance='cosine': that option has been removed from DBD"):
        DBD.load(saved_with(tmp_path, **{**left_off, "bisim_distance": "cosine"}), device="cpu")
    used = {"self_prediction": {"horizon": 5}, "inverse_dynamics": {"coef": 1.0}}
    with pytest.raises(ValueError, match=r"saved with auxiliary_losses\['inverse_dynamics'\]: .* Retrain it"):
        DBD.load(saved_with(tmp_path, auxiliary_losses=used), device="cpu")


def test_removed_options_left_off_are_dropped_and_self_prediction_migrated():
    attributes = {name: value for name, value in REMOVED_OPTIONS.items()} | {"overshooting_coef": 0.5, "gamma": 0.99}
    attributes.update(self_prediction_horizon=0, self_prediction_coef=1.0)
    migrate_saved_options(attributes)
    assert attributes == {"gamma": 0.99}
    attributes = {"self_prediction_horizon": 5, "self_prediction_coef": 2.0}
    migrate_saved_options(attributes)
    assert attributes == {"auxiliary_losses": {"self_prediction": {"horizon": 5, "coef": 2.0}}}
