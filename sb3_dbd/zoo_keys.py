"""The keys of an rl-zoo YAML block that rl_zoo3 consumes itself (the others go to the algorithm's constructor), and
the numbers that YAML 1.1 reads as text.

Kept apart from :mod:`sb3_dbd.zoo` so that code reading a YAML block without rl_zoo3 (``scripts/benchmark_learning.py
--zoo-config``) splits it the same way.
"""

import re
from typing import Any

__all__ = ["ZOO_KEYS", "yaml_numbers"]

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

#: A number with an exponent. YAML 1.1 (PyYAML, which rl_zoo3 reads with) takes one for a float only with a dot and a
#: signed exponent (``1.0e-3``): ``1e-3``, ``5e5`` and ``1.0e5`` are read as strings.
_EXPONENT_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")
#: Of those, the ones written as an integer: no dot, no negative exponent (``1e6``).
_EXPONENT_INTEGER = re.compile(r"[-+]?\d+[eE]\+?\d+")


def yaml_numbers(value: Any) -> Any:
    """
    ``value`` with every string that is a number in exponent notation turned into that number, in dicts and lists at
    any depth: the numbers YAML 1.1 reads as text (e.g. ``learning_rate: 1e-3``, on which rl_zoo3 fails with "not
    enough values to unpack"). One written without a dot or a negative exponent is an ``int`` (``buffer_size: 1e6``),
    the others are floats (``1e-3``, ``1.0e5``). Other values are returned as they are.
    """
    if isinstance(value, str) and _EXPONENT_NUMBER.fullmatch(value.strip()):
        return int(float(value)) if _EXPONENT_INTEGER.fullmatch(value.strip()) else float(value)
    if isinstance(value, dict):
        return {key: yaml_numbers(item) for key, item in value.items()}
    if isinstance(value, list):
        return [yaml_numbers(item) for item in value]
    return value
