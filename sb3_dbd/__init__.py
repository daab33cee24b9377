"""Deep Bisimulation Dreaming (DBD) for Stable-Baselines3."""

import os

# Headless rendering by default; must be set before mujoco / dm_control are imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import sb3_dbd.envs  # noqa: E402, F401  (registers the sb3_dbd/... gymnasium ids)

__version__ = "0.1.0"

__all__ = ["__version__"]
