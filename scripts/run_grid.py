"""Run an experiment grid (algorithms × envs × seeds) through ``python -m sb3_dbd.zoo train``.

Usage::

    python scripts/run_grid.py --algos dbd dreamer --envs sb3_dbd/cartpole-swingup-video-train-v0 \\
        --seeds 0 1 2 --runs-root runs/swingup --jobs 2 [--config-suffix _cpu] [-- ZOO ARGS]
    python scripts/run_grid.py ... --runs-root /shared/runs --ray [ADDRESS]     # on a Ray cluster

Each run is one zoo training process with the hyperparameters of ``zoo_configs/<algo><suffix>.yml`` (or
``--conf-file algo=path``), its own seed, and ``-f RUNS_ROOT/<run_name>``, so that rl_zoo3 writes its usual layout::

    RUNS_ROOT/<algo>__<env>__seed<seed>/
      grid.json                           how and where the run was started (lock while running)
      train.log                           stdout and stderr of the training process
      done.json                           completion marker, written when training exited with status 0
      <algo>/<Env>_1/                     rl_zoo3's run folder, found by scripts/report.py:
        run.json progress.csv evaluations.npz heldout_evaluations.npz latents.npz <Env>.zip ...

- ``--jobs N`` runs N trainings in parallel (each with ``--num-threads`` = CPU cores / N unless given).
- ``--ray [ADDRESS]`` runs each training as a Ray task instead, on the cluster at ``ADDRESS`` (what ``ray start
  --head`` prints, or ``auto``) or, without one, on a local Ray started for the grid. Each task declares
  ``--cpus-per-run`` CPUs (default 1, the training's ``--num-threads`` unless given) and ``--gpus-per-run`` GPUs
  (default 0). ``RUNS_ROOT`` must be a path every node sees (a shared file system). A run whose worker dies is
  retried once, from scratch; a second death reports it failed, with its log. Ray comes with the ``cluster`` extra.
- Runs with ``done.json`` are skipped; an unfinished run left by a stopped process is deleted and restarted. A run
  whose ``grid.json`` names a live process (or another host) is skipped as running.
- Arguments after ``--`` go to every zoo command (``-n 20000 --eval-freq 5000 --eval-episodes 5``, ...).

Exit status: 0 if every selected run is (now) complete, 1 if a run failed.
"""

from __future__ import annotations

import argparse
import ctypes
import itertools
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
DONE = "done.json"
LOCK = "grid.json"
LOG = "train.log"


@dataclass
class Run:
    """One cell of the grid."""

    algo: str
    env_id: str
    seed: int
    conf_file: Path
    directory: Path
    command: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.directory.name


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    argv = list(sys.argv[1:] if argv is None else argv)
    zoo_args: list[str] = []
    if "--" in argv:
        split = argv.index("--")
        argv, zoo_args = argv[:split], argv[split + 1 :]
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__
    )
    parser.add_argument("--algos", nargs="+", required=True, help="zoo algorithms, e.g. dbd dreamer hybrid")
    parser.add_argument("--envs", nargs="+", required=True, help="env ids")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="seeds (default 0 1 2)")
    parser.add_argument("--runs-root", type=Path, required=True, help="folder of the runs")
    parser.add_argument("--jobs", type=int, default=1, help="parallel training processes (default 1)")
    parser.add_argument(
        "--ray",
        nargs="?",
        const=LOCAL_RAY,
        default=None,
        metavar="ADDRESS",
        help="run each training as a Ray task on the cluster at ADDRESS (default: a local Ray started for the grid)",
    )
    parser.add_argument("--cpus-per-run", type=float, default=1.0, help="CPUs a Ray task declares (default 1)")
    parser.add_argument("--gpus-per-run", type=float, default=0.0, help="GPUs a Ray task declares (default 0)")
    parser.add_argument("--config-dir", type=Path, default=REPO_ROOT / "zoo_configs", help="folder of <algo>.yml")
    parser.add_argument("--config-suffix", default="", help="e.g. _cpu for zoo_configs/<algo>_cpu.yml")
    parser.add_argument(
        "--conf-file", action="append", default=[], metavar="ALGO=PATH", help="config of one algorithm (repeatable)"
    )
    parser.add_argument("--scale", default=None, help="free-text description stored in run.json (report titles)")
    parser.add_argument("--python", default=sys.executable, help="Python interpreter of the training processes")
    parser.add_argument("--dry-run", action="store_true", help="print the commands of the pending runs and exit")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error("--jobs must be >= 1")
    if args.cpus_per_run <= 0 or args.gpus_per_run < 0:
        parser.error("--cpus-per-run must be > 0 and --gpus-per-run >= 0")
    args.zoo_args = zoo_args
    try:
        args.conf_files = dict(item.split("=", 1) for item in args.conf_file)
    except ValueError:
        parser.error("--conf-file takes ALGO=PATH")
    return args


def build_grid(args: argparse.Namespace) -> list[Run]:
    """Every run of the grid, in a fixed order."""
    runs = []
    root = args.runs_root.resolve()  # absolute: Ray workers run elsewhere
    for algo, env_id, seed in itertools.product(args.algos, args.envs, args.seeds):
        conf = Path(args.conf_files.get(algo, args.config_dir / f"{algo}{args.config_suffix}.yml")).resolve()
        directory = root / f"{algo}__{env_id.replace('/', '-')}__seed{seed}"
        runs.append(Run(algo, env_id, seed, conf, directory))
    threads = [a for a in args.zoo_args if a == "--num-threads" or a.startswith("--num-threads=")]
    per_run = max(1, int(args.cpus_per_run)) if args.ray else max(1, (os.cpu_count() or 1) // args.jobs)
    for run in runs:
        run.command = [args.python, "-m", "sb3_dbd.zoo", "train", "--algo", run.algo, "--env", run.env_id]
        run.command += ["--conf-file", str(run.conf_file), "--seed", str(run.seed), "-f", str(run.directory)]
        if not threads:
            run.command += ["--num-threads", str(per_run)]
        run.command += args.zoo_args
    return runs


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def run_state(run: Run) -> str:
    """``"done"``, ``"running"`` (live lock), ``"stale"`` (unfinished, no live process), ``"new"`` or ``"foreign"``."""
    if (run.directory / DONE).is_file():
        return "done"
    lock = run.directory / LOCK
    if lock.is_file():
        try:
            owner = json.loads(lock.read_text())
        except (OSError, json.JSONDecodeError):
            return "stale"
        if owner.get("host") != socket.gethostname():
            return "running"  # cannot check a process on another machine
        return "running" if _process_alive(int(owner.get("pid", -1))) else "stale"
    if run.directory.exists() and any(run.directory.iterdir()):
        return "foreign"  # not created by this script: leave it alone
    return "new"


def _attempts(run: Run) -> int:
    """How many times the run was started before (from the ``grid.json`` an unfinished run left)."""
    try:
        return int(json.loads((run.directory / LOCK).read_text()).get("attempt", 1))
    except (OSError, ValueError, AttributeError):
        return 0


def _die_with_parent() -> None:
    """In the training process: be killed when the process that started it dies (a Ray worker that crashed)."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def start(run: Run, scale: str | None, die_with_parent: bool = False) -> tuple[subprocess.Popen, float]:
    attempt = _attempts(run) + 1
    if run.directory.exists():
        shutil.rmtree(run.directory)  # an unfinished run: start again from scratch
    run.directory.mkdir(parents=True)
    info = {"grid_run": run.name}
    if scale is not None:
        info["scale"] = scale
    python_path = os.pathsep.join(filter(None, [str(REPO_ROOT), os.environ.get("PYTHONPATH")]))
    env = {**os.environ, "SB3_DBD_RUN_INFO": json.dumps(info), "PYTHONPATH": python_path}
    log = open(run.directory / LOG, "w")
    preexec = _die_with_parent if die_with_parent and sys.platform == "linux" else None
    process = subprocess.Popen(run.command, stdout=log, stderr=subprocess.STDOUT, env=env, preexec_fn=preexec)
    log.close()
    lock = {"host": socket.gethostname(), "pid": process.pid, "started": time.time(), "command": run.command}
    lock["attempt"] = attempt
    (run.directory / LOCK).write_text(json.dumps(lock, indent=2) + "\n")
    return process, time.time()


def finish(run: Run, returncode: int, started: float) -> bool:
    seconds = round(time.time() - started, 1)
    if returncode == 0:
        marker = {"returncode": 0, "seconds": seconds, "finished": time.time(), "host": socket.gethostname()}
        (run.directory / DONE).write_text(json.dumps(marker, indent=2) + "\n")
        print(f"[done]   {run.name} ({seconds} s)", flush=True)
        return True
    print(f"[failed] {run.name}: exit status {returncode} after {seconds} s, see {run.directory / LOG}", flush=True)
    return False


def execute(runs: list[Run], jobs: int, scale: str | None) -> bool:
    """Run ``runs`` with at most ``jobs`` processes at a time; return whether all succeeded."""
    pending = list(runs)
    active: dict[int, tuple[Run, subprocess.Popen, float]] = {}
    ok = True
    try:
        while pending or active:
            while pending and len(active) < jobs:
                run = pending.pop(0)
                process, started = start(run, scale)
                active[process.pid] = (run, process, started)
                print(f"[start]  {run.name}: {' '.join(run.command)}", flush=True)
            time.sleep(0.2)
            for pid, (run, process, started) in list(active.items()):
                if process.poll() is not None:
                    ok = finish(run, process.returncode, started) and ok
                    del active[pid]
    except KeyboardInterrupt:
        for run, process, _ in active.values():
            process.terminate()
            print(f"[stopped] {run.name}", flush=True)
        raise
    return ok


LOCAL_RAY = "local"


def train_on_worker(run: Run, scale: str | None) -> tuple[int, float] | None:
    """
    A Ray task: one training, as :func:`start` makes it, the training process dying with the worker.

    :return: Its exit status and start time, or None where the run was done before the task began (never rerun).
    """
    if (run.directory / DONE).is_file():
        return None
    process, started = start(run, scale, die_with_parent=True)
    return process.wait(), started


def execute_on_ray(runs: list[Run], address: str, scale: str | None, cpus: float, gpus: float) -> bool:
    """Run ``runs`` as Ray tasks (each retried once if its worker dies); return whether all succeeded."""
    import ray

    ray.init(address=None if address == LOCAL_RAY else address, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=1)(train_on_worker)
        pending = {task.remote(run, scale): run for run in runs}
        for run in runs:
            print(f"[start]  {run.name} on Ray: {' '.join(run.command)}", flush=True)
        ok = True
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            run = pending.pop(ready[0])
            try:
                outcome = ray.get(ready[0])
            except ray.exceptions.RayError as error:
                died = isinstance(error, ray.exceptions.WorkerCrashedError | ray.exceptions.NodeDiedError)
                why = "its Ray worker died twice" if died else f"its Ray task failed ({type(error).__name__})"
                print(f"[failed] {run.name}: {why}, see {run.directory / LOG}", flush=True)
                ok = False
                continue
            if outcome is None:
                print(f"[skip]   {run.name}: done", flush=True)  # its done.json stays as it was written
                continue
            ok = finish(run, *outcome) and ok
        return ok
    finally:
        ray.shutdown()


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    runs = build_grid(args)
    missing = sorted({str(run.conf_file) for run in runs if not run.conf_file.is_file()})
    if missing:
        print(f"run_grid.py: error: config file(s) not found: {', '.join(missing)}", file=sys.stderr)
        return 2
    states = {run.name: run_state(run) for run in runs}
    todo = [run for run in runs if states[run.name] in ("new", "stale")]
    for run in runs:
        if states[run.name] in ("done", "running", "foreign"):
            reason = {"foreign": "folder exists but was not created by run_grid.py"}.get(states[run.name], states[run.name])
            print(f"[skip]   {run.name}: {reason}", flush=True)
    where = f"on Ray ({args.ray})" if args.ray else f"{args.jobs} at a time"
    print(f"{len(runs)} run(s), {len(todo)} to run, {where}", flush=True)
    if args.dry_run:
        for run in todo:
            print(" ".join(run.command))
        return 0
    args.runs_root.mkdir(parents=True, exist_ok=True)
    if args.ray:
        try:
            import ray  # noqa: F401
        except ImportError:
            print('run_grid.py: error: --ray needs Ray: pip install -e ".[cluster]" (or pip install ray)', file=sys.stderr)
            return 2
        return 0 if execute_on_ray(todo, args.ray, args.scale, args.cpus_per_run, args.gpus_per_run) else 1
    return 0 if execute(todo, args.jobs, args.scale) else 1


if __name__ == "__main__":
    sys.exit(main())
