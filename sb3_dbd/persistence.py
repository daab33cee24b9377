"""Crash-safe file writes: a save streams into a temporary file next to its target, then renames it into place."""

from __future__ import annotations

import contextlib
import io
import json
import os
import pathlib
import pickle
import re
import zipfile
from collections.abc import Iterator, Sequence
from typing import Any, BinaryIO, ClassVar

from stable_baselines3.common.utils import get_device

from sb3_dbd.buffers import SequenceReplayBuffer
from sb3_dbd.removed_options import ADDED_OPTIONS

__all__ = [
    "CrashSafeSaving",
    "atomic_write",
    "check_device",
    "check_model_members",
    "check_policy_module",
    "remove_stale_temporaries",
    "remove_stale_temporaries_in",
    "saved_policy_module",
    "temporary_path",
]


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
    return remove_stale_temporaries_in(path.parent, name=path.name)


_TEMPORARY = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.tmp$")


def remove_stale_temporaries_in(folder: str | pathlib.Path, prefix: str = "", name: str | None = None) -> list[pathlib.Path]:
    """
    Remove the temporaries that killed saves left in ``folder``, whatever file they were writing: a step-numbered
    checkpoint is never saved to the same path again, so :func:`remove_stale_temporaries` alone would never see its
    temporary. As there, only files whose process is no longer alive are removed.

    :param folder: The folder (nothing happens if it does not exist).
    :param prefix: Only temporaries of files whose name starts with it (e.g. a checkpoint's ``name_prefix``).
    :param name: Only temporaries of the file of this name (:func:`remove_stale_temporaries`).
    :return: The files removed.
    """
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for candidate in sorted(folder.iterdir()):
        match = _TEMPORARY.match(candidate.name)
        if match is None or not match["name"].startswith(prefix) or not candidate.is_file():
            continue
        if name is not None and match["name"] != name:
            continue
        if _remove_if_dead(candidate, int(match["pid"])):
            removed.append(candidate)
    return removed


def _remove_if_dead(candidate: pathlib.Path, pid: int) -> bool:
    """Remove ``candidate`` if process ``pid`` is not alive; whether it was removed here."""
    if not 0 < pid < 2**31 or _pid_alive(pid):  # out of range: no process id, so not a temporary of a save
        return False
    try:
        candidate.unlink()
    except FileNotFoundError:  # another process removed it first
        return False
    return True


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


def _model_file(path: str | pathlib.Path | io.BufferedIOBase) -> str | pathlib.Path | io.BufferedIOBase:
    """``path``, or ``path`` + ``.zip`` where only that exists (as SB3's ``load`` finds it)."""
    if isinstance(path, str | pathlib.Path) and not os.path.exists(path) and os.path.exists(f"{path}.zip"):
        return f"{path}.zip"
    return path


def saved_policy_module(path: str | pathlib.Path | io.BufferedIOBase) -> str | None:
    """
    The module of the policy class recorded in an SB3 model zip (e.g. ``"stable_baselines3.sac.policies"``).

    :param path: The zip (a path, with or without ``.zip``, or an open binary file, rewound afterwards).
    :return: The module, or ``None`` if the file is not a readable SB3 zip (SB3's ``load`` then says why).
    """
    path = _model_file(path)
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


def check_model_members(
    path: str | pathlib.Path | io.BufferedIOBase, state_dicts: Sequence[str], algo_name: str
) -> dict[str, Any] | None:
    """
    Raise if the model zip at ``path`` lacks a member its algorithm saves, or its ``data`` member (the saved
    attributes, JSON) does not parse; a file that is not a zip is left to SB3's ``load``, whose error is caught.

    :param path: The zip (a path, with or without ``.zip``, or an open binary file, rewound afterwards).
    :param state_dicts: The state dicts the algorithm saves, one ``<name>.pth`` member each (``"actor.optimizer"``).
    :param algo_name: Name of the class loading it, for the message.
    :return: The saved attributes by name, as SB3 wrote them (None for a file that is not a zip).
    :raises ValueError: Naming the file and the missing or unreadable member.
    """
    path = _model_file(path)
    position = path.tell() if isinstance(path, io.IOBase) and path.seekable() else None
    try:
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
            data = archive.read("data") if "data" in names else None
    except (OSError, zipfile.BadZipFile, EOFError):
        return
    finally:
        if position is not None:
            path.seek(position)  # type: ignore[union-attr]
    cause = f"Could not load a {algo_name} model from {path}"
    missing = [f"{name}.pth" for name in state_dicts if f"{name}.pth" not in names]
    if data is None or missing:
        members = ", ".join(["data"] * (data is None) + missing)
        raise ValueError(f"{cause}: the zip lacks {members}, which {algo_name} saves: the file is incomplete")
    try:
        attributes = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{cause}: its data member (the saved attributes, JSON) is truncated or corrupt ({error})") from error
    return attributes if isinstance(attributes, dict) else {}


def _check_decoder_kept(path: Any, saved: dict[str, Any], kwargs: dict[str, Any]) -> None:
    """
    :raises ValueError: If ``load``'s ``reconstruction_coef`` adds a decoder the file does not hold, or drops one it
        holds, before SB3's load fails on the missing or unexpected weights.
    """
    if "reconstruction_coef" not in kwargs or not isinstance(saved.get("reconstruction_coef"), int | float):
        return
    had, wants = saved["reconstruction_coef"] > 0, kwargs["reconstruction_coef"] > 0
    if had == wants:
        return
    if wants:
        raise ValueError(
            f"{path} holds a model without an observation decoder (saved with reconstruction_coef=0), so it cannot be "
            f"loaded with reconstruction_coef={kwargs['reconstruction_coef']!r}. Load it as saved; to add a decoder, "
            "build a new model with reconstruction_coef > 0 and copy these weights into it: "
            "new.policy.load_state_dict(DBD.load(path).policy.state_dict(), strict=False)"
        )
    raise ValueError(
        f"{path} holds a model with an observation decoder (saved with reconstruction_coef="
        f"{saved['reconstruction_coef']!r}), and reconstruction_coef=0 would leave its weights unused: load it as saved "
        "and set model.reconstruction_coef = 0.0 to train without the reconstruction term"
    )


def check_device(device: object) -> None:
    """
    :raises ValueError: Naming ``device`` if torch cannot parse it (``"gpu"``), with the strings it takes.
    """
    try:
        get_device(device)  # type: ignore[arg-type]
    except (RuntimeError, TypeError, ValueError) as error:
        raise ValueError(
            f"device={device!r} is not a torch device: use 'auto', 'cpu', 'cuda', 'cuda:<index>' or 'mps' ({error})"
        ) from error


class CrashSafeSaving:
    """
    The saving and loading of :class:`~sb3_dbd.DBD`, on top of SB3's (the class comes before ``OffPolicyAlgorithm``
    in its bases): files are written atomically and streamed, and every file that cannot be loaded into the model
    raises a ``ValueError`` that says why.
    """

    #: The state dicts a saved model holds, one ``<name>.pth`` member of its zip each (``_get_torch_save_params``).
    saved_state_dicts: ClassVar[tuple[str, ...]] = ()

    def save(self, path: str | pathlib.Path | io.BufferedIOBase, exclude=None, include=None) -> None:
        """
        Save the model; a file path is written atomically (streamed to a temporary file, then renamed), and
        temporaries of earlier saves to it that were killed are removed (:mod:`sb3_dbd.persistence`).
        """
        if isinstance(path, io.BufferedIOBase):
            super().save(path, exclude=exclude, include=include)
            return
        path = pathlib.Path(path)
        with atomic_write(path if path.suffix else path.with_suffix(".zip")) as file:
            super().save(file, exclude=exclude, include=include)  # type: ignore[arg-type]

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Pickle the replay buffer, streamed to the file: only the entries stored so far are written and no copy of
        them is made in memory (:meth:`SequenceReplayBuffer.__getstate__`). A file path is written atomically, as by
        :meth:`save`.
        """
        assert self.replay_buffer is not None, "The replay buffer is not defined"
        if isinstance(path, io.BufferedIOBase):
            pickle.dump(self.replay_buffer, path, protocol=pickle.HIGHEST_PROTOCOL)
            return
        path = pathlib.Path(path)
        with atomic_write(path if path.suffix else path.with_suffix(".pkl")) as file:
            pickle.dump(self.replay_buffer, file, protocol=pickle.HIGHEST_PROTOCOL)

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """
        Load a replay buffer saved by :meth:`save_replay_buffer`. A corrupt file, or a buffer of other observation
        or action shapes or another number of envs than this model's, raises a ``ValueError`` and leaves the current
        buffer in place.
        """
        current = self.replay_buffer
        try:
            super().load_replay_buffer(path, truncate_last_traj)
        except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError) as error:
            raise ValueError(
                f"Could not load the replay buffer from {path}: the file is corrupt or truncated ({error})"
            ) from error
        loaded, self.replay_buffer = self.replay_buffer, current
        if not isinstance(loaded, SequenceReplayBuffer):
            raise ValueError(
                f"{path} holds a {type(loaded).__name__}, not a SequenceReplayBuffer saved by {type(self).__name__}"
            )
        loaded.check_compatible(self.observation_space, self.action_space, self.n_envs, self.sequence_length, where=path)
        loaded.sequence_length = self.sequence_length
        loaded.start_new_episodes()
        self.replay_buffer = loaded

    @classmethod
    def load(  # type: ignore[override]
        cls, path, env=None, device="auto", custom_objects=None, print_system_info=False, force_reset=True, **kwargs
    ):  # type: ignore[override]
        """
        SB3's ``load``; a device string torch does not know, a corrupt or truncated file, a zip without one of the
        members the model saves, or the file of another algorithm's model (e.g. ``SAC``) raises a ``ValueError``
        naming it. A model saved before an option of :data:`~sb3_dbd.removed_options.ADDED_OPTIONS` existed gets the
        value it was trained with.
        """
        check_device(device)
        check_policy_module(path, "sb3_dbd", cls.__name__)
        saved = check_model_members(path, cls.saved_state_dicts, cls.__name__)
        if saved is not None:
            kwargs = {**{name: value for name, value in ADDED_OPTIONS.items() if name not in saved}, **kwargs}
            _check_decoder_kept(path, saved, kwargs)
        try:
            return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        except (zipfile.BadZipFile, EOFError, KeyError, pickle.UnpicklingError, RuntimeError, AssertionError) as error:
            raise ValueError(
                f"Could not load a {cls.__name__} model from {path}: the file is corrupt or truncated ({error})"
            ) from error
