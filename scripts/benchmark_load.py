"""
Agent steps per second of the main job's learning phase, alone and beside competing CPU-bound processes, under
torch thread settings.

The main job is the cartpole-balance block of ``zoo_configs/dbd_cpu.yml`` (the README's first command): the distracted
pixel env at action repeat 8 with three stacked frames, 25 gradient steps every 100 agent steps. Each measurement is a
fresh process (thread settings are fixed at start-up) that fills ``--warmup`` agent steps of random actions, then
times ``--steps`` agent steps of learning (env steps, acting and updates, as ``learn()`` runs them). A competitor is a
separate process multiplying 256×256 float32 matrices in a loop with one thread, pinned to no core. The settings take
turns within each of ``--rounds`` rounds, so that drifts in the machine's load hit all of them; the table gives
medians.

Settings:

- ``threads=N``: ``torch.set_num_threads(N)`` (torch's default is one intra-op thread per core), with
  ``OMP_WAIT_POLICY`` unset (libgomp's default: an idle worker spins before it sleeps);
- ``passive``: 2 threads and ``OMP_WAIT_POLICY=PASSIVE`` (idle workers sleep at once), which ``import sb3_dbd``
  sets when the variable is unset. The child imports torch before ``sb3_dbd``, so the variable is what the setting
  says.

Usage::

    python scripts/benchmark_load.py                               # 2 threads, 1 thread, 2 passive; 0 and 1 competitor
    python scripts/benchmark_load.py --settings threads=1 threads=2 --competitors 0 1 2 --rounds 2 --steps 200
"""

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

COMPETITOR = "import os, numpy as np\na = np.random.rand(256, 256).astype(np.float32)\nwhile True:\n    a = np.tanh(a @ a)\n"


def child(threads: int, warmup: int, steps: int) -> None:
    """Run in a fresh process: time ``steps`` agent steps of learning after ``warmup`` random ones; print JSON."""
    import pathlib

    import gymnasium as gym
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecFrameStack

    from benchmark_learning import zoo_block
    from sb3_dbd import DBD

    th.set_num_threads(threads)
    env_id = "sb3_dbd/cartpole-balance-video-train-v0"
    kwargs, experiment = zoo_block(pathlib.Path("zoo_configs/dbd_cpu.yml"), env_id)
    kwargs.pop("callback", None)
    gym.make(env_id)  # decode the built-in videos before timing
    env = VecFrameStack(make_vec_env(env_id, n_envs=1, env_kwargs=experiment.get("env_kwargs")), experiment["frame_stack"])
    model = DBD(experiment["policy"], env, **{**kwargs, "learning_starts": warmup}, seed=0, device="cpu")

    class Clock(BaseCallback):
        start: float | None = None

        def _on_step(self) -> bool:
            if self.num_timesteps == warmup:
                self.start = time.perf_counter()
            return True

    clock = Clock()
    model.learn(warmup + steps, callback=clock)
    seconds = time.perf_counter() - clock.start
    print(json.dumps({"steps_per_s": steps / seconds, "threads": th.get_num_threads()}))


def measure(setting: str, competitors: int, warmup: int, steps: int) -> float:
    """Agent steps/s of one child process under ``setting`` beside ``competitors`` competing processes."""
    name, _, value = setting.partition("=")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.dirname(os.path.abspath(__file__)), os.getcwd()]))
    threads = int(value) if name == "threads" else 2
    env.pop("OMP_WAIT_POLICY", None)  # libgomp's default: idle workers spin before they sleep
    if name == "passive":
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    rivals = [
        subprocess.Popen([sys.executable, "-c", COMPETITOR], env=dict(os.environ, OMP_NUM_THREADS="1"))
        for _ in range(competitors)
    ]
    try:
        command = [sys.executable, __file__, "--child", str(threads), "--warmup", str(warmup), "--steps", str(steps)]
        output = subprocess.run(command, env=env, check=True, capture_output=True, text=True).stdout
    finally:
        for rival in rivals:
            rival.kill()
            rival.wait()
    return json.loads(output.strip().splitlines()[-1])["steps_per_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--settings", nargs="+", default=["threads=2", "threads=1", "passive"])
    parser.add_argument("--competitors", nargs="+", type=int, default=[0, 1], help="numbers of competing processes")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=200, help="random agent steps before timing")
    parser.add_argument("--steps", type=int, default=300, help="timed agent steps of learning")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        child(args.child, args.warmup, args.steps)
        return
    runs = [(setting, n) for n in args.competitors for setting in args.settings]
    figures: dict[tuple[str, int], list[float]] = {run: [] for run in runs}
    print(f"start: {os.popen('uptime').read().strip()}")
    for round_ in range(args.rounds):
        for setting, n in runs:
            figures[setting, n].append(measure(setting, n, args.warmup, args.steps))
            print(f"round {round_}: {setting:<10} competitors={n}: {figures[setting, n][-1]:.2f} steps/s", flush=True)
    print(f"end: {os.popen('uptime').read().strip()}")
    print(f"{'setting':<12} {'competitors':>11} {'steps/s':>8}  (median of {args.rounds})")
    for setting, n in runs:
        print(f"{setting:<12} {n:>11} {np.median(figures[setting, n]):>8.2f}")


if __name__ == "__main__":
    main()
