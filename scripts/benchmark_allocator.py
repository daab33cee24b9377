"""
Seconds and page faults per gradient step with glibc's default ``malloc`` (the baseline) and with freed memory kept for
reuse (``keep_freed_memory=True``, :func:`sb3_dbd.memory.keep_freed_memory`), at the setting of a zoo YAML block.

One model (the block's algorithm arguments, on random 64×64 frames with the block's stacked channels) takes gradient
steps under each setting in turn, ``--rounds`` times; the table gives the median seconds per step and the mean minor
page faults per step (``getrusage``). The setting is switched in the same process, so both run on the same model,
batches and machine load.

Usage::

    python scripts/benchmark_allocator.py --threads 2
    python scripts/benchmark_allocator.py --conf-file zoo_configs/dbd_cpu.yml --env sb3_dbd/cartpole-balance-video-train-v0
    python scripts/benchmark_allocator.py --algo dreamer --conf-file zoo_configs/dreamer_cpu.yml \
        --env sb3_dbd/cartpole-swingup-video-train-v0
"""

import argparse
import pathlib
import resource
import time

import numpy as np
import torch as th

from benchmark_learning import zoo_block
from benchmark_train import filled_model
from sb3_dbd import DBD
from sb3_dbd.memory import keep_freed_memory
from sb3_dbd.zoo import ALGOS

# Block keys about data collection: the benchmark only takes gradient steps on a filled buffer.
COLLECTION_KEYS = ("buffer_size", "learning_starts", "train_freq", "gradient_steps", "keep_freed_memory")


def block_model(algo: type[DBD], conf_file: pathlib.Path, env_id: str) -> DBD:
    """
    ``algo`` with the block's arguments on random 64×64 frames (3 channels per stacked frame), its buffer filled with
    600 steps (:func:`benchmark_train.filled_model`).
    """
    kwargs, experiment = zoo_block(conf_file, env_id)
    size = {key: value for key, value in kwargs.items() if key not in COLLECTION_KEYS}
    return filled_model(algo, dict(size, n_channels=3 * int(experiment.get("frame_stack", 1))), "cpu")


def measure(model: DBD, steps: int) -> tuple[float, float]:
    """:return: ``(seconds per step, minor page faults per step)`` over ``steps`` gradient steps, after one untimed step."""
    model._gradient_step(model.replay_buffer.sample(model.batch_size))
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    start = time.perf_counter()
    for _ in range(steps):
        model._gradient_step(model.replay_buffer.sample(model.batch_size))
    seconds = (time.perf_counter() - start) / steps
    return seconds, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="dbd", choices=list(ALGOS))
    parser.add_argument("--conf-file", type=pathlib.Path, default=pathlib.Path("zoo_configs/dbd_cpu.yml"))
    parser.add_argument("--env", default="sb3_dbd/cartpole-balance-video-train-v0", help="the block's env id")
    parser.add_argument("--steps", type=int, default=5, help="timed gradient steps per setting and round")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--threads", type=int, default=th.get_num_threads())
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    model = block_model(ALGOS[args.algo], args.conf_file, args.env)
    print(f"CPU, {th.get_num_threads()} threads; torch {th.__version__}; {args.algo}, {args.env} block of {args.conf_file}")
    settings = {"glibc default (baseline)": False, "keep_freed_memory": True}
    seconds: dict[str, list[float]] = {name: [] for name in settings}
    faults: dict[str, list[float]] = {name: [] for name in settings}
    for _ in range(args.rounds):
        for name, keep in settings.items():
            if not keep_freed_memory(keep):
                raise SystemExit("keep_freed_memory needs glibc's malloc; this C library is not glibc")
            step_seconds, step_faults = measure(model, args.steps)
            seconds[name].append(step_seconds)
            faults[name].append(step_faults)
    baseline = float(np.median(seconds["glibc default (baseline)"]))
    print(f"{'malloc':<26} {'s/step':>8} {'speed-up':>9} {'page faults/step':>17}")
    for name in settings:
        median = float(np.median(seconds[name]))
        print(f"{name:<26} {median:>8.3f} {baseline / median:>8.2f}x {np.mean(faults[name]):>17,.0f}")


if __name__ == "__main__":
    main()
