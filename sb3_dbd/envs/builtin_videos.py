"""Built-in background videos that need no download: animated photographs and procedural moving textures.

This source **stands in for Kinetics** so that the distracted environments work offline out of the box. The
photographs are the sample images bundled inside the scikit-image wheel (``skimage.data``); each video moves a
virtual camera over one of them (pan, zoom, rotation, mirror) with a slow brightness and contrast drift. The
procedural videos are moving textures generated with NumPy and OpenCV. Train and test use disjoint photographs and
disjoint texture families:

========  ===========================================================  ========================
split     photographs                                                   textures
========  ===========================================================  ========================
train     astronaut, chelsea, coffee, rocket, hubble_deep_field,        drifting gratings,
          brick, grass                                                  ripples
test      camera, coins, moon, retina, immunohistochemistry,            moving blobs,
          stereo_motorcycle, gravel                                     flowing noise
========  ===========================================================  ========================

Video ``i`` of a split cycles through these items and draws its motion from a generator seeded by
``(split, i)``, so every process sees the same videos. Frames are generated on demand (a few milliseconds per
video) and only the most recently used videos are kept in memory.

To train and evaluate on real Kinetics clips instead, put them in ``ROOT/<category>/<clip>.mp4`` and pass
``video_dir=ROOT`` to :func:`sb3_dbd.envs.make_dmc_env` or set ``SB3_DBD_VIDEO_DIR=ROOT``
(see :mod:`sb3_dbd.envs.video_sources` and ``docs/envs.md``).
"""

from __future__ import annotations

import functools
import math
from collections import OrderedDict
from collections.abc import Callable

import cv2
import numpy as np
import skimage.data

from sb3_dbd.envs.video_sources import DEFAULT_FRAME_BUDGET, VideoSource

PHOTOS = {
    "train": ("astronaut", "chelsea", "coffee", "rocket", "hubble_deep_field", "brick", "grass"),
    "test": ("camera", "coins", "moon", "retina", "immunohistochemistry", "stereo_motorcycle", "gravel"),
}
TEXTURES = {"train": ("gratings", "ripples"), "test": ("blobs", "flowing_noise")}
_COLORMAPS = {
    "train": (cv2.COLORMAP_OCEAN, cv2.COLORMAP_SUMMER, cv2.COLORMAP_AUTUMN),
    "test": (cv2.COLORMAP_BONE, cv2.COLORMAP_PINK, cv2.COLORMAP_WINTER),
}
_SPLIT_SEEDS = {"train": 0, "test": 1}
FRAMES_PER_VIDEO = 500  # one episode at action repeat 2


@functools.lru_cache(maxsize=32)
def load_photo(name: str, short_side: int, grayscale: bool) -> np.ndarray:
    """
    One ``skimage.data`` image, resized so that its shorter side is ``short_side`` pixels.

    :param name: ``skimage.data`` function name
    :param short_side: target length of the shorter side
    :param grayscale: return ``(H, W)`` gray instead of ``(H, W, 3)`` RGB
    :return: uint8 image
    """
    image = getattr(skimage.data, name)()
    if isinstance(image, tuple):  # stereo_motorcycle: (left, right, disparity)
        image = image[0]
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = (255 * (image > 0)).astype(np.uint8) if image.dtype == bool else image.astype(np.uint8)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    image = image[..., :3]
    scale = short_side / min(image.shape[:2])
    image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC)
    image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if grayscale else np.ascontiguousarray(image)
    image.setflags(write=False)  # shared by every video made from this photo
    return image


def _triangle(x: np.ndarray, low: float, high: float) -> np.ndarray:
    """Bounce ``x`` back and forth inside ``[low, high]``."""
    if high <= low:
        return np.full_like(x, (low + high) / 2)
    period = 2 * (high - low)
    y = np.mod(x - low, period)
    return low + np.where(y > high - low, period - y, y)


def _photo_video(name: str, rng: np.random.Generator, n_frames: int, size: int, grayscale: bool) -> np.ndarray:
    photo = load_photo(name, 4 * size, grayscale)
    if rng.random() < 0.5:
        photo = np.ascontiguousarray(photo[:, ::-1])
    height, width = photo.shape[:2]
    t = np.arange(n_frames, dtype=np.float64)
    window = rng.uniform(0.35, 0.7) * min(height, width)
    zoom = 1 + rng.uniform(0.0, 0.25) * np.sin(2 * np.pi * t / rng.uniform(80, 300) + rng.uniform(0, 2 * np.pi))
    angle = np.deg2rad(rng.uniform(-15, 15) + rng.uniform(-0.3, 0.3) * t)
    heading, speed = rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 1.2) * window / size
    margin = 0.5 * 1.25 * window * math.sqrt(2)  # the rotated, zoomed-out window stays (nearly) inside the photo
    centre_x = _triangle(rng.uniform(0, width) + speed * math.cos(heading) * t, margin, width - margin)
    centre_y = _triangle(rng.uniform(0, height) + speed * math.sin(heading) * t, margin, height - margin)
    gain = 1 + rng.uniform(0.0, 0.25) * np.sin(2 * np.pi * t / rng.uniform(100, 400) + rng.uniform(0, 2 * np.pi))
    offset = rng.uniform(-20, 20) * np.sin(2 * np.pi * t / rng.uniform(150, 500))
    frames = np.empty((n_frames, size, size) + (() if grayscale else (3,)), dtype=np.uint8)
    half = (size - 1) / 2
    for i in range(n_frames):
        scale = window * zoom[i] / size
        cos, sin = scale * math.cos(angle[i]), scale * math.sin(angle[i])
        matrix = np.array(
            [[cos, -sin, centre_x[i] - cos * half + sin * half], [sin, cos, centre_y[i] - sin * half - cos * half]]
        )
        warped = cv2.warpAffine(
            photo, matrix, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT_101
        )
        frames[i] = cv2.convertScaleAbs(warped, alpha=gain[i], beta=offset[i])
    return frames


def _axis(size: int) -> np.ndarray:
    return np.linspace(0.0, 1.0, size, dtype=np.float32)


def _gratings(rng: np.random.Generator, n_frames: int, size: int) -> np.ndarray:
    """Sum of 2-3 drifting sinusoidal gratings: ``sum_i cos(f_i (p_i - s_i t))``, with ``p_i`` a rotated coordinate."""
    x, y = np.meshgrid(_axis(size), _axis(size))
    n_waves = int(rng.integers(2, 4))
    angles = rng.uniform(0, np.pi, n_waves)
    frequencies = rng.uniform(2, 7, n_waves) * 2 * np.pi
    speeds = rng.uniform(0.03, 0.15, n_waves) * rng.choice([-1, 1], n_waves)
    phases = (frequencies[:, None] * (np.cos(angles)[:, None] * x.ravel() + np.sin(angles)[:, None] * y.ravel())).astype(
        np.float32
    )
    shifts = (np.arange(n_frames)[:, None] * (frequencies * speeds)[None]).astype(np.float32)  # [T, n_waves]
    # cos(a - b) = cos a cos b + sin a sin b: a few fixed maps mixed by per-frame weights.
    frames = np.cos(shifts) @ np.cos(phases) + np.sin(shifts) @ np.sin(phases)  # [T, H * W]
    return frames.reshape(n_frames, size, size)


def _moving_points(rng: np.random.Generator, n_frames: int, n_points: int, max_speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Points bouncing inside the unit square: x and y coordinates, each ``[T, n_points]``."""
    start, velocity = rng.uniform(0, 1, (2, n_points)), rng.uniform(-max_speed, max_speed, (2, n_points))
    path = _triangle(start[:, None, :] + velocity[:, None, :] * np.arange(n_frames)[None, :, None], 0.0, 1.0)
    return path[0].astype(np.float32), path[1].astype(np.float32)


def _ripples(rng: np.random.Generator, n_frames: int, size: int) -> np.ndarray:
    """Circular waves spreading from 2-3 slowly moving sources."""
    axis = _axis(size)
    n_sources = int(rng.integers(2, 4))
    centre_x, centre_y = _moving_points(rng, n_frames, n_sources, 0.004)
    wave_number, omega = rng.uniform(15, 40, n_sources), rng.uniform(0.1, 0.3, n_sources)
    time = np.arange(n_frames, dtype=np.float32)[:, None, None]
    frames = np.zeros((n_frames, size, size), dtype=np.float32)
    for i in range(n_sources):
        dx2 = (axis[None, None, :] - centre_x[:, i, None, None]) ** 2  # [T, 1, W]
        dy2 = (axis[None, :, None] - centre_y[:, i, None, None]) ** 2  # [T, H, 1]
        frames += np.cos(np.float32(wave_number[i]) * np.sqrt(dx2 + dy2) - np.float32(omega[i]) * time)
    return frames


def _blobs(rng: np.random.Generator, n_frames: int, size: int) -> np.ndarray:
    """4-8 Gaussian blobs drifting and bouncing, with pulsing brightness."""
    axis = _axis(size)
    n_blobs = int(rng.integers(4, 9))
    centre_x, centre_y = _moving_points(rng, n_frames, n_blobs, 0.01)
    radius, phase = rng.uniform(0.05, 0.2, n_blobs).astype(np.float32), rng.uniform(0, 2 * np.pi, n_blobs)
    brightness = (0.6 + 0.4 * np.sin(0.05 * np.arange(n_frames)[:, None] + phase)).astype(np.float32)  # [T, n_blobs]
    # A Gaussian blob is separable: the outer product of a column and a row profile.
    rows = np.exp(-((axis[None, None, :] - centre_y[..., None]) ** 2) / (2 * radius[:, None] ** 2))  # [T, n_blobs, H]
    columns = np.exp(-((axis[None, None, :] - centre_x[..., None]) ** 2) / (2 * radius[:, None] ** 2))  # [T, n_blobs, W]
    return np.matmul((rows * brightness[..., None]).transpose(0, 2, 1), columns)


def _flowing_noise(rng: np.random.Generator, n_frames: int, size: int) -> np.ndarray:
    """Two scrolling smooth random fields, slowly cross-faded."""
    fields = [
        cv2.GaussianBlur(rng.standard_normal((3 * size, 3 * size)).astype(np.float32), (0, 0), size / 10) for _ in range(2)
    ]
    velocity = rng.uniform(-0.5, 0.5, (2, 2))
    time = np.arange(n_frames)
    mix = (0.5 + 0.5 * np.sin(2 * np.pi * time / rng.uniform(100, 300))).astype(np.float32)
    frames = np.empty((n_frames, size, size), dtype=np.float32)
    lefts = [_triangle(size + vx * time, 0, 2 * size).astype(int) for vx, _ in velocity]
    tops = [_triangle(size + vy * time, 0, 2 * size).astype(int) for _, vy in velocity]
    for t in range(n_frames):
        first = fields[0][tops[0][t] : tops[0][t] + size, lefts[0][t] : lefts[0][t] + size]
        second = fields[1][tops[1][t] : tops[1][t] + size, lefts[1][t] : lefts[1][t] + size]
        frames[t] = mix[t] * first + (1 - mix[t]) * second
    return frames


_TEXTURE_FUNCTIONS: dict[str, Callable[[np.random.Generator, int, int], np.ndarray]] = {
    "gratings": _gratings,
    "ripples": _ripples,
    "blobs": _blobs,
    "flowing_noise": _flowing_noise,
}


def _texture_video(name: str, rng: np.random.Generator, n_frames: int, size: int, grayscale: bool, split: str) -> np.ndarray:
    values = _TEXTURE_FUNCTIONS[name](rng, n_frames, size)
    low, high = float(values.min()), float(values.max())
    gray = ((values - low) * np.float32(255 / max(high - low, 1e-6)) + np.float32(0.5)).astype(np.uint8)
    if grayscale:
        return gray
    colormap = _COLORMAPS[split][int(rng.integers(len(_COLORMAPS[split])))]
    coloured = cv2.applyColorMap(gray.reshape(-1, size), colormap)  # one call for all frames, BGR
    return np.ascontiguousarray(coloured[..., ::-1]).reshape(*gray.shape, 3)


class BuiltinVideoSource(VideoSource):
    """
    Offline stand-in for Kinetics: animated ``skimage.data`` photographs and procedural textures.

    :param split: ``"train"`` or ``"test"``; the two splits share no photograph, texture family or frame
    :param size: frame height and width
    :param grayscale: gray frames (the paper) or RGB
    :param frame_budget: total frames of the split (``ceil(frame_budget / frames_per_video)`` videos)
    :param frames_per_video: length of each video
    :param max_cached_videos: how many generated videos to keep in memory
    """

    def __init__(
        self,
        split: str = "train",
        *,
        size: int = 64,
        grayscale: bool = True,
        frame_budget: int = DEFAULT_FRAME_BUDGET,
        frames_per_video: int = FRAMES_PER_VIDEO,
        max_cached_videos: int = 4,
    ) -> None:
        super().__init__(size, grayscale)
        if split not in PHOTOS:
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")
        if frame_budget < 1 or frames_per_video < 1:
            raise ValueError(f"frame_budget and frames_per_video must be positive, got {frame_budget} and {frames_per_video}")
        self.split = split
        self.items = PHOTOS[split] + TEXTURES[split]
        n_videos = math.ceil(frame_budget / frames_per_video)
        self._lengths = [frames_per_video] * (n_videos - 1) + [frame_budget - frames_per_video * (n_videos - 1)]
        self._names = tuple(f"{split}/{self.items[i % len(self.items)]}-{i:03d}" for i in range(n_videos))
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._max_cached = max(1, max_cached_videos)

    @property
    def names(self) -> tuple[str, ...]:
        return self._names

    def video(self, index: int) -> np.ndarray:
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        frames = self._generate(index)
        frames.setflags(write=False)
        self._cache[index] = frames
        if len(self._cache) > self._max_cached:
            self._cache.popitem(last=False)
        return frames

    def _generate(self, index: int) -> np.ndarray:
        item = self.items[index % len(self.items)]
        rng = np.random.default_rng([_SPLIT_SEEDS[self.split], index])
        if item in _TEXTURE_FUNCTIONS:
            return _texture_video(item, rng, self._lengths[index], self.size, self.grayscale, self.split)
        return _photo_video(item, rng, self._lengths[index], self.size, self.grayscale)
