"""Crash-safe file writes: a save streams into a temporary file next to its target, then renames it into place."""

from __future__ import annotations

import contextlib
import io
import json
import os
import pathlib
import zipfile
from collections.abc import Iterator
from typing import BinaryIO

__all__ = ["atomic_write", "check_policy_module", "remove_stale_temporaries", "saved_policy_module", "temporary_path"]


def temporary_path(path: pathlib.Path, pid: int | None = None) -> pathlib.Path:
    """The temporary file ``.<name>.<pid>.tmp`` that process ``pid`` (default: this one) writes ``path`` through."""
    return path.with_name(f".{path.name}.{os.getpid() if pid is None else pid}.tmp")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # the process exists but belongs to another user
        return True
    return True


def remove_stale_temporaries(path: pathlib.Path) -> list[pathlib.Path]:
    """
    Remove the temporaries of ``path`` left by saves that were killed before their rename.

    Only those whose process is no longer alive are removed: one of a live process may be a save to the same path
    that is still being written (another run, or another thread of this one). A dead process's pid that the system
    gave to a new process keeps its file until that process ends: a file left behind, never one removed while in use.

    :param path: The target of the saves.
    :return: The files removed.
    """
    removed = []
    prefix, suffix = f".{path.name}.", ".tmp"
    for candidate in path.parent.iterdir():  # not glob: the name may hold glob characters
        name = candidate.name
        pid = name[len(prefix) : -len(suffix)] if name.startswith(prefix) and name.endswith(suffix) else ""
        if pid.isdigit() and not _pid_alive(int(pid)):
            with contextlib.suppress(FileNotFoundError):  # another process removed it first
                candidate.unlink()
                removed.append(candidate)
    return removed


@contextlib.contextmanager
def atomic_write(path: str | pathlib.Path) -> Iterator[BinaryIO]:
    """
    Open a temporary file next to ``path`` for writing; on success flush it to disk and rename it to ``path``.

    ``path`` never holds a half-written file: a crash or an exception in the ``with`` block leaves the previous file
    (if any) in place; an exception also removes the temporary, and a kill leaves it to the next save to the same
    path (:func:`remove_stale_temporaries`). The data streams to disk: nothing is assembled in memory first.

    :param path: The file to write; its folder is created if needed.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    tmp = temporary_path(path)
    try:
        with open(tmp, "wb") as file:
            yield file
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    _fsync_folder(path.parent)


def _fsync_folder(folder: pathlib.Path) -> None:
    """Make the rename durable (POSIX); a no-op where folders cannot be opened (Windows)."""
    try:
        descriptor = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(descriptor)
    except OSError:
        pass
    finally:
        os.close(descriptor)


def saved_policy_module(path: str | pathlib.Path | io.BufferedIOBase) -> str | None:
    """
    The module of the policy class recorded in an SB3 model zip (e.g. ``"stable_baselines3.sac.policies"``).

    :param path: The zip (a path, with or without ``.zip``, or an open binary file, rewound afterwards).
    :return: The module, or ``None`` if the file is not a readable SB3 zip (SB3's ``load`` then says why).
    """
    if isinstance(path, str | pathlib.Path) and not os.path.exists(path) and os.path.exists(f"{path}.zip"):
        path = f"{path}.zip"
    position = path.tell() if isinstance(path, io.IOBase) and path.seekable() else None
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
        module = data["policy_class"]["__module__"]
    except (OSError, zipfile.BadZipFile, KeyError, TypeError, ValueError, EOFError):
        return None
    finally:
        if position is not None:
            path.seek(position)  # type: ignore[union-attr]
    return module if isinstance(module, str) else None


def check_policy_module(path: str | pathlib.Path | io.BufferedIOBase, package: str, algo_name: str) -> None:
    """
    Raise if the model zip at ``path`` holds the model of an algorithm from another package than ``package``.

    :param path: The zip.
    :param package: Top-level package of the expected policy classes (``"sb3_dbd"``).
    :param algo_name: Name of the class loading it, for the message.
    :raises ValueError: Naming the algorithm the file holds (``SAC`` for ``stable_baselines3.sac.policies``).
    """
    module = saved_policy_module(path)
    if module is None or module.split(".")[0] == package:
        return
    parts = module.split(".")
    algo = parts[-2].upper() if len(parts) >= 3 and parts[-1] == "policies" else None
    holds = f"a {algo} model" if algo else "the model of another algorithm"
    use = f"{algo}.load" if algo else "the load() of the algorithm that saved it"
    raise ValueError(
        f"{path} holds {holds} (its policy class comes from {module}), not a {algo_name} model: load it with {use}"
    )
