import pytest
import torch as th
from stable_baselines3.common.envs import FakeImageEnv

from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD
from sb3_dbd.augmentation import random_shift


def test_a_shift_moves_every_frame_of_a_window_by_one_offset_with_edge_pixels_at_the_border():
    images = th.arange(2 * 3 * 1 * 4 * 4, dtype=th.float32).view(2, 3, 1, 4, 4)
    generator = th.Generator().manual_seed(0)
    offsets = th.randint(0, 3, (2, 2), generator=th.Generator().manual_seed(0)).tolist()
    shifted = random_shift(images, 1, generator)
    assert shifted.shape == images.shape and shifted.dtype == images.dtype
    for b, (dy, dx) in enumerate(offsets):
        # Padded by one (edge pixels repeated), then cropped at (dy, dx): output pixel (i, j) is input pixel
        # (clamp(i + dy − 1), clamp(j + dx − 1)), for every frame of the window.
        rows = (th.arange(4) + dy - 1).clamp(0, 3)
        columns = (th.arange(4) + dx - 1).clamp(0, 3)
        expected = images[b][:, :, rows][:, :, :, columns]
        th.testing.assert_close(shifted[b], expected)


def test_a_hand_computed_shift_of_one_frame():
    frame = th.tensor([[1.0, 2.0], [3.0, 4.0]]).view(1, 1, 1, 2, 2)
    # Padded by one with its edge pixels: [[1 1 2 2] [1 1 2 2] [3 3 4 4] [3 3 4 4]]; the nine 2 x 2 crops of it:
    crops = {
        (0, 0): [[1, 1], [1, 1]], (0, 1): [[1, 2], [1, 2]], (0, 2): [[2, 2], [2, 2]],
        (1, 0): [[1, 1], [3, 3]], (1, 1): [[1, 2], [3, 4]], (1, 2): [[2, 2], [4, 4]],
        (2, 0): [[3, 3], [3, 3]], (2, 1): [[3, 4], [3, 4]], (2, 2): [[4, 4], [4, 4]],
    }  # fmt: skip
    seen = set()
    for seed in range(60):
        ((dy, dx),) = th.randint(0, 3, (1, 2), generator=th.Generator().manual_seed(seed)).tolist()
        shifted = random_shift(frame, 1, th.Generator().manual_seed(seed))
        assert shifted.view(2, 2).tolist() == crops[(dy, dx)]
        seen.add((dy, dx))
    assert seen == set(crops)  # every offset in [-1, 1] x [-1, 1] is drawn


def test_pad_zero_is_the_identity_and_bad_arguments_are_refused():
    images = th.rand(2, 3, 3, 8, 8)
    assert random_shift(images, 0) is images
    with pytest.raises(ValueError, match=r"\(B, T, C, H, W\)"):
        random_shift(images[0], 2)
    with pytest.raises(ValueError, match="`pad` must be >= 0"):
        random_shift(images, -1)


def test_dbd_shifts_its_training_images_and_refuses_a_shift_it_cannot_apply():
    env = FakeImageEnv(screen_height=64, screen_width=64, n_channels=3, discrete=False)
    model = DBD("CnnPolicy", env, seed=0, image_shift=4, **TINY_ALGO_KWARGS)
    model.learn(120)
    batch = model.replay_buffer.sample(4)
    th.manual_seed(3)
    shifted, _ = model._world_model_losses(batch)
    model.image_shift = 0
    th.manual_seed(3)
    plain, _ = model._world_model_losses(batch)
    assert shifted["reward_loss"].item() != pytest.approx(plain["reward_loss"].item())
    with pytest.raises(ValueError, match=r"image_shift=2 shifts images, but the observations have shape \(3,\)"):
        DBD("MlpPolicy", "Pendulum-v1", image_shift=2, **TINY_ALGO_KWARGS)
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="image_shift must be an integer >= 0"):
            DBD("CnnPolicy", env, image_shift=bad, **TINY_ALGO_KWARGS)
    with pytest.raises(ValueError, match="less than half the image size"):
        DBD("CnnPolicy", env, image_shift=32, **TINY_ALGO_KWARGS)
