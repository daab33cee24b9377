"""Background videos from a folder laid out like Kinetics, decoded once and cached on disk.

Layout: ``ROOT/<category>/<clip>.(mp4|avi|webm|mkv)``, e.g. a Kinetics-400 download with one folder per class.
Category names match folders case-insensitively, with spaces, underscores and hyphens treated alike
(``"arranging flowers"`` finds ``arranging_flowers/``). The paper trains with
:data:`DEFAULT_TRAIN_CATEGORIES` and evaluates with the held-out :data:`DEFAULT_TEST_CATEGORIES`.

Decoding (OpenCV): clips are taken in a fixed shuffled order per category and read frame by frame until the
category's share of ``frame_budget`` is filled; each frame is centre-cropped to a square, resized once to
``size x size`` (``cv2.INTER_AREA``) and converted to grayscale (or kept RGB). The result is cached as
``<cache_dir>/<key>.npy`` (memory-mapped on load, so parallel environments share it) with a ``<key>.json`` manifest
that records the parameters and every candidate clip's size and modification time. A manifest that no longer
matches the folder (a clip added, removed or rewritten) makes the cache rebuild, with a warning.

Cache location: ``cache_dir=``, else ``$SB3_DBD_CACHE_DIR``, else ``$XDG_CACHE_HOME/sb3_dbd/videos``
(``~/.cache/sb3_dbd/videos``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import random
import warnings
from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np
from tqdm.auto import tqdm

try:
    import fcntl
except ImportError:  # pragma: no cover  (Windows: no lock, concurrent builds just do the work twice)
    fcntl = None

VIDEO_DIR_ENV = "SB3_DBD_VIDEO_DIR"
CACHE_DIR_ENV = "SB3_DBD_CACHE_DIR"
VIDEO_EXTENSIONS = (".mp4", ".avi", ".webm", ".mkv")
DEFAULT_TRAIN_CATEGORIES = ("arranging flowers", "blowing glass", "carving pumpkin")
DEFAULT_TEST_CATEGORIES = ("brush painting", "clay pottery making")
DEFAULT_FRAME_BUDGET = 25_000
_CACHE_FORMAT = 1
_LAYOUT = "ROOT/<category>/<clip>.mp4 (or .avi, .webm, .mkv)"


class VideoSource(ABC):
    """
    A fixed set of background videos, all frames ``size x size`` uint8.

    :param size: frame height and width in pixels
    :param grayscale: frames are ``(size, size)`` if ``True``, ``(size, size, 3)`` RGB otherwise
    """

    def __init__(self, size: int, grayscale: bool) -> None:
        self.size = size
        self.grayscale = grayscale

    @property
    @abstractmethod
    def names(self) -> tuple[str, ...]:
        """One name per video (e.g. ``"<category>/<clip>"``)."""

    @abstractmethod
    def video(self, index: int) -> np.ndarray:
        """
        :param index: video index in ``[0, len(self))``
        :return: frames, ``(T, size, size)`` if grayscale else ``(T, size, size, 3)``, uint8
        """

    def __len__(self) -> int:
        return len(self.names)

    def iter_frames(self) -> Iterator[np.ndarray]:
        """Every frame of every video, in order."""
        for index in range(len(self)):
            yield from self.video(index)


def default_cache_dir() -> Path:
    """``$SB3_DBD_CACHE_DIR``, else ``$XDG_CACHE_HOME/sb3_dbd/videos``, else ``~/.cache/sb3_dbd/videos``."""
    if os.environ.get(CACHE_DIR_ENV):
        return Path(os.environ[CACHE_DIR_ENV]).expanduser()
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "sb3_dbd" / "videos"


def _normalise(name: str) -> str:
    return name.lower().replace("_", " ").replace("-", " ").strip()


def list_categories(root: Path) -> dict[str, Path]:
    """
    Category folders of a video root.

    :param root: the folder ``ROOT`` of ``ROOT/<category>/<clip>.mp4``
    :return: normalised category name -> folder
    :raises FileNotFoundError: ``root`` does not exist
    :raises ValueError: ``root`` is not a readable folder, or has no category sub-folders
    """
    if not root.exists():
        raise FileNotFoundError(f"Video folder {root} does not exist; expected a Kinetics-style layout {_LAYOUT}")
    if not root.is_dir():
        raise ValueError(f"Video folder {root} is not a folder; expected a Kinetics-style layout {_LAYOUT}")
    try:
        folders = sorted(p for p in root.iterdir() if p.is_dir())
    except OSError as error:
        raise ValueError(
            f"Video folder {root} cannot be read ({error}); expected a readable folder laid out as {_LAYOUT}"
        ) from error
    if not folders:
        raise ValueError(f"Video folder {root} is empty: expected one sub-folder per category, laid out as {_LAYOUT}")
    return {_normalise(p.name): p for p in folders}


def list_clips(folder: Path) -> list[Path]:
    """
    Video clips of one category folder, sorted by name.

    :param folder: a category folder
    :raises ValueError: the folder cannot be read or holds no clip with a video extension
    """
    try:
        clips = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_EXTENSIONS)
    except OSError as error:
        raise ValueError(f"Category folder {folder} cannot be read ({error})") from error
    if not clips:
        raise ValueError(
            f"Category folder {folder} has no readable video clips: expected files ending in {', '.join(VIDEO_EXTENSIONS)}"
        )
    return clips


def read_clip(path: Path, size: int, grayscale: bool, max_frames: int) -> np.ndarray:
    """
    Decode up to ``max_frames`` frames of a clip, centre-cropped to a square and resized to ``size x size``.

    :param path: the video file
    :param size: output height and width
    :param grayscale: return ``(T, size, size)`` gray frames instead of ``(T, size, size, 3)`` RGB
    :param max_frames: stop after this many frames
    :raises ValueError: OpenCV cannot open the file or decode a single frame from it
    """
    capture = cv2.VideoCapture(str(path))
    frames = []
    try:
        if not capture.isOpened():
            raise ValueError(f"OpenCV cannot open the video clip {path}; expected a video file it can decode ({_LAYOUT})")
        while len(frames) < max_frames:
            ok, frame = capture.read()
            if not ok:
                break
            frames.append(_prepare_frame(frame, size, grayscale))
    finally:
        capture.release()
    if not frames:
        raise ValueError(
            f"OpenCV cannot decode any frame of the video clip {path}; the file is empty, truncated or in an unsupported codec"
        )
    return np.stack(frames)


def _prepare_frame(frame_bgr: np.ndarray, size: int, grayscale: bool) -> np.ndarray:
    height, width = frame_bgr.shape[:2]
    side = min(height, width)
    top, left = (height - side) // 2, (width - side) // 2
    square = frame_bgr[top : top + side, left : left + side]
    square = cv2.resize(square, (size, size), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(square, cv2.COLOR_BGR2GRAY if grayscale else cv2.COLOR_BGR2RGB)


def _fingerprint(path: Path) -> list[int]:
    stat = path.stat()
    return [stat.st_size, stat.st_mtime_ns]


@contextlib.contextmanager
def _build_lock(path: Path) -> Iterator[None]:
    """Serialise cache builds of parallel workers (POSIX); the first one builds, the others then load."""
    if fcntl is None:  # pragma: no cover
        yield
        return
    with open(path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


class FolderVideoSource(VideoSource):
    """
    Videos of some categories of a Kinetics-style folder, decoded once and cached.

    :param root: the folder ``ROOT`` of ``ROOT/<category>/<clip>.mp4``
    :param categories: category (sub-folder) names to use
    :param size: frame height and width
    :param grayscale: keep gray frames (the paper) or RGB
    :param frame_budget: total frames to load, split evenly between categories
    :param cache_dir: where to keep decoded frames; ``None`` uses :func:`default_cache_dir`
    :param progress_bar: show a progress bar while decoding (clips of the folder, frames of the budget)
    :param origin: where ``root`` came from, named in errors and warnings (e.g. ``"$SB3_DBD_VIDEO_DIR"``)
    :raises FileNotFoundError: ``root`` or a category folder does not exist
    :raises ValueError: empty or unreadable folders, a category without clips, or one none of whose clips OpenCV
        can decode; clips it cannot decode in other categories are skipped with one warning that lists them
    """

    def __init__(
        self,
        root: str | os.PathLike,
        categories: Sequence[str],
        *,
        size: int = 64,
        grayscale: bool = True,
        frame_budget: int = DEFAULT_FRAME_BUDGET,
        cache_dir: str | os.PathLike | None = None,
        progress_bar: bool = True,
        origin: str | None = None,
    ) -> None:
        super().__init__(size, grayscale)
        self._origin = f" (the video folder {root} comes from {origin})" if origin else ""
        if frame_budget < len(categories) or not categories:
            raise ValueError(
                f"Need at least one category and one frame per category, got {len(categories)} categories "
                f"and frame_budget={frame_budget}"
            )
        self.root = Path(root).expanduser().resolve()
        self.categories = tuple(categories)
        self.frame_budget = frame_budget
        self._progress_bar = progress_bar
        try:
            self._clips = self._find_clips()
        except (FileNotFoundError, ValueError) as error:
            raise type(error)(f"{error}{self._origin}") from error
        params = {"format": _CACHE_FORMAT, "root": str(self.root), "categories": list(self.categories), "size": size}
        params.update(grayscale=grayscale, frame_budget=frame_budget)
        key = hashlib.sha1(json.dumps(params, sort_keys=True).encode()).hexdigest()[:16]
        cache = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
        self.cache_path = cache / f"{key}.npy"
        self._params = params
        self.from_cache = False
        self._frames, self._offsets, self._names = self._load_or_build()

    @property
    def names(self) -> tuple[str, ...]:
        return self._names

    def video(self, index: int) -> np.ndarray:
        return self._frames[self._offsets[index] : self._offsets[index + 1]]

    @property
    def n_frames(self) -> int:
        """Total number of frames loaded."""
        return int(self._offsets[-1])

    def _find_clips(self) -> dict[str, list[Path]]:
        available = list_categories(self.root)
        clips = {}
        for category in self.categories:
            folder = available.get(_normalise(category))
            if folder is None:
                names = ", ".join(p.name for p in available.values())
                raise FileNotFoundError(
                    f"Category {category!r} not found in video folder {self.root} (looked for a sub-folder named like "
                    f"{category!r} or {category.replace(' ', '_')!r}); available: {names}"
                )
            clips[category] = list_clips(folder)
        return clips

    def _sources(self) -> dict[str, list[int]]:
        return {str(p.relative_to(self.root)): _fingerprint(p) for paths in self._clips.values() for p in paths}

    @property
    def _manifest_path(self) -> Path:
        return self.cache_path.with_suffix(".json")

    def _load_or_build(self) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
        self.cache_path.parent.mkdir(parents=True, exist_ok=True)
        loaded = self._try_load(warn=False)
        if loaded is not None:
            return loaded
        with _build_lock(self.cache_path.with_suffix(".lock")):
            loaded = self._try_load(warn=True)  # another process may have built it meanwhile
            if loaded is not None:
                return loaded
            return self._build()

    def _try_load(self, warn: bool) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]] | None:
        try:
            manifest = json.loads(self._manifest_path.read_text())
        except (OSError, ValueError):
            return None  # no cache yet
        reason = self._stale_reason(manifest)
        if reason is None:
            try:
                frames = np.load(self.cache_path, mmap_mode="r")
                offsets = np.asarray(manifest["offsets"], dtype=np.int64)
                if frames.shape[0] == offsets[-1] and frames.shape[1:3] == (self.size, self.size):
                    self.from_cache = True
                    return frames, offsets, tuple(manifest["names"])
                reason = "frame file does not match its manifest"
            except (OSError, ValueError, KeyError) as error:
                reason = f"frame file unreadable ({error})"
        if warn:
            warnings.warn(f"Video cache {self.cache_path} is out of date ({reason}); rebuilding it", stacklevel=2)
        return None

    def _stale_reason(self, manifest: dict) -> str | None:
        if manifest.get("params") != self._params:
            return "different parameters"
        cached, current = manifest.get("sources", {}), self._sources()
        changed = sorted(set(cached) ^ set(current)) or sorted(k for k in current if cached[k] != current[k])
        return f"source clips changed: {', '.join(changed[:3])}" if changed else None

    def _build(self) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
        sources = self._sources()
        videos: list[np.ndarray] = []
        names: list[str] = []
        skipped: list[str] = []
        kept: dict[str, int] = {}
        quotas = np.diff(np.linspace(0, self.frame_budget, len(self.categories) + 1).astype(int))
        total = sum(len(clips) for clips in self._clips.values())
        bar = tqdm(total=total, desc=f"Decoding {self.root}", unit="clip", disable=not self._progress_bar)
        with bar:
            for category, quota in zip(self.categories, quotas, strict=True):
                kept[category] = 0
                order = self._clip_order(category)
                for position, clip in enumerate(order):
                    if quota <= 0:
                        bar.update(len(order) - position)  # the category's share is filled: the rest is not needed
                        break
                    name = f"{clip.parent.name}/{clip.name}"
                    try:
                        frames = read_clip(clip, self.size, self.grayscale, int(quota))
                    except ValueError:
                        skipped.append(name)
                    else:
                        videos.append(frames)
                        names.append(name)
                        kept[category] += 1
                        quota -= len(frames)
                    bar.update(1)
                    n_frames = sum(len(video) for video in videos)
                    bar.set_postfix_str(
                        f"{len(videos)} clips decoded, {len(skipped)} skipped, {n_frames:,}/{self.frame_budget:,} frames"
                    )
                if kept[category] == 0:
                    tried = [f"{clip.parent.name}/{clip.name}" for clip in order]
                    raise ValueError(
                        f"OpenCV cannot decode any clip of category {category!r} in {self.root}: {', '.join(tried)} "
                        f"(empty, truncated or in an unsupported codec); add clips it can play{self._origin}"
                    )
        if skipped:
            counts = ", ".join(f"{category!r}: {count}" for category, count in kept.items())
            warnings.warn(
                f"Skipped {len(skipped)} video clips of {self.root} that OpenCV cannot decode (empty, truncated or in "
                f"an unsupported codec): {', '.join(skipped)}. Clips kept per category: {counts}{self._origin}",
                stacklevel=4,
            )
        frames = np.concatenate(videos)
        offsets = np.concatenate([[0], np.cumsum([len(v) for v in videos])]).astype(np.int64)
        manifest = {"params": self._params, "sources": sources, "names": names, "offsets": offsets.tolist()}
        self._write(frames, {**manifest, "skipped": skipped})
        return frames, offsets, tuple(names)

    def _clip_order(self, category: str) -> list[Path]:
        clips = list(self._clips[category])
        random.Random(f"{category}-clips").shuffle(clips)  # fixed order, mixing the clips of a category
        return clips

    def _write(self, frames: np.ndarray, manifest: dict) -> None:
        """Write frames then manifest, each atomically; a reader only trusts frames with a matching manifest."""
        temporary = self.cache_path.with_name(f"{self.cache_path.stem}.{os.getpid()}.tmp.npy")
        np.save(temporary, frames)
        os.replace(temporary, self.cache_path)
        temporary_manifest = self._manifest_path.with_name(f"{self.cache_path.stem}.{os.getpid()}.tmp.json")
        temporary_manifest.write_text(json.dumps(manifest))
        os.replace(temporary_manifest, self._manifest_path)
