"""``import sb3_dbd`` makes torch's idle OpenMP workers sleep (``OMP_WAIT_POLICY=PASSIVE``) unless the user chose."""

import os
import subprocess
import sys

import pytest

# Prints OMP_WAIT_POLICY as it was when torch was first imported (libgomp reads it when torch loads it).
ORDER = (
    "import builtins, os\n"
    "real_import = builtins.__import__\n"
    "def spy(name, *args, **kwargs):\n"
    "    if name.split('.')[0] == 'torch' and 'seen' not in globals():\n"
    "        globals()['seen'] = os.environ.get('OMP_WAIT_POLICY')\n"
    "    return real_import(name, *args, **kwargs)\n"
    "builtins.__import__ = spy\n"
    "import sb3_dbd\n"
    "print(seen)\n"
)


@pytest.mark.parametrize("preset, expected", [(None, "PASSIVE"), ("ACTIVE", "ACTIVE")])
def test_import_sets_a_passive_wait_policy_before_torch_loads(preset, expected):
    env = {key: value for key, value in os.environ.items() if key != "OMP_WAIT_POLICY"}
    if preset is not None:
        env["OMP_WAIT_POLICY"] = preset
    result = subprocess.run([sys.executable, "-c", ORDER], env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.split() == [expected]  # what the environment held when torch was first imported
