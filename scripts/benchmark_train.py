"""Seconds per DBD gradient step (world model + behaviour, all losses) and achieved GFLOP/s.

Measures, in one run and on one device:

- a dense fp32 matrix multiply, as the peak the training step is compared to;
- one full gradient step (``DBD._gradient_step``: world-model losses incl. bisimulation, actor, critic, three
  optimizer steps) at Dreamer-v1 size (batch 50 × length 50, horizon 15, 64×64×3, deter 200, stoch 30) and at the
  small CPU size of ``zoo_configs``; FLOPs of the step are counted with ``torch.utils.flop_counter``.

Usage::

    python scripts/benchmark_train.py                 # both sizes, CPU (or CUDA when available)
    python scripts/benchmark_train.py --sizes small --steps 10
"""

import argparse
import time

import numpy as np
import torch as th
from stable_baselines3.common.envs import FakeImageEnv
from torch.utils.flop_counter import FlopCounterMode

from sb3_dbd import DBD, Dreamer

SIZES = {
    "dreamer-v1": dict(batch_size=50, sequence_length=50, imagination_horizon=15, policy_kwargs={}),
    "small": dict(
        batch_size=16,
        sequence_length=32,
        imagination_horizon=10,
        policy_kwargs=dict(deter_size=64, stoch_size=16, rssm_hidden_size=64, hidden_size=64, cnn_depth=8),
    ),
}


def synchronize(device: th.device) -> None:
    if device.type == "cuda":
        th.cuda.synchronize(device)


def matmul_gflops(device: th.device, n: int = 2048, repeats: int = 10) -> float:
    """Achieved GFLOP/s of an ``n × n`` fp32 matrix multiply (2·n³ FLOPs each)."""
    a, b = th.randn(n, n, device=device), th.randn(n, n, device=device)
    a @ b
    synchronize(device)
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    synchronize(device)
    return 2 * n**3 * repeats / (time.perf_counter() - start) / 1e9


def filled_model(algo: type[DBD], size: dict, device: str) -> DBD:
    """A model on 64×64×3 images whose buffer holds enough random frames for ``size``'s batches."""
    env = FakeImageEnv(screen_height=64, screen_width=64, n_channels=3, discrete=False)
    model = algo("CnnPolicy", env, buffer_size=1000, learning_starts=0, device=device, seed=0, **size)
    buffer = model.replay_buffer
    rng = np.random.default_rng(0)
    for step in range(600):
        obs = rng.integers(0, 256, (1, 3, 64, 64), dtype=np.uint8)
        done = np.array([step % 250 == 249])
        buffer.add(obs, obs, rng.uniform(-1, 1, (1, buffer.action_dim)), rng.normal(size=1), done, [{}])
    model.policy.set_training_mode(True)
    return model


def measure(model: DBD, steps: int) -> tuple[float, float]:
    """:return: (seconds per gradient step, FLOPs of one gradient step)."""
    device = model.device
    batch = model.replay_buffer.sample(model.batch_size)
    with FlopCounterMode(display=False) as counter:
        model._gradient_step(batch)
    flops = counter.get_total_flops()
    model._gradient_step(model.replay_buffer.sample(model.batch_size))  # warm-up
    synchronize(device)
    start = time.perf_counter()
    for _ in range(steps):
        model._gradient_step(model.replay_buffer.sample(model.batch_size))
    synchronize(device)
    return (time.perf_counter() - start) / steps, flops


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--algos", nargs="+", default=["dbd"], choices=["dbd", "dreamer"])
    parser.add_argument("--steps", type=int, default=3, help="timed gradient steps per configuration")
    parser.add_argument("--device", default="cuda" if th.cuda.is_available() else "cpu")
    args = parser.parse_args()

    device = th.device(args.device)
    name = th.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {th.get_num_threads()} threads"
    peak = matmul_gflops(device)
    print(f"device: {name}; torch {th.__version__}")
    print(f"baseline: fp32 2048x2048 matmul = {peak:.1f} GFLOP/s")
    print(f"{'size':<11} {'algo':<8} {'s/step':>8} {'steps/s':>8} {'GFLOP/step':>11} {'GFLOP/s':>8} {'% of matmul':>12}")
    for size_name in args.sizes:
        for algo_name in args.algos:
            model = filled_model({"dbd": DBD, "dreamer": Dreamer}[algo_name], SIZES[size_name], args.device)
            seconds, flops = measure(model, args.steps)
            achieved = flops / seconds / 1e9
            print(
                f"{size_name:<11} {algo_name:<8} {seconds:>8.3f} {1 / seconds:>8.2f} {flops / 1e9:>11.1f} "
                f"{achieved:>8.1f} {100 * achieved / peak:>11.1f}%"
            )


if __name__ == "__main__":
    main()
