"""Deep Bisimulation Dreaming (DBD) for Stable-Baselines3."""

import os

# Headless rendering by default; must be set before mujoco / dm_control are imported.
os.environ.setdefault("MUJOCO_GL", "egl")
# Idle OpenMP workers of torch sleep instead of spinning; read when torch is imported, so only when sb3_dbd is imported
# first (as the zoo commands do). Beside other CPU-bound processes spinning workers made training many times slower
# (docs/benchmarks.md, "Training under load"). Set OMP_WAIT_POLICY yourself (e.g. ACTIVE) to override it.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import sb3_dbd.envs  # noqa: F401  (registers the sb3_dbd/... gymnasium ids)
from sb3_dbd.buffers import SequenceReplayBuffer
from sb3_dbd.dbd import DBD
from sb3_dbd.dreamer import Dreamer
from sb3_dbd.policies import CnnPolicy, DBDPolicy, MlpPolicy

__version__ = "0.1.0"

__all__ = ["DBD", "CnnPolicy", "DBDPolicy", "Dreamer", "MlpPolicy", "SequenceReplayBuffer", "__version__"]
