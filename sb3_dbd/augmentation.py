"""Image augmentation of the sequences the world model trains on."""

import torch as th
from torch.nn import functional as F

__all__ = ["random_shift"]


def random_shift(sequences: th.Tensor, pad: int) -> th.Tensor:
    """
    Random-shift augmentation (DrQ, Kostrikov et al. 2021, "Image Augmentation Is All You Need"), one shift per
    sequence: each window is padded by ``pad`` pixels (edge pixels repeated) and cropped back to its size at an
    offset drawn uniformly from ``{0, …, 2·pad}²``. All frames of a window move together, so the motion between
    frames is kept.

    :param sequences: Image sequences, shape ``(B, T, C, H, W)``.
    :param pad: Largest shift in pixels (0 returns ``sequences`` unchanged).
    :return: The shifted sequences, same shape and dtype.
    :raises ValueError: If ``sequences`` is not 5-D or ``pad`` is negative.
    """
    if sequences.ndim != 5:
        raise ValueError(f"random_shift needs image sequences of shape (B, T, C, H, W), got {tuple(sequences.shape)}")
    if pad < 0:
        raise ValueError(f"pad must be >= 0, got {pad}")
    if pad == 0:
        return sequences
    batch_size, length, channels, height, width = sequences.shape
    padded = F.pad(sequences.flatten(1, 2), (pad, pad, pad, pad), mode="replicate")  # [B, T*C, H+2p, W+2p]
    offsets = th.randint(0, 2 * pad + 1, (batch_size, 2), device=sequences.device).tolist()
    crops = [padded[b, :, top : top + height, left : left + width] for b, (top, left) in enumerate(offsets)]
    return th.stack(crops).view(batch_size, length, channels, height, width)
