import importlib.util
import os
import pathlib
import sys
from collections.abc import Iterator
from contextlib import contextmanager

os.environ.setdefault("MUJOCO_GL", "egl")
# One torch thread in the test process and in the processes it starts (set before torch is imported, which reads it):
# tests are small, and two threads on two shared cores ran many times slower (docs/benchmarks.md, "Training under
# load"). Set OMP_NUM_THREADS to run them with more.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest
import torch  # after the environment it reads

torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))

#: Tiny networks so every test runs in seconds on a CPU.
TINY_POLICY_KWARGS = dict(deter_size=16, stoch_size=4, rssm_hidden_size=16, hidden_size=16, cnn_depth=4)
#: Tiny training schedule matching TINY_POLICY_KWARGS.
TINY_ALGO_KWARGS = dict(
    batch_size=4,
    sequence_length=8,
    learning_starts=100,
    train_freq=50,
    gradient_steps=2,
    buffer_size=2000,
    imagination_horizon=5,
    policy_kwargs=TINY_POLICY_KWARGS,
)


SCRIPTS = pathlib.Path(__file__).resolve().parents[1] / "scripts"


@contextmanager
def script_module(name: str) -> Iterator:
    """
    ``scripts/<name>.py`` as a module, ``<name>_script`` in ``sys.modules`` while the block runs (dataclasses look
    their module up), executed with ``scripts/`` on the path so that its neighbours (``benchmark_timing`` etc.) import.
    """
    spec = importlib.util.spec_from_file_location(f"{name}_script", SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    sys.path.insert(0, str(SCRIPTS))
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(SCRIPTS))
    try:
        yield module
    finally:
        sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def learning():
    """``scripts/benchmark_learning.py`` as a module (its neighbours ``plot_learning`` etc. then in ``sys.modules``)."""
    with script_module("benchmark_learning") as module:
        yield module
