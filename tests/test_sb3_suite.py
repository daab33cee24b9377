"""
SB3's own tests, run unchanged on DBD and Dreamer: the test files come from the sdist of the installed
stable-baselines3 (its wheel has no tests), downloaded once with pip into a cache folder.
"""

import importlib.metadata
import importlib.util
import os
import pathlib
import shutil
import subprocess
import sys
import tarfile
import tempfile
import warnings
from types import ModuleType

import pytest

from conftest import TINY_ALGO_KWARGS, TINY_POLICY_KWARGS
from sb3_dbd import DBD, Dreamer

SB3_VERSION = importlib.metadata.version("stable-baselines3")
#: Where the sdist is kept between runs (``$XDG_CACHE_HOME/sb3-dbd``, else ``~/.cache/sb3-dbd``).
CACHE = pathlib.Path(os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache") / "sb3-dbd"


def sb3_sdist() -> pathlib.Path:
    """The stable-baselines3 sdist of the installed version, downloaded from PyPI on first use (else a skip)."""
    sdist = CACHE / f"stable_baselines3-{SB3_VERSION}.tar.gz"
    if sdist.exists():
        return sdist
    with tempfile.TemporaryDirectory() as folder:
        command = [sys.executable, "-m", "pip", "download", "--no-deps", "--no-binary", ":all:", "--dest", folder]
        try:
            result = subprocess.run(
                [*command, f"stable-baselines3=={SB3_VERSION}"], capture_output=True, text=True, timeout=300
            )
        except subprocess.TimeoutExpired:
            pytest.skip(f"pip download of the stable-baselines3=={SB3_VERSION} sdist (SB3's tests) took over 300 s")
        downloaded = sorted(pathlib.Path(folder).glob("*.tar.gz"))
        if result.returncode != 0 or not downloaded:
            reason = (result.stderr.strip().splitlines() or ["no sdist was saved"])[-1]
            pytest.skip(f"could not download the stable-baselines3=={SB3_VERSION} sdist, which holds SB3's tests: {reason}")
        CACHE.mkdir(parents=True, exist_ok=True)
        partial = sdist.with_name(f".{sdist.name}.{os.getpid()}.tmp")
        shutil.copyfile(downloaded[0], partial)
        os.replace(partial, sdist)  # whole or absent, also when several runs download at once
    return sdist


def sb3_test_module(name: str, folder: pathlib.Path) -> ModuleType:
    """Import SB3's ``tests/<name>.py``, as shipped in its sdist, from a copy in ``folder``."""
    with tarfile.open(sb3_sdist()) as archive:
        source = archive.extractfile(f"stable_baselines3-{SB3_VERSION}/tests/{name}.py")
        assert source is not None, f"the sdist has no tests/{name}.py"
        path = folder / f"{name}.py"
        path.write_bytes(source.read())
    spec = importlib.util.spec_from_file_location(f"sb3_tests_{name}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", pytest.PytestUnknownMarkWarning)  # SB3's own marks (e.g. "expensive")
        spec.loader.exec_module(module)
    return module


def tiny(algo: type[DBD]) -> type[DBD]:
    """
    ``algo`` whose defaults are the tiny networks and schedule of conftest.py, so that SB3's tests take seconds; the
    arguments the tests pass (``buffer_size``, ``learning_starts``, ``policy_kwargs``) are used as given.
    """

    class Tiny(algo):  # type: ignore[misc, valid-type]
        def __init__(self, policy, env, policy_kwargs=None, **kwargs):
            policy_kwargs = {**TINY_POLICY_KWARGS, **(policy_kwargs or {})}
            super().__init__(policy, env, **{**TINY_ALGO_KWARGS, **kwargs, "policy_kwargs": policy_kwargs})

    Tiny.__name__ = Tiny.__qualname__ = algo.__name__
    return Tiny


@pytest.fixture(scope="module")
def sb3_save_load(tmp_path_factory) -> ModuleType:
    return sb3_test_module("test_save_load", tmp_path_factory.mktemp("sb3_tests"))


@pytest.mark.parametrize("algo", [DBD, Dreamer])
def test_sb3_save_load_replay_buffer(tmp_path, sb3_save_load, algo):
    # SB3 parametrises it with SAC, TD3 and DQN: the same test function, given DBD or Dreamer.
    sb3_save_load.test_save_load_replay_buffer(tmp_path, tiny(algo))
