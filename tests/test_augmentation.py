import numpy as np
import pytest
import torch as th
from stable_baselines3.common.envs import FakeImageEnv
from torch.nn import functional as F

from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD
from sb3_dbd.augmentation import random_shift


def windows(batch_size=6, length=3, channels=2, size=8):
    return th.arange(batch_size * length * channels * size * size, dtype=th.float32).view(
        batch_size, length, channels, size, size
    )


def offset_of(shifted_window, window, pad):
    """The (top, left) crop of the edge-padded window that gives shifted_window, or None."""
    size = window.shape[-1]
    padded = F.pad(window, (pad, pad, pad, pad), mode="replicate")
    for top in range(2 * pad + 1):
        for left in range(2 * pad + 1):
            if th.equal(padded[..., top : top + size, left : left + size], shifted_window):
                return top, left
    return None


def test_zero_pad_is_the_identity():
    sequences = windows()
    assert random_shift(sequences, 0) is sequences


def test_each_window_is_one_translated_copy_of_itself():
    th.manual_seed(0)
    sequences = windows()
    shifted = random_shift(sequences, 2)
    assert shifted.shape == sequences.shape and shifted.dtype == sequences.dtype
    offsets = [offset_of(shifted[b], sequences[b], 2) for b in range(sequences.shape[0])]
    assert all(offset is not None for offset in offsets)  # every frame of a window moved by the same offset
    assert len(set(offsets)) > 1  # and windows move independently
    for b, (top, left) in enumerate(offsets):
        for t in range(sequences.shape[1]):  # frame by frame: the same crop
            assert offset_of(shifted[b, t], sequences[b, t], 2) == (top, left)


def test_random_shift_rejects_bad_input():
    with pytest.raises(ValueError, match=r"\(B, T, C, H, W\)"):
        random_shift(th.zeros(2, 3, 8, 8), 2)
    with pytest.raises(ValueError, match="pad must be >= 0"):
        random_shift(windows(), -1)


def image_env():
    return FakeImageEnv(screen_height=64, screen_width=64, n_channels=3, discrete=False)


def test_the_world_model_trains_on_shifted_images_and_acting_does_not_shift():
    model = DBD("CnnPolicy", image_env(), seed=0, image_shift=4, **TINY_ALGO_KWARGS)
    model.learn(120)
    batch = model.replay_buffer.sample(4)
    encoded = []
    embed = model.world_model.embed
    model.world_model.embed = lambda observations: encoded.append(observations) or embed(observations)
    th.manual_seed(3)
    model._world_model_losses(batch)
    th.manual_seed(3)
    expected = random_shift(model.policy.preprocess(batch.observations), 4)
    th.testing.assert_close(encoded[0], expected)
    assert not th.equal(encoded[0], model.policy.preprocess(batch.observations))
    del model.world_model.embed
    obs = model.get_env().reset()
    first = model.predict(obs, deterministic=True)
    again = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(first[0], again[0])  # acting is deterministic: no random shift there


@pytest.mark.parametrize("image_shift, match", [(-1, "image_shift must be an integer >= 0"), (1.5, "integer")])
def test_bad_image_shift_raises(image_shift, match):
    with pytest.raises(ValueError, match=match):
        DBD("CnnPolicy", image_env(), image_shift=image_shift, **TINY_ALGO_KWARGS)


def test_image_shift_needs_images():
    with pytest.raises(ValueError, match="image_shift shifts images"):
        DBD("MlpPolicy", "Pendulum-v1", image_shift=4, **TINY_ALGO_KWARGS)
