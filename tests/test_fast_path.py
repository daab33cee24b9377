"""
The fast training update: channels-last convolutions by default, one critic pass for both behaviour losses, and the
update compiled loop by loop (:func:`sb3_dbd.compiled_update.compile_update`) give the plain update's losses and
parameters; ``scripts/benchmark_train.py --baseline naive`` times it against a straightforward eager update.
"""

import copy
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.envs import FakeImageEnv

from conftest import TINY_ALGO_KWARGS, TINY_POLICY_KWARGS
from sb3_dbd import DBD
from sb3_dbd.compiled_update import compile_update
from sb3_dbd.dbd import frozen
from sb3_dbd.losses import lambda_return

REPO = Path(__file__).resolve().parents[1]
LOSSES = ["reward_loss", "kl_loss", "bisim_loss", "world_model_loss", "actor_loss", "value_loss", "imagined_return"]
#: Plain SGD, so that an update moves each weight by its gradient times the learning rate: equal gradients give equal
#: weights (Adam's first steps move every weight by about the learning rate, amplifying float32 rounding of tiny
#: gradients into differences of that size). No clipping, for the same reason.
ALGO_KWARGS = dict(TINY_ALGO_KWARGS, max_grad_norm=1e9, policy_kwargs=dict(TINY_POLICY_KWARGS, optimizer_class=th.optim.SGD))


def image_env():
    env = FakeImageEnv(screen_height=64, screen_width=64, n_channels=3, discrete=False)
    env.observation_space.seed(0)  # its images: the same in every run
    return env


@pytest.fixture(scope="module")
def trained():
    """A tiny image model after one train() call, its buffer filled."""
    model = DBD("CnnPolicy", image_env(), seed=0, **ALGO_KWARGS)
    model.learn(120)
    return model


def twin(model, **options):
    """A model with ``options`` and ``model``'s parameters, optimizer states and replay buffer."""
    other = DBD("CnnPolicy", image_env(), seed=0, **ALGO_KWARGS, **options)
    other.policy.load_state_dict(model.policy.state_dict())
    for name in ("world_model", "actor", "critic"):
        getattr(other, name).optimizer.load_state_dict(getattr(model, name).optimizer.state_dict())
    other.replay_buffer = model.replay_buffer
    return other


def update(model, batch, seed=3):
    model.policy.set_training_mode(True)
    th.manual_seed(seed)
    return {name: value.item() for name, value in model._gradient_step(batch).items()}


def sample(model, batch_size=4, seed=0):
    """Windows of ``model``'s buffer drawn with their own seed (not the test order's state of NumPy's generator)."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        return model.replay_buffer.sample(batch_size)
    finally:
        np.random.set_state(state)


@contextmanager
def one_thread():
    """One torch thread, so that every sum of a kernel adds its terms in the same order from run to run."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    try:
        yield
    finally:
        th.set_num_threads(threads)


def assert_same_gradient(name, expected, actual, rtol):
    """``actual`` equals ``expected`` (a parameter's gradient, or both None) up to ``rtol`` of its largest element."""
    assert (actual is None) == (expected is None), name
    if expected is None:
        return
    scale = expected.abs().max().item()
    difference = (actual - expected).abs().max().item()
    share = difference / scale if scale > 0 else float("inf") if difference > 0 else 0.0
    assert difference <= rtol * scale, (
        f"{name}: the gradients differ by up to {difference:.3g}, {share:.3g} of its largest gradient ({scale:.3g}); "
        f"allowed: {rtol:g} of it"
    )


def assert_same_weights(name, starts, expected, actual, rtol):
    """
    ``actual`` equals ``expected`` (float32 weights after steps from ``starts`` whose gradients agree up to ``rtol``)
    up to ``rtol`` of the largest step, plus one float32 step (steps that differ in their last bits can round the new
    weight to the neighbouring float32: 1.5e-8 apart at 0.2), plus how far apart they started.
    """
    expected, actual = expected.detach(), actual.detach()
    spacing = th.nextafter(expected.abs(), th.tensor(float("inf"))) - expected.abs()
    largest_step = (expected - starts[0]).abs().max().item()
    difference = (actual - expected).abs()
    assert (difference <= spacing + rtol * largest_step + (starts[1] - starts[0]).abs()).all(), (
        f"{name}: the weights differ by up to {difference.max().item():.3g}, {(difference / spacing).max().item():.3g} "
        f"float32 steps; allowed: one float32 step plus {rtol:g} of the largest step ({largest_step:.3g})"
    )


def assert_same_update(expected_model, actual_model, batch, loss_rtol, gradient_rtol):
    """
    The losses agree up to ``loss_rtol``, the gradients of the update up to ``gradient_rtol`` of each parameter's
    largest one, and so the weights after it (plain SGD: each step is the gradient times the learning rate).
    """
    starts = [[p.detach().clone() for p in model.policy.parameters()] for model in (expected_model, actual_model)]
    expected, actual = update(expected_model, batch), update(actual_model, batch)
    for name in LOSSES:
        assert actual[name] == pytest.approx(expected[name], rel=loss_rtol), name
    named = expected_model.policy.named_parameters()
    for (name, a), b, *start in zip(named, actual_model.policy.parameters(), *starts, strict=True):
        assert_same_gradient(name, a.grad, b.grad, gradient_rtol)
        assert_same_weights(name, start, a, b, gradient_rtol)


def test_channels_last_is_the_default_and_gives_the_contiguous_update(trained):
    default, contiguous = twin(trained), twin(trained, channels_last=False)
    assert default.channels_last and default.world_model.image_memory_format == th.channels_last
    assert default.world_model.encoder.cnn[0].weight.is_contiguous(memory_format=th.channels_last)
    assert not contiguous.world_model.encoder.cnn[0].weight.is_contiguous(memory_format=th.channels_last)
    # The two layouts run the convolutions as different kernels, whose float32 sums add their terms in another order:
    # the gradients may differ by rounding, which the recurrent steps carry on. Measured on one thread, on eight sets of
    # images: up to 3.4e-6 of a parameter's largest gradient, and weights equal or one float32 apart. With the fixed
    # images and one thread the comparison gives the same result in every run; 1e-4 leaves a margin of 30.
    with one_thread():
        assert_same_update(contiguous, default, sample(trained), loss_rtol=1e-5, gradient_rtol=1e-4)


def behaviour_by_hand(policy, posterior, horizon, gamma, td_lambda):
    """
    Dreamer's actor and value losses with two critic passes (the actor's through the frozen critic, the value loss's on
    detached states), each loss's gradient taken for its own network only, and the Adam steps.
    """
    world_model, actor, critic = policy.world_model, policy.actor, policy.critic
    deter, stoch = posterior.deter.detach().flatten(0, 1), posterior.stoch.detach().flatten(0, 1)
    with frozen(world_model, critic):
        features, _ = world_model.rssm.imagine(deter, stoch, lambda f: actor.sample(f)[0], horizon)
        rewards = world_model.reward(features[1:])
        values = critic(features).squeeze(-1)
        continues = th.full_like(rewards, gamma)
        if world_model.continuation_head is not None:
            continues = gamma * th.sigmoid(world_model.continuation_logits(features[1:]))
        returns = lambda_return(rewards, values, continues, td_lambda)
        weights = th.cumprod(th.cat([th.ones_like(continues[:1]), continues[:-1]]), dim=0).detach()
        actor_loss = -(weights * returns).mean()
    value_loss = (weights * 0.5 * (critic(features[:-1].detach()).squeeze(-1) - returns.detach()).pow(2)).mean()
    for network, loss in ((actor, actor_loss), (critic, value_loss)):
        network.optimizer.zero_grad()
        gradients = th.autograd.grad(loss, list(network.parameters()))
        for parameter, gradient in zip(network.parameters(), gradients, strict=True):
            parameter.grad = gradient
    actor.optimizer.step()
    critic.optimizer.step()
    return actor_loss.item(), value_loss.item()


def test_one_critic_pass_gives_the_two_pass_behaviour_update(trained):
    model = twin(trained)
    model.policy.set_training_mode(True)
    _, posterior = model._world_model_losses(trained.replay_buffer.sample(4))
    reference = copy.deepcopy(model.policy)  # the optimizers are copied along with the parameters they hold
    th.manual_seed(5)
    metrics = model._behavior_step(posterior)
    th.manual_seed(5)
    actor_loss, value_loss = behaviour_by_hand(reference, posterior, model.imagination_horizon, model.gamma, model.td_lambda)
    assert metrics["actor_loss"].item() == pytest.approx(actor_loss, rel=1e-6)
    assert metrics["value_loss"].item() == pytest.approx(value_loss, rel=1e-6)
    for network in ("actor", "critic"):
        for a, b in zip(getattr(reference, network).parameters(), getattr(model, network).parameters(), strict=True):
            th.testing.assert_close(b.grad, a.grad, rtol=1e-5, atol=1e-8)
            th.testing.assert_close(b, a, rtol=0, atol=1e-7)
    for a, b in zip(reference.world_model.parameters(), model.world_model.parameters(), strict=True):
        assert th.equal(a, b)  # the behaviour step leaves the world model alone


def test_one_critic_pass_keeps_no_critic_gradient_from_the_actor_loss(trained):
    model = twin(trained)
    model.policy.set_training_mode(True)
    _, posterior = model._world_model_losses(trained.replay_buffer.sample(4))
    behavior = model._behavior_losses(posterior)
    model._step(model.critic.optimizer, model.critic, behavior["value_loss"], retain_graph=True)
    critic_gradients = [p.grad.clone() for p in model.critic.parameters()]
    model._step(model.actor.optimizer, model.actor, behavior["actor_loss"])
    for kept, parameter in zip(critic_gradients, model.critic.parameters(), strict=True):
        assert th.equal(parameter.grad, kept)  # the actor's backward pass added nothing to the critic
    assert all(p.grad is None for p in model.world_model.parameters())


@pytest.mark.slow
def test_compiled_update_gives_the_eager_update(trained):
    eager, compiled = twin(trained), twin(trained)
    compile_update(compiled, backend="aot_eager")  # dynamo and AOTAutograd graphs, run by the eager kernels
    assert compiled.world_model.compiled_update_mode == "default"
    assert compiled.policy.state_dict().keys() == eager.policy.state_dict().keys()
    batch = sample(trained)
    # The decomposed kernels (e.g. ELU as exp(x) - 1) round differently from the fused eager ones: measured up to
    # 2.5e-6 of a parameter's largest gradient.
    with one_thread():
        assert_same_update(eager, compiled, batch, loss_rtol=1e-4, gradient_rtol=1e-4)
        assert_same_update(eager, compiled, batch, loss_rtol=1e-4, gradient_rtol=1e-4)  # the second replays the graphs


def test_compile_update_rejects_cuda_graphs_off_a_gpu_and_a_second_compile(trained):
    if th.cuda.is_available():
        pytest.skip("a CUDA device is present")
    model = twin(trained)
    with pytest.raises(ValueError, match=r"mode='reduce-overhead'.* needs a model on a CUDA device, but the model is on cpu"):
        compile_update(model, mode="reduce-overhead")
    compile_update(model)
    with pytest.raises(ValueError, match="already compiled"):
        compile_update(model)
    with pytest.raises(ValueError, match="already compiled"):
        compile_update(twin(trained, torch_compile=True))


def run_benchmark(*args):
    return subprocess.run(
        [sys.executable, str(REPO / "scripts" / "benchmark_train.py"), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env={"PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "PATH": ""},
    )


def test_benchmark_times_dbd_against_the_straightforward_update():
    args = ("--baseline", "naive", "--sizes", "small", "--steps", "1", "--rounds", "1", "--threads", "1", "--profile")
    result = run_benchmark(*args)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "1 torch threads" in result.stdout and "ratio = DBD.train() s/update / NaiveDreamer s/update" in result.stdout
    rows = [line.split() for line in result.stdout.splitlines() if line.startswith("small ")]
    assert len(rows) == 1
    naive_s, dbd_s, ratio, naive_gflop, dbd_gflop = rows[0][3:8]
    assert float(ratio.rstrip("x")) == pytest.approx(float(dbd_s) / float(naive_s), abs=0.011)
    assert 0 < float(naive_gflop) < float(dbd_gflop)  # DBD also trains a critic and the bisimulation term
    # The profile: seconds and GFLOP per operator group for each update, and their sums.
    lines = result.stdout.splitlines()
    start = lines.index("  operators                naive s     DBD s  naive GF    DBD GF")
    groups = {line[:24].strip(): [float(value) for value in line[24:].split()] for line in lines[start + 1 : start + 11]}
    assert list(groups)[:3] == ["convolution backward", "convolution forward", "matrix products"]
    assert list(groups)[-2:] == ["the rest", "all"]
    for column in (0, 1, 2, 3):
        total = sum(values[column] for name, values in groups.items() if name != "all")
        assert groups["all"][column] == pytest.approx(total, abs=0.006 if column < 2 else 0.06)
        assert groups["convolution forward"][column] > 0 and groups["matrix products"][column] > 0
    # Both updates run the same encoder; the FLOPs counted by group add up to the row's totals.
    assert groups["convolution forward"][2] == groups["convolution forward"][3]
    assert groups["all"][2] == pytest.approx(float(naive_gflop), abs=0.06)
    assert groups["all"][3] == pytest.approx(float(dbd_gflop), abs=0.06)


def test_benchmark_profile_needs_the_naive_baseline():
    result = run_benchmark("--sizes", "small", "--profile")
    assert result.returncode == 2
    assert "--profile profiles the comparison with the straightforward update: add --baseline naive" in result.stderr


def test_benchmark_naive_baseline_needs_rgb_sizes():
    result = run_benchmark("--baseline", "naive", "--sizes", "pixel-check")
    assert result.returncode != 0
    assert "--baseline naive compares on 3-channel images: pass --sizes quick, dreamer-v1 or small" in result.stderr
