"""Background compositing: agent pixels over a video frame, and the per-episode video playback."""

from __future__ import annotations

import cv2
import numpy as np

from sb3_dbd.envs.video_sources import VideoSource


def composite(foreground: np.ndarray, mask: np.ndarray, background: np.ndarray) -> np.ndarray:
    """
    Keep the foreground where ``mask`` is set and show the background everywhere else.

    :param foreground: ``(H, W, 3)`` uint8 render
    :param mask: ``(H, W)`` bool, ``True`` on agent pixels
    :param background: ``(H, W)`` gray or ``(H, W, 3)`` RGB uint8 frame (gray is repeated on the 3 channels)
    :return: ``(H, W, 3)`` uint8 image
    """
    if background.shape[:2] != foreground.shape[:2]:
        raise ValueError(f"background frame {background.shape} and render {foreground.shape} differ in size")
    if background.ndim == 2:
        background = background[..., None]
    return np.where(mask[..., None], foreground, background)


class VideoBackground:
    """
    Plays a background video: a random video and start frame each episode, one frame per agent step, looping.

    :param source: the videos to draw from
    """

    def __init__(self, source: VideoSource) -> None:
        if len(source) == 0:
            raise ValueError("The video source has no videos")
        self.source = source
        self.video_index = 0
        self.position = 0
        self._frames: np.ndarray | None = None  # chosen by reset()

    @property
    def video_name(self) -> str:
        """Name of the current video."""
        return self.source.names[self.video_index]

    def reset(self, rng: np.random.Generator) -> None:
        """
        Pick a new video and start frame.

        :param rng: random generator (the environment's, so that seeding fixes the backgrounds)
        """
        self.video_index = int(rng.integers(len(self.source)))
        self._frames = self.source.video(self.video_index)
        self.position = int(rng.integers(len(self._frames)))

    def advance(self) -> None:
        """Move to the next frame, wrapping around at the end of the video."""
        if self._frames is None:
            raise RuntimeError("Call reset() before advancing the background")
        self.position = (self.position + 1) % len(self._frames)

    def frame(self, size: int | None = None) -> np.ndarray:
        """
        :param size: return the frame resized to ``size x size`` (for larger renders); ``None`` keeps the source size
        :return: current frame, ``(H, W)`` gray or ``(H, W, 3)`` RGB uint8
        """
        if self._frames is None:
            raise RuntimeError("Call reset() before reading background frames")
        frame = np.asarray(self._frames[self.position])
        if size is not None and size != frame.shape[0]:
            frame = cv2.resize(frame, (size, size), interpolation=cv2.INTER_LINEAR)
        return frame
