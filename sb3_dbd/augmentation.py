"""Image augmentation of the world model's training windows: random shifts (DrQ, Kostrikov et al. 2020)."""

import torch as th
from torch.nn import functional as F

__all__ = ["random_shift"]


def random_shift(images: th.Tensor, pad: int, generator: th.Generator | None = None) -> th.Tensor:
    """
    Shift every window of images by one random whole-pixel offset in ``[−pad, pad]`` along each axis, filling the
    uncovered border with the edge pixels (replicate padding, then a crop of the original size), as DrQ shifts its
    images; the same offset for every frame of a window, so that the window's motion is kept (DreamerPro, TD-MPC).

    :param images: Windows of images, shape ``(B, T, C, H, W)``, floating point.
    :param pad: Largest shift in pixels (``>= 0``; 0 returns ``images`` unchanged).
    :param generator: Random generator of the offsets (default: torch's global one).
    :return: The shifted windows, same shape and dtype.
    """
    if images.ndim != 5:
        raise ValueError(f"`images` must be windows of images of shape (B, T, C, H, W), got shape {tuple(images.shape)}")
    if pad < 0:
        raise ValueError(f"`pad` must be >= 0, got {pad}")
    if pad == 0:
        return images
    batch, length, channels, height, width = images.shape
    padded = F.pad(images.flatten(1, 2), (pad, pad, pad, pad), mode="replicate")  # [B, T*C, H+2p, W+2p]
    offsets = th.randint(0, 2 * pad + 1, (batch, 2), generator=generator, device="cpu").tolist()
    crops = [padded[b, :, dy : dy + height, dx : dx + width] for b, (dy, dx) in enumerate(offsets)]
    return th.stack(crops).view(batch, length, channels, height, width)
