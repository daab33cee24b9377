"""Grids on a real Ray cluster (scripts/run_grid.py --ray): started on loopback for the test and stopped after it."""

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

ray = pytest.importorskip("ray", reason='the cluster tests need Ray: pip install -e ".[cluster]"')

REPO = Path(__file__).resolve().parents[1]
#: Ray's token authentication, with a token of this test run's own, for the cluster, the grid and its workers.
RAY_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(16)}
TINY = {
    "policy": "MlpPolicy",
    "n_timesteps": 400,
    "batch_size": 4,
    "sequence_length": 8,
    "learning_starts": 50,
    "train_freq": 50,
    "gradient_steps": 2,
    "buffer_size": 2000,
    "imagination_horizon": 5,
    "policy_kwargs": "dict(deter_size=8, stoch_size=4, rssm_hidden_size=8, hidden_size=8)",
}


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A one-node Ray cluster on 127.0.0.1 with 2 CPUs; yields its address; ``ray stop`` ends every Ray process."""
    ray_cli = shutil.which("ray", path=str(Path(sys.executable).parent)) or shutil.which("ray")
    temp = tmp_path_factory.mktemp("ray")
    port = free_port()
    env = {**os.environ, **RAY_ENV}
    start = [ray_cli, "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port), "--num-cpus", "2"]
    start += ["--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={temp}"]
    try:
        started = subprocess.run(start, capture_output=True, text=True, env=env, timeout=180)
        assert started.returncode == 0, started.stdout[-2000:] + started.stderr[-2000:]
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([ray_cli, "stop", "--force"], capture_output=True, env=env, timeout=120)


def worker_of(run_dir: Path, deadline: float) -> int:
    """The pid of the Ray worker running ``run_dir``'s training (the parent of the pid its ``grid.json`` names)."""
    while time.monotonic() < deadline:
        lock = run_dir / "grid.json"
        if lock.is_file():
            pid = json.loads(lock.read_text())["pid"]
            stat = Path(f"/proc/{pid}/stat").read_text()
            return int(stat.rsplit(")", 1)[1].split()[1])
        time.sleep(0.1)
    raise AssertionError(f"{run_dir} never started")


def test_a_grid_runs_on_a_ray_cluster_and_a_run_whose_worker_dies_is_retried(cluster, tmp_path):
    config = tmp_path / "tiny.yml"
    config.write_text(yaml.safe_dump({"Pendulum-v1": TINY}))
    root = tmp_path / "runs"
    command = [sys.executable, str(REPO / "scripts" / "run_grid.py"), "--algos", "dbd", "--envs", "Pendulum-v1"]
    command += ["--seeds", "0", "1", "--runs-root", str(root), "--conf-file", f"dbd={config}", "--ray", cluster]
    command += ["--", "--eval-freq", "-1", "--verbose", "0"]
    env = {**os.environ, **RAY_ENV, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    grid = subprocess.Popen(command, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    killed = root / "dbd__Pendulum-v1__seed1"
    deadline = time.monotonic() + 300
    worker = worker_of(killed, deadline)
    time.sleep(1.0)  # mid-run
    os.kill(worker, signal.SIGKILL)
    output, _ = grid.communicate(timeout=600)
    assert grid.returncode == 0, output[-3000:]
    assert output.count("[done]") == 2, output[-3000:]
    for seed in (0, 1):
        run_dir = root / f"dbd__Pendulum-v1__seed{seed}"
        assert json.loads((run_dir / "done.json").read_text())["returncode"] == 0
        assert list(run_dir.rglob("Pendulum-v1.zip")), run_dir
    assert json.loads((killed / "grid.json").read_text())["attempt"] == 2  # retried once, from scratch
    assert json.loads((root / "dbd__Pendulum-v1__seed0" / "grid.json").read_text())["attempt"] == 1
    again = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and again.stdout.count("[skip]") == 2 and "[start]" not in again.stdout
