import numpy as np
import pytest
import torch as th
from conftest import TINY_ALGO_KWARGS

from sb3_dbd import DBD, Dreamer
from sb3_dbd.datasets import PairedDataset, collect_paired
from sb3_dbd.envs import make_dmc_env
from sb3_dbd.representation import (
    bisimulation_scatter,
    dataset_buffer,
    evaluate_representation,
    filter_views,
    OPEN_LOOP_STEPS,
    fit_world_model,
    model_images,
    prior_metrics,
)

N_STEPS, EPISODE_STEPS = 40, 15


@pytest.fixture(scope="module")
def paired() -> PairedDataset:
    return collect_paired("cartpole-swingup", N_STEPS, seed=0, action_repeat=8, max_episode_steps=EPISODE_STEPS)


@pytest.fixture(scope="module")
def heldout() -> PairedDataset:
    return collect_paired("cartpole-swingup", 30, seed=1, action_repeat=8, max_episode_steps=EPISODE_STEPS)


@pytest.fixture(scope="module")
def env():
    env = make_dmc_env("cartpole", "swingup", distractor="video", action_repeat=8)
    yield env
    env.close()


def _model(env, cls=DBD, **kwargs) -> DBD:
    return cls("CnnPolicy", env, seed=0, **{**TINY_ALGO_KWARGS, **kwargs})


def test_dataset_buffer_holds_the_dataset(paired):
    buffer = dataset_buffer(paired, ("A", "C"), sequence_length=8)
    assert buffer.n_envs == 2 and buffer.size() == 2 * N_STEPS
    np.testing.assert_array_equal(buffer.observations[:N_STEPS, 0], paired.observations["A"])
    np.testing.assert_array_equal(buffer.observations[:N_STEPS, 1], paired.observations["C"])
    for stream in range(2):
        np.testing.assert_array_equal(buffer.actions[:N_STEPS, stream], paired.actions)
        np.testing.assert_array_equal(buffer.rewards[:N_STEPS, stream], paired.rewards)
        np.testing.assert_array_equal(buffer.is_first[:N_STEPS, stream], paired.is_first)
        assert not buffer.is_terminal[:N_STEPS, stream].any()  # episode ends are time limits
    batch = buffer.sample(5)
    assert batch.observations.shape == (5, 8, 64, 64, 3) and batch.observations.dtype == th.uint8
    first = dataset_buffer(paired, ("A",), sequence_length=8, channels_first=True).observations[:N_STEPS, 0]
    np.testing.assert_array_equal(first, paired.observations["A"].transpose(0, 3, 1, 2))


def test_dataset_buffer_bad_views(paired):
    with pytest.raises(ValueError, match="views must name views of the dataset"):
        dataset_buffer(paired, ("A", "D"), sequence_length=8)
    with pytest.raises(ValueError, match="views must name views of the dataset"):
        dataset_buffer(paired, (), sequence_length=8)


def test_model_images(env, paired):
    model = _model(env)
    images = paired.observations["A"][:3]
    assert model.observation_space.shape == (3, 64, 64)  # SB3 transposes images for a CnnPolicy
    np.testing.assert_array_equal(model_images(model, images), images.transpose(0, 3, 1, 2))
    with pytest.raises(ValueError, match=r"The model observes \(3, 64, 64\) but the dataset's images are \(32, 32, 3\)"):
        model_images(model, np.zeros((1, 32, 32, 3), np.uint8))


def test_fit_takes_the_world_model_step_of_train(env, paired):
    """One fitted update changes the world model exactly as one update of ``train()`` (``_gradient_step``) does."""
    trained, fitted = _model(env), _model(env)
    buffer = dataset_buffer(paired, sequence_length=trained.sequence_length, channels_first=True)
    actor = {k: v.clone() for k, v in fitted.actor.state_dict().items()}
    np.random.seed(3), th.manual_seed(3)
    trained.policy.set_training_mode(True)
    trained._gradient_step(buffer.sample(trained.batch_size))
    np.random.seed(3), th.manual_seed(3)
    history = fit_world_model(fitted, paired, 1)
    after_train, after_fit = trained.world_model.state_dict(), fitted.world_model.state_dict()
    assert all(th.equal(after_train[k], after_fit[k]) for k in after_train)
    assert not all(th.equal(v, trained.actor.state_dict()[k]) for k, v in actor.items())  # train() moved the actor
    assert all(th.equal(v, fitted.actor.state_dict()[k]) for k, v in actor.items())  # fitting did not
    assert {"world_model_loss", "reward_loss", "kl_loss", "bisim_loss"} <= set(history)


def test_fit_trains_the_world_model_only(env, paired):
    model = _model(env, Dreamer)
    world_model = {k: v.clone() for k, v in model.world_model.state_dict().items()}
    others = [{k: v.clone() for k, v in module.state_dict().items()} for module in (model.actor, model.critic)]
    history = fit_world_model(model, paired, 2, batch_size=2)
    assert all(values.shape == (2,) for values in history.values())
    assert "reconstruction_loss" in history and "bisim_loss" not in history
    assert any(not th.equal(v, model.world_model.state_dict()[k]) for k, v in world_model.items())
    for before, module in zip(others, (model.actor, model.critic), strict=True):
        assert all(th.equal(v, module.state_dict()[k]) for k, v in before.items())
    assert not model.policy.training  # back in evaluation mode


def test_fit_bad_arguments(env, paired):
    model = _model(env)
    with pytest.raises(ValueError, match="gradient_steps must be an integer >= 1"):
        fit_world_model(model, paired, 0)


def test_filter_views_resets_at_episode_starts(env, paired):
    model = _model(env)
    views = filter_views(model, paired, ("A", "B"))
    state, embed = views["A"]
    assert state.deter.shape == (N_STEPS, 16) and state.mean.shape == (N_STEPS, 4) and embed.shape[0] == N_STEPS
    th.testing.assert_close(state.stoch, state.mean)  # deterministic: the posterior mean
    # The second episode starts at entry 16: filtering it alone gives the same states.
    start = int(np.flatnonzero(paired.is_first)[1])
    alone = PairedDataset(
        **{
            **vars(paired),
            "observations": {view: images[start:] for view, images in paired.observations.items()},
            "agent_masks": paired.agent_masks[start:],
            "states": paired.states[start:],
            "actions": paired.actions[start:],
            "rewards": paired.rewards[start:],
            "is_first": paired.is_first[start:],
        }
    )
    th.testing.assert_close(filter_views(model, alone, ("A",))["A"][0].mean, state.mean[start:])
    # Different backgrounds, same agent pixels: the latents differ.
    assert not th.allclose(views["B"][0].mean, state.mean)


def test_evaluate_representation(env, paired, heldout):
    model = _model(env)
    metrics = evaluate_representation(model, paired, heldout, n_rank_samples=20)
    expected = {
        "invariance_ratio",
        "background_shift",
        "state_sensitivity",
        "trajectory_invariance_ratio",
        "trajectory_background_shift",
        "trajectory_state_sensitivity",
        "probe_r2_transfer",
        "probe_r2_train_video",
        "reward_error_heldout",
        "order_distance",
        "rank_correlation",
        "prior_kl",
        "open_loop_reward_error_5",
        "open_loop_reward_error_15",
    }
    assert set(metrics) == expected and all(np.isfinite(v) for v in metrics.values())
    assert metrics["invariance_ratio"] == pytest.approx(metrics["background_shift"] / metrics["state_sensitivity"])
    assert metrics == evaluate_representation(model, paired, heldout, n_rank_samples=20)  # deterministic


def test_evaluate_without_a_background_change(env, paired, heldout):
    """With the held-out view replaced by view A itself, nothing changes with the background."""
    model = _model(env)
    same = PairedDataset(**{**vars(heldout), "observations": {**heldout.observations, "C": heldout.observations["A"]}})
    metrics = evaluate_representation(model, paired, same, n_rank_samples=20)
    # Zero up to float32 rounding (the posterior is evaluated in batches of other shapes).
    assert metrics["invariance_ratio"] == pytest.approx(0.0, abs=1e-4)
    assert metrics["trajectory_invariance_ratio"] == pytest.approx(0.0, abs=1e-4)
    assert metrics["probe_r2_transfer"] == pytest.approx(metrics["probe_r2_train_video"], abs=1e-4)
    assert metrics["state_sensitivity"] > 0


def test_bisimulation_scatter(env, heldout):
    model = _model(env)
    latent, bisim = bisimulation_scatter(model, heldout, n_pairs=25, horizon=5)
    assert latent.shape == bisim.shape == (25,)
    assert np.all(latent >= 0) and np.all(bisim >= 0)
    with pytest.raises(ValueError, match="lower horizon"):
        bisimulation_scatter(model, heldout, horizon=EPISODE_STEPS + 1)


@pytest.fixture(scope="module")
def long_episodes() -> tuple[PairedDataset, PairedDataset]:
    """Fit and held-out datasets whose episodes are longer than the open-loop windows (5 filtered + 15 rolled)."""
    fit = collect_paired("cartpole-swingup", 200, seed=0, action_repeat=8, max_episode_steps=100)
    return fit, collect_paired("cartpole-swingup", 100, seed=1, action_repeat=8, max_episode_steps=100)


def test_a_model_whose_prior_is_untrained_scores_at_chance_on_the_prior_metrics(env, long_episodes):
    fit, heldout = long_episodes
    kwargs = dict(sequence_length=16, batch_size=8)
    untrained = _model(env, **kwargs)
    assert set(OPEN_LOOP_STEPS) == {5, 15}
    for k, value in prior_metrics(untrained, heldout).items():  # a reward head that knows nothing: chance is 1
        assert value >= 1.0, k
    # The floor: no prior gradient from the KL (and no self-prediction, which rolls the prior too).
    trained, starved = _model(env, **kwargs), _model(env, kl_free_nats=1e6, auxiliary_losses={}, **kwargs)
    starting_prior = [p.detach().clone() for p in starved.world_model.rssm.prior_net.parameters()]
    scores = {}
    for name, model in (("trained", trained), ("starved", starved)):
        fit_world_model(model, fit, 100)
        scores[name] = evaluate_representation(model, fit, heldout, n_rank_samples=50)
    for before, after in zip(starting_prior, starved.world_model.rssm.prior_net.parameters(), strict=True):
        assert th.equal(before, after)
    assert scores["starved"]["open_loop_reward_error_5"] >= 1.0 and scores["starved"]["open_loop_reward_error_15"] >= 1.0
    # The posterior learnt to carry the observation, the prior did not follow: its KL stays far above the trained one's.
    assert scores["starved"]["prior_kl"] > 10 * scores["trained"]["prior_kl"] > 0


def test_prior_metrics_draw_from_the_global_random_state_and_restore_it(env, long_episodes):
    _, heldout = long_episodes
    model = _model(env)
    np.random.seed(0)
    first = prior_metrics(model, heldout)
    after = np.random.random()
    np.random.seed(0)
    assert prior_metrics(model, heldout) == first and np.random.random() == after
