"""The keys of an rl-zoo YAML block that rl_zoo3 consumes itself; the others go to the algorithm's constructor.

Kept apart from :mod:`sb3_dbd.zoo` so that code reading a YAML block without rl_zoo3 (``scripts/benchmark_learning.py
--zoo-config``) splits it the same way.
"""

__all__ = ["ZOO_KEYS"]

ZOO_KEYS = (
    "n_timesteps",
    "policy",
    "n_envs",
    "normalize",
    "frame_stack",
    "env_wrapper",
    "vec_env_wrapper",
    "callback",
    "env_kwargs",
    "monitor_kwargs",
)
