"""Seconds per DBD gradient step (world model + behaviour, all losses) and achieved GFLOP/s.

Measures, in one run and on one device:

- a dense fp32 matrix multiply, as the peak the training step is compared to;
- one full gradient step (``DBD._gradient_step``: world-model losses incl. bisimulation, actor, critic, three
  optimizer steps) at Dreamer-v1 size (batch 50 × length 50, horizon 15, 64×64×3, deter 200, stoch 30) and at the
  small CPU size of ``zoo_configs``, and at the size of the pixel cartpole learning checks (``pixel-check``: batch
  16 × 16, horizon 15, 3 stacked frames, CNN depth 16; ``pixel-check-wide``: the same with a 128-unit RSSM and
  heads); FLOPs of the step are counted with ``torch.utils.flop_counter`` (on the eager float32 step; every variant
  does the same arithmetic);
- each speed option (``precision``, ``channels_last``, ``torch_compile``) next to the plain float32 step of the same
  size, as a speed-up: the variants take turns in ``--rounds`` rounds and the median is reported, so that changes in
  the machine's load hit all of them alike. ``first s`` is the time of the first two steps, which includes compiling.

Usage::

    python scripts/benchmark_train.py                 # both sizes, all variants, CPU (or CUDA when available)
    python scripts/benchmark_train.py --sizes small --steps 10 --rounds 5 --variants float32 bfloat16
"""

import argparse
import time
from functools import partial

import numpy as np
import torch as th
from stable_baselines3.common.envs import FakeImageEnv
from torch.utils.flop_counter import FlopCounterMode

from benchmark_timing import take_turns
from sb3_dbd import DBD, Dreamer

SIZES = {
    "dreamer-v1": dict(batch_size=50, sequence_length=50, imagination_horizon=15, policy_kwargs={}),
    "small": dict(
        batch_size=16,
        sequence_length=32,
        imagination_horizon=10,
        policy_kwargs=dict(deter_size=64, stoch_size=16, rssm_hidden_size=64, hidden_size=64, cnn_depth=8),
    ),
    # The pixel cartpole runs of docs/benchmarks.md ("Learning checks"): 3 stacked frames, CNN depth 16.
    "pixel-check": dict(
        batch_size=16,
        sequence_length=16,
        imagination_horizon=15,
        n_channels=9,
        policy_kwargs=dict(
            deter_size=64, stoch_size=16, rssm_hidden_size=64, hidden_size=64, cnn_depth=16, use_continuation=False
        ),
    ),
}
# The pixel checks with the wider RSSM and heads of the 2026-12-16 (night) runs.
SIZES["pixel-check-wide"] = dict(
    SIZES["pixel-check"],
    policy_kwargs=dict(
        SIZES["pixel-check"]["policy_kwargs"], deter_size=128, stoch_size=24, rssm_hidden_size=128, hidden_size=128
    ),
)


def synchronize(device: th.device) -> None:
    if device.type == "cuda":
        th.cuda.synchronize(device)


def matmul_gflops(device: th.device, dtype: th.dtype = th.float32, n: int = 2048, repeats: int = 10) -> float:
    """Achieved GFLOP/s of an ``n × n`` matrix multiply in ``dtype`` (2·n³ FLOPs each)."""
    a, b = th.randn(n, n, device=device, dtype=dtype), th.randn(n, n, device=device, dtype=dtype)
    a @ b
    synchronize(device)
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    synchronize(device)
    return 2 * n**3 * repeats / (time.perf_counter() - start) / 1e9


#: Speed options compared with the plain float32 step (the first entry, the baseline).
VARIANTS = {
    "float32": {},
    "channels_last": dict(channels_last=True),
    "compile": dict(torch_compile=True),
    "channels_last+compile": dict(channels_last=True, torch_compile=True),
    "bfloat16": dict(precision="bfloat16"),
    "bfloat16+channels_last": dict(precision="bfloat16", channels_last=True),
    "bfloat16+channels_last+compile": dict(precision="bfloat16", channels_last=True, torch_compile=True),
}


def filled_model(algo: type[DBD], size: dict, device: str, **options) -> DBD:
    """
    A model on 64×64 images (3 channels unless ``size`` names ``n_channels``) whose buffer holds enough random frames
    for ``size``'s batches.
    """
    size = dict(size)
    n_channels = size.pop("n_channels", 3)
    env = FakeImageEnv(screen_height=64, screen_width=64, n_channels=n_channels, discrete=False)
    model = algo("CnnPolicy", env, buffer_size=1000, learning_starts=0, device=device, seed=0, **size, **options)
    buffer = model.replay_buffer
    rng = np.random.default_rng(0)
    for step in range(600):
        obs = rng.integers(0, 256, (1, n_channels, 64, 64), dtype=np.uint8)
        done = np.array([step % 250 == 249])
        buffer.add(obs, obs, rng.uniform(-1, 1, (1, buffer.action_dim)), rng.normal(size=1), done, [{}])
    model.policy.set_training_mode(True)
    return model


def step_flops(model: DBD) -> int:
    """FLOPs of one gradient step of ``model`` (use the eager float32 one: every variant does the same arithmetic)."""
    with FlopCounterMode(display=False) as counter:
        model._gradient_step(model.replay_buffer.sample(model.batch_size))
    return counter.get_total_flops()


def warm_up(model: DBD) -> float:
    """Run two gradient steps (compiling, when the model compiles) and return their seconds."""
    start = time.perf_counter()
    for _ in range(2):
        model._gradient_step(model.replay_buffer.sample(model.batch_size))
    synchronize(model.device)
    return time.perf_counter() - start


def seconds_per_step(model: DBD, steps: int) -> float:
    synchronize(model.device)
    start = time.perf_counter()
    for _ in range(steps):
        model._gradient_step(model.replay_buffer.sample(model.batch_size))
    synchronize(model.device)
    return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--algos", nargs="+", default=["dbd"], choices=["dbd", "dreamer"])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--steps", type=int, default=3, help="timed gradient steps per variant and round")
    parser.add_argument("--rounds", type=int, default=3, help="rounds in which the variants take turns (median)")
    parser.add_argument("--device", default="cuda" if th.cuda.is_available() else "cpu")
    args = parser.parse_args()

    device = th.device(args.device)
    name = th.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {th.get_num_threads()} threads"
    peak = matmul_gflops(device)
    print(f"device: {name}; torch {th.__version__}")
    print(f"baseline: fp32 2048x2048 matmul = {peak:.1f} GFLOP/s (% of matmul below); each variant against float32")
    if any(VARIANTS[v].get("precision") == "bfloat16" for v in args.variants):
        print(f"          bf16 2048x2048 matmul = {matmul_gflops(device, th.bfloat16):.1f} GFLOP/s")
    header = f"{'size':<16} {'algo':<8} {'variant':<31} {'first s':>8} {'s/step':>8} {'steps/s':>8} {'speed-up':>9}"
    print(f"{header} {'GFLOP/step':>11} {'GFLOP/s':>8} {'% of matmul':>12}")
    for size_name in args.sizes:
        for algo_name in args.algos:
            algo = {"dbd": DBD, "dreamer": Dreamer}[algo_name]
            variants = ["float32", *(v for v in args.variants if v != "float32")]
            models = {v: filled_model(algo, SIZES[size_name], args.device, **VARIANTS[v]) for v in variants}
            first = {v: warm_up(model) for v, model in models.items()}
            flops = step_flops(models["float32"])
            seconds = take_turns({v: partial(seconds_per_step, model, args.steps) for v, model in models.items()}, args.rounds)
            for variant in variants:
                achieved = flops / seconds[variant] / 1e9
                print(
                    f"{size_name:<16} {algo_name:<8} {variant:<31} {first[variant]:>8.1f} {seconds[variant]:>8.3f} "
                    f"{1 / seconds[variant]:>8.2f} {seconds['float32'] / seconds[variant]:>8.2f}x {flops / 1e9:>11.1f} "
                    f"{achieved:>8.1f} {100 * achieved / peak:>11.1f}%",
                    flush=True,
                )


if __name__ == "__main__":
    main()
