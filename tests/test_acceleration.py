"""
bfloat16 autocast, channels-last convolutions and torch.compile: same losses and updates as the plain float32 step; the
reuse of freed memory.
"""

import copy
import platform
import subprocess
import sys

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.envs import FakeImageEnv
from stable_baselines3.common.preprocessing import preprocess_obs

from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD, Dreamer, memory

LOSSES = ["reward_loss", "kl_loss", "bisim_loss", "reconstruction_loss", "world_model_loss", "actor_loss", "value_loss"]


def image_env():
    return FakeImageEnv(screen_height=64, screen_width=64, n_channels=3, discrete=False)


def filled_models(algo=DBD, env_fn=image_env, policy="CnnPolicy", reference_options=None, **options):
    """
    A float32 reference model (with ``reference_options``) and one with ``options``, equal parameters and optimizer
    states (copies, not shared tensors), the same replay buffer.
    """
    kwargs = dict(TINY_ALGO_KWARGS, reconstruction_coef=1.0, bisim_coef=0.5)
    reference = algo(policy, env_fn(), seed=0, **kwargs, **(reference_options or {}))
    reference.learn(120)  # fills the buffer and makes one train() call
    other = algo(policy, env_fn(), seed=0, **kwargs, **options)
    other.policy.load_state_dict(reference.policy.state_dict())
    for name in ("world_model", "actor", "critic"):
        state = copy.deepcopy(getattr(reference, name).optimizer.state_dict())
        getattr(other, name).optimizer.load_state_dict(state)
    other.replay_buffer = reference.replay_buffer
    return reference, other


def gradient_step(model, batch):
    model.policy.set_training_mode(True)
    th.manual_seed(3)
    return {name: value.item() for name, value in model._gradient_step(batch).items() if name in LOSSES}


def flat_gradient(module):
    return th.cat([p.grad.flatten() for p in module.parameters() if p.grad is not None])


def assert_same_step(reference, other, loss_rtol, cosine_tol, norm_rtol):
    """Equal losses, and per network gradients of equal direction (cosine) and norm, on one batch."""
    batch = reference.replay_buffer.sample(4)
    expected, actual = gradient_step(reference, batch), gradient_step(other, batch)
    assert set(actual) == set(LOSSES)
    for name in LOSSES:
        assert actual[name] == pytest.approx(expected[name], rel=loss_rtol), name
    # Gradients, not the updated weights: Adam's first steps move every weight by about the learning rate whatever
    # its gradient, so weights with near-zero gradients would differ by chance.
    for name in ("world_model", "actor", "critic"):
        a, b = flat_gradient(getattr(reference, name)), flat_gradient(getattr(other, name))
        assert th.nn.functional.cosine_similarity(a, b, dim=0).item() > 1 - cosine_tol, name
        assert b.norm().item() == pytest.approx(a.norm().item(), rel=norm_rtol), name


def test_channels_last_gives_the_float32_step():
    reference, fast = filled_models(reference_options=dict(channels_last=False), channels_last=True)
    conv = fast.world_model.encoder.cnn[0].weight
    assert conv.is_contiguous(memory_format=th.channels_last) and not conv.is_contiguous()
    assert_same_step(reference, fast, loss_rtol=1e-4, cosine_tol=1e-5, norm_rtol=2e-3)


@pytest.mark.parametrize("channels_last", [False, True])
def test_image_preprocessing_gives_sb3_values_in_the_encoder_layout(channels_last):
    model = DBD("CnnPolicy", image_env(), channels_last=channels_last, **TINY_ALGO_KWARGS)
    images = th.randint(0, 256, (2, 3, 3, 64, 64), dtype=th.uint8)  # [B, T, C, H, W]
    kept = images.clone()
    processed = model.policy.preprocess(images)
    expected = preprocess_obs(images, model.observation_space, normalize_images=True)
    assert processed.dtype == th.float32 and th.equal(processed, expected) and th.equal(images, kept)
    flat = processed.flatten(0, 1)  # what WorldModel.embed encodes
    layout = th.channels_last if channels_last else th.contiguous_format
    assert flat.is_contiguous(memory_format=layout)
    assert th.equal(model.policy.preprocess(images[0]), expected[0])  # one frame per env, as when acting
    floats = th.rand(4, 3, 64, 64)  # already floats: SB3's preprocessing, the input left as it was
    assert th.equal(model.policy.preprocess(floats), preprocess_obs(floats, model.observation_space))


def test_bfloat16_autocast_stays_close_and_keeps_float32_state():
    reference, fast = filled_models(precision="bfloat16")
    # bfloat16 products have 8-bit mantissas: losses agree to about 0.3% here, not to float32 precision.
    assert_same_step(reference, fast, loss_rtol=0.02, cosine_tol=1e-4, norm_rtol=2e-2)
    assert all(p.dtype == th.float32 for p in fast.policy.parameters())
    for state in fast.world_model.optimizer.state.values():
        assert state["exp_avg"].dtype == th.float32
    observations = fast.policy.preprocess(fast.replay_buffer.sample(4).observations)
    with reference._autocast():
        assert reference.world_model.embed(observations).dtype == th.float32
    with fast._autocast():
        assert fast.world_model.embed(observations).dtype == th.bfloat16  # the convolutions ran in bfloat16
        losses, posterior = fast._world_model_losses(fast.replay_buffer.sample(4))
    assert all(loss.dtype == th.float32 for loss in losses.values())
    assert posterior.mean.dtype == posterior.std.dtype == th.float32


def test_bfloat16_acting_is_float32():
    reference, fast = filled_models(precision="bfloat16")
    obs = reference.get_env().reset()
    state = reference.policy.initial_state(1)
    expected, _ = reference.predict(obs, state=state, episode_start=np.ones(1, bool), deterministic=True)
    actual, _ = fast.predict(obs, state=state, episode_start=np.ones(1, bool), deterministic=True)
    np.testing.assert_array_equal(actual, expected)


def test_torch_compile_gives_the_eager_step_and_an_eager_state_dict(tmp_path):
    reference, compiled = filled_models(algo=Dreamer, torch_compile=True)
    assert_same_step(reference, compiled, loss_rtol=1e-4, cosine_tol=1e-5, norm_rtol=2e-3)
    assert compiled.policy.state_dict().keys() == reference.policy.state_dict().keys()
    compiled.save(tmp_path / "compiled.zip")
    assert Dreamer.load(tmp_path / "compiled.zip", env=image_env()).torch_compile is True
    eager = Dreamer.load(tmp_path / "compiled.zip", env=image_env(), torch_compile=False)  # e.g. where no compiler is
    assert eager.torch_compile is False
    for a, b in zip(eager.policy.parameters(), compiled.policy.parameters(), strict=True):
        th.testing.assert_close(a, b, rtol=0, atol=0)


def test_torch_compile_options_reach_torch_compile():
    graphs = []

    def counting_backend(graph_module, example_inputs):
        graphs.append(graph_module)
        return graph_module.forward

    model = DBD("MlpPolicy", "Pendulum-v1", torch_compile={"backend": counting_backend}, **TINY_ALGO_KWARGS)
    model.learn(110)
    assert len(graphs) >= 3  # embed, the observe step and the imagine step each became a graph
    acting = len(graphs)
    model.predict(model.get_env().reset(), state=model.policy.initial_state(1), episode_start=np.ones(1, bool))
    assert len(graphs) == acting  # acting stays eager


def test_options_survive_save_and_load(tmp_path):
    model = DBD("MlpPolicy", "Pendulum-v1", precision="bfloat16", channels_last=True, **TINY_ALGO_KWARGS)
    model.learn(110)
    model.save(tmp_path / "model.zip")
    loaded = DBD.load(tmp_path / "model.zip", env=model.get_env())
    assert (loaded.precision, loaded.channels_last, loaded.torch_compile) == ("bfloat16", True, False)
    loaded.learn(60, reset_num_timesteps=False)
    assert np.isfinite(loaded.logger.name_to_value["train/world_model_loss"])


@pytest.mark.parametrize(
    "options, message",
    [
        ({"precision": "float16"}, "gradient scaler: use bfloat16"),
        ({"precision": "fp32"}, "precision must be one of"),
        ({"torch_compile": "yes"}, "torch_compile must be a bool or a dict"),
    ],
)
def test_bad_options_raise(options, message):
    with pytest.raises(ValueError, match=message):
        DBD("MlpPolicy", "Pendulum-v1", **TINY_ALGO_KWARGS, **options)


FAULTS_SCRIPT = """
import resource, sys
import torch as th
from sb3_dbd.memory import keep_freed_memory

applied = [keep_freed_memory(keep == "keep") for keep in sys.argv[1:]]
for _ in range(3):
    th.ones(2**24)  # 64 MiB, freed at once: the heap settles into reusing two blocks
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    th.ones(2**24)  # written: 16,384 pages of 4 KiB each
print(all(applied), resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def page_faults_of_large_tensors(*settings: str) -> tuple[bool, int]:
    """Minor page faults of five 64 MiB tensors in a fresh process after ``keep_freed_memory`` calls (``keep``/``default``)."""
    output = subprocess.run([sys.executable, "-c", FAULTS_SCRIPT, *settings], capture_output=True, text=True, check=True)
    applied, faults = output.stdout.split()
    return applied == "True", int(faults)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="keep_freed_memory needs glibc")
def test_keep_freed_memory_reuses_the_pages_of_freed_tensors():
    _, default_faults = page_faults_of_large_tensors()
    kept = [page_faults_of_large_tensors("keep") for _ in range(3)]
    restored, restored_faults = page_faults_of_large_tensors("keep", "default")
    assert all(applied for applied, _ in kept) and restored
    assert default_faults > 4 * 16_384  # glibc maps fresh pages for every large tensor
    # The freed pages are reused: in the best of three fresh processes at most two of the five tensors map fresh
    # pages, against all five by default. How many do (none, one or two) varies from process to process with how the
    # heap's blocks settle, more often two on a loaded machine.
    assert min(faults for _, faults in kept) < 2 * 16_384 + 1_000
    assert restored_faults > 4 * 16_384


def test_keep_freed_memory_option_applies_it_once_per_setup_and_is_saved(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(memory, "keep_freed_memory", lambda: calls.append("keep") or True)
    model = DBD("MlpPolicy", "Pendulum-v1", keep_freed_memory=True, **TINY_ALGO_KWARGS)
    assert calls == ["keep"]
    DBD("MlpPolicy", "Pendulum-v1", **TINY_ALGO_KWARGS)
    assert calls == ["keep"]  # off by default
    model.save(tmp_path / "model.zip")
    assert DBD.load(tmp_path / "model.zip").keep_freed_memory is True
    assert calls == ["keep", "keep"]


def test_keep_freed_memory_warns_where_it_cannot_apply(monkeypatch):
    monkeypatch.setattr(memory, "_glibc", lambda: None)
    with pytest.warns(UserWarning, match="keep_freed_memory=True has no effect here: the C library is not glibc"):
        DBD("MlpPolicy", "Pendulum-v1", keep_freed_memory=True, **TINY_ALGO_KWARGS)
