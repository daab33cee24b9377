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

With ``--baseline naive`` it times instead ``DBD.train()`` (default DBD, float32, updates of one world-model, one
actor and one critic step) against a straightforward eager Dreamer-v1 update written here (``NaiveDreamer``: the same
sizes, reward + KL world-model loss, 15 imagined steps and one actor step, no critic), taking turns in one process, at
Dreamer-v1 size (``dreamer-v1``, batch 50 × 50) and at the quick size (``quick``, batch 16 × 32); it prints the
median seconds per update of each and their ratio; with ``--profile``, then the CPU time of one update of each by
operator group (convolutions, matrix products, activations, copies, optimizer, the rest).

Usage::

    python scripts/benchmark_train.py                 # both sizes, all variants, CPU (or CUDA when available)
    python scripts/benchmark_train.py --sizes small --steps 10 --rounds 5 --variants float32 bfloat16
    python scripts/benchmark_train.py --baseline naive --threads 1 --sizes quick dreamer-v1 --steps 2 --rounds 5
    python scripts/benchmark_train.py --baseline naive --threads 1 --sizes quick --profile
"""

import argparse
import json
import time
from functools import partial

import numpy as np
import torch as th
from stable_baselines3.common.envs import FakeImageEnv
from stable_baselines3.common.logger import Logger
from torch import nn
from torch.distributions import Normal, kl_divergence
from torch.nn import functional as F
from torch.utils.flop_counter import FlopCounterMode

from benchmark_timing import cpu_description, load_average, take_turns
from sb3_dbd import DBD, Dreamer
from sb3_dbd.type_aliases import SequenceReplayBufferSamples

SIZES = {
    "dreamer-v1": dict(batch_size=50, sequence_length=50, imagination_horizon=15, policy_kwargs={}),
    # The quick size of the comparison with the straightforward update: Dreamer-v1 networks, batch 16 × 32.
    "quick": dict(batch_size=16, sequence_length=32, imagination_horizon=15, policy_kwargs={}),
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
# The CPU pixel blocks' setting since the pixel world-model study (zoo_configs/dbd_cpu.yml, 2026-12-24).
SIZES["pixel"] = dict(
    batch_size=16,
    sequence_length=16,
    imagination_horizon=15,
    image_shift=4,
    auxiliary_losses={"self_prediction": {"horizon": 5, "coef": 10.0}, "return_prediction": {"horizon": 8}},
    policy_kwargs=dict(deter_size=64, stoch_size=16, rssm_hidden_size=64, hidden_size=64, cnn_depth=8, use_continuation=False),
)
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


#: Speed options compared with the plain float32 step (the first entry, the baseline: contiguous NCHW convolutions).
VARIANTS = {
    "float32": dict(channels_last=False),
    "channels_last": dict(channels_last=True),
    "compile": dict(channels_last=False, torch_compile=True),
    "channels_last+compile": dict(channels_last=True, torch_compile=True),
    "bfloat16": dict(precision="bfloat16", channels_last=False),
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


# ---------------------------------------------------------------- the straightforward eager update (--baseline naive)
class NaiveDreamer(nn.Module):
    """
    The Dreamer-v1 update as one first writes it in eager PyTorch, decoder-free as DBD is: a 4-conv encoder, an RSSM
    whose prior and posterior heads run at every step of the loop (``obs_step`` calls ``img_step``, as in
    ``danijar/dreamer``), a reward head, the reward + KL (free nats) loss, then 15 imagined steps from every posterior
    state and one actor step on the discounted imagined rewards (no critic: the issue's baseline).

    :param channels: Image channels.
    :param action_dim: Action dimension.
    :param depth: Channels of the first convolution (32).
    :param deter: Width of the GRU state (200).
    :param stoch: Width of the stochastic state (30).
    :param hidden: Width of the RSSM's hidden layers (200).
    :param units: Width of the reward and actor heads (400).
    """

    def __init__(self, channels: int, action_dim: int, depth=32, deter=200, stoch=30, hidden=200, units=400):
        super().__init__()
        layers, last = [], channels
        for multiplier in (1, 2, 4, 8):
            layers += [nn.Conv2d(last, multiplier * depth, 4, stride=2), nn.ReLU()]
            last = multiplier * depth
        self.encoder = nn.Sequential(*layers, nn.Flatten())
        embed = 8 * depth * 2 * 2  # 64×64 images: 2×2 after four stride-2 convolutions
        self.deter, self.stoch = deter, stoch
        self.img_in = nn.Sequential(nn.Linear(stoch + action_dim, hidden), nn.ELU())
        self.gru = nn.GRUCell(hidden, deter)
        self.prior_net = nn.Sequential(nn.Linear(deter, hidden), nn.ELU(), nn.Linear(hidden, 2 * stoch))
        self.post_net = nn.Sequential(nn.Linear(deter + embed, hidden), nn.ELU(), nn.Linear(hidden, 2 * stoch))
        feature = deter + stoch
        self.reward = nn.Sequential(
            nn.Linear(feature, units), nn.ELU(), nn.Linear(units, units), nn.ELU(), nn.Linear(units, 1)
        )
        actor = [nn.Linear(feature, units), nn.ELU()]
        for _ in range(3):
            actor += [nn.Linear(units, units), nn.ELU()]
        self.actor = nn.Sequential(*actor, nn.Linear(units, 2 * action_dim))
        self.world_model = nn.ModuleList([self.encoder, self.img_in, self.gru, self.prior_net, self.post_net, self.reward])
        self.model_optimizer = th.optim.Adam(self.world_model.parameters(), lr=6e-4)
        self.actor_optimizer = th.optim.Adam(self.actor.parameters(), lr=8e-5)

    def gaussian(self, raw: th.Tensor) -> Normal:
        mean, std = raw.chunk(2, dim=-1)
        return Normal(mean, F.softplus(std) + 0.1)

    def img_step(self, h: th.Tensor, s: th.Tensor, a: th.Tensor) -> tuple[th.Tensor, Normal]:
        h = self.gru(self.img_in(th.cat([s, a], -1)), h)
        return h, self.gaussian(self.prior_net(h))

    def policy(self, features: th.Tensor) -> th.Tensor:
        mean, std = self.actor(features).chunk(2, dim=-1)
        return th.tanh(Normal(5 * th.tanh(mean / 5), F.softplus(std + 5.0) + 1e-4).rsample())

    def update(self, batch: SequenceReplayBufferSamples, horizon: int = 15, free_nats: float = 3.0, gamma: float = 0.99):
        """One world-model step and one actor step on ``batch`` (``B`` windows of length ``T``)."""
        B, T = batch.rewards.shape
        images = batch.observations.float() / 255.0 - 0.5
        embed = self.encoder(images.flatten(0, 1)).view(B, T, -1)
        h, s = th.zeros(B, self.deter, device=images.device), th.zeros(B, self.stoch, device=images.device)
        hs, ss, posts, priors = [], [], [], []
        for t in range(T):
            keep = (1.0 - batch.is_first[:, t]).unsqueeze(-1)
            h, prior = self.img_step(h * keep, s * keep, batch.actions[:, t] * keep)
            post = self.gaussian(self.post_net(th.cat([h, embed[:, t]], -1)))
            s = post.rsample()
            hs.append(h), ss.append(s), posts.append(post), priors.append(prior)
        features = th.cat([th.stack(ss, 1), th.stack(hs, 1)], -1)  # [B, T, stoch + deter]
        post = Normal(th.stack([p.mean for p in posts], 1), th.stack([p.stddev for p in posts], 1))
        prior = Normal(th.stack([p.mean for p in priors], 1), th.stack([p.stddev for p in priors], 1))
        reward_loss = -Normal(self.reward(features).squeeze(-1), 1.0).log_prob(batch.rewards).mean()
        kl = th.clamp(kl_divergence(post, prior).sum(-1).mean(), min=free_nats)
        self.model_optimizer.zero_grad()
        (reward_loss + kl).backward()
        nn.utils.clip_grad_norm_(self.world_model.parameters(), 100.0)
        self.model_optimizer.step()

        self.world_model.requires_grad_(False)
        h, s = th.stack(hs, 1).detach().flatten(0, 1), th.stack(ss, 1).detach().flatten(0, 1)
        imagined = []
        for _ in range(horizon):
            action = self.policy(th.cat([s, h], -1).detach())
            h, prior = self.img_step(h, s, action)
            s = prior.rsample()
            imagined.append(th.cat([s, h], -1))
        rewards = self.reward(th.stack(imagined)).squeeze(-1)  # [H, N]
        discounts = gamma ** th.arange(horizon, device=rewards.device).unsqueeze(-1)
        actor_loss = -(discounts * rewards).sum(0).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), 100.0)
        self.actor_optimizer.step()
        self.world_model.requires_grad_(True)
        return reward_loss.item(), kl.item(), actor_loss.item()


# Operator groups of --profile. Every operator whose name holds "convolution" is a convolution, forward or backward;
# any other belongs to the first group one of whose names it is or begins with followed by "_" (addmm_, elu_backward).
OPERATOR_GROUPS = {
    "matrix products": ("mm", "addmm", "bmm", "matmul", "linear", "_addmm_activation"),
    "ELU": ("elu",),
    "ReLU": ("relu", "clamp_min", "threshold"),  # relu runs as clamp_min, its backward as threshold_backward
    "other activations": ("sigmoid", "tanh", "softplus", "exp", "log"),
    "copies": ("copy_", "cat", "stack", "clone", "contiguous", "to", "_to_copy"),
    "optimizer": ("_foreach", "adam", "addcdiv", "lerp"),
}
PROFILE_ROWS = ("convolution backward", "convolution forward", *OPERATOR_GROUPS, "the rest")


def operator_group(name: str) -> str:
    """The row of ``PROFILE_ROWS`` an aten operator (``aten::addmm``) belongs to."""
    short = name.removeprefix("aten::")
    if "convolution" in short:  # convolution, _convolution, mkldnn_convolution, convolution_backward, ...
        return "convolution backward" if "backward" in short else "convolution forward"
    for group, names in OPERATOR_GROUPS.items():
        if any(short == prefix or short.startswith(prefix + "_") for prefix in names):
            return group
    return "the rest"


def flops_by_group(counter: FlopCounterMode) -> dict[str, float]:
    """GFLOP per row of ``PROFILE_ROWS`` counted by ``counter`` (its operators are named ``aten.addmm``)."""
    gflop = dict.fromkeys(PROFILE_ROWS, 0.0)
    for operator, flops in counter.get_flop_counts()["Global"].items():
        gflop[operator_group(str(operator).replace(".", "::", 1))] += flops / 1e9
    return gflop


def profile_by_group(run) -> dict[str, float]:
    """Seconds of CPU time (own time of each operator, ``torch.profiler``) per operator group of one call of ``run``."""
    with th.profiler.profile(activities=[th.profiler.ProfilerActivity.CPU]) as profiler:
        run()
    seconds = dict.fromkeys(PROFILE_ROWS, 0.0)
    for event in profiler.key_averages():
        if event.key.startswith("aten::"):
            seconds[operator_group(event.key)] += event.self_cpu_time_total / 1e6
    return seconds


def compare_with_naive(
    size_name: str, steps: int, rounds: int, device: str, dbd_kwargs: dict, describe: bool, profile: bool = False
) -> None:
    """
    Seconds per update of ``DBD.train()`` and of :class:`NaiveDreamer` at ``size_name``, taking turns; with
    ``describe``, first a line of DBD's settings; with ``profile``, then where one update of each spends its time.
    """
    dbd_kwargs = dict(dbd_kwargs)
    size = dict(SIZES[size_name], policy_kwargs={**SIZES[size_name]["policy_kwargs"], **dbd_kwargs.pop("policy_kwargs", {})})
    model = filled_model(DBD, size, device, **dbd_kwargs)
    model.set_logger(Logger(folder=None, output_formats=[]))
    buffer, batch_size, policy = model.replay_buffer, model.batch_size, model.policy
    widths = (policy.cnn_depth, policy.deter_size, policy.stoch_size, policy.rssm_hidden_size, policy.hidden_size)
    naive = NaiveDreamer(3, buffer.action_dim, *widths).to(device)
    if describe:
        settings = ("bisim_pairing", "bisim_latent", "bisim_reward_scale", "precision", "channels_last", "torch_compile")
        described = ", ".join(f"{name}={getattr(model, name)!r}" for name in settings)
        print(f"DBD: {described}, continuation head: {model.world_model.continuation_head is not None}")
        print("GFLOP: per update (torch.utils.flop_counter); GFLOP/s: achieved")
        print(
            f"{'size':<11} {'shape':<14} {'naive s':>9} {'DBD s':>9} {'ratio':>8} {'naive GF':>9} {'DBD GF':>9} "
            f"{'naive/s':>8} {'DBD/s':>8}",
            flush=True,
        )
    batch = buffer.sample(batch_size)
    with FlopCounterMode(display=False) as naive_flops:
        naive.update(batch, horizon=model.imagination_horizon)
    with FlopCounterMode(display=False) as dbd_flops:
        model._gradient_step(batch)

    def time_naive() -> float:
        start = time.perf_counter()
        for _ in range(steps):
            naive.update(buffer.sample(batch_size), horizon=model.imagination_horizon)
        return (time.perf_counter() - start) / steps

    def time_dbd() -> float:
        start = time.perf_counter()
        model.train(steps, batch_size)
        return (time.perf_counter() - start) / steps

    time_naive(), time_dbd()  # warm-up
    seconds = take_turns({"naive": time_naive, "dbd": time_dbd}, rounds)
    ratio = seconds["dbd"] / seconds["naive"]
    shape = f"B{batch_size}xL{model.sequence_length} H{model.imagination_horizon}"
    gflop = {"naive": naive_flops.get_total_flops() / 1e9, "dbd": dbd_flops.get_total_flops() / 1e9}
    print(
        f"{size_name:<11} {shape:<14} {seconds['naive']:>9.3f} {seconds['dbd']:>9.3f} {ratio:>7.2f}x "
        f"{gflop['naive']:>9.1f} {gflop['dbd']:>9.1f} {gflop['naive'] / seconds['naive']:>8.1f} "
        f"{gflop['dbd'] / seconds['dbd']:>8.1f}   ({load_average()})",
        flush=True,
    )
    if profile:
        profiles = {"naive": profile_by_group(time_naive), "dbd": profile_by_group(time_dbd)}
        counted = {"naive": flops_by_group(naive_flops), "dbd": flops_by_group(dbd_flops)}
        print(
            f"  profile of {steps} update(s), s per update: own CPU time of the aten operators (torch.profiler); "
            "GFLOP per update (torch.utils.flop_counter)"
        )
        print(f"  {'operators':<22} {'naive s':>9} {'DBD s':>9} {'naive GF':>9} {'DBD GF':>9}")
        profiles["naive"]["all"], profiles["dbd"]["all"] = sum(profiles["naive"].values()), sum(profiles["dbd"].values())
        counted["naive"]["all"], counted["dbd"]["all"] = sum(counted["naive"].values()), sum(counted["dbd"].values())
        for group in (*PROFILE_ROWS, "all"):
            seconds_row = f"{profiles['naive'][group] / steps:>9.3f} {profiles['dbd'][group] / steps:>9.3f}"
            print(f"  {group:<22} {seconds_row} {counted['naive'][group]:>9.1f} {counted['dbd'][group]:>9.1f}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--sizes", nargs="+", choices=list(SIZES), help="default: all but quick; with --baseline naive: quick dreamer-v1"
    )
    parser.add_argument("--algos", nargs="+", default=["dbd"], choices=["dbd", "dreamer"])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--steps", type=int, default=3, help="timed gradient steps per variant and round")
    parser.add_argument("--rounds", type=int, default=3, help="rounds in which the variants take turns (median)")
    parser.add_argument("--device", default="cuda" if th.cuda.is_available() else "cpu")
    parser.add_argument(
        "--baseline",
        default="variants",
        choices=["variants", "naive"],
        help="variants: each speed option against float32; naive: DBD.train() against the straightforward update",
    )
    parser.add_argument("--threads", type=int, default=th.get_num_threads(), help="torch intra-op threads")
    parser.add_argument("--dbd-kwargs", type=json.loads, default={}, help="DBD options of --baseline naive, as JSON")
    parser.add_argument(
        "--profile", action="store_true", help="with --baseline naive: where one update of each spends its time"
    )
    args = parser.parse_args()
    if args.profile and args.baseline != "naive":
        parser.error("--profile profiles the comparison with the straightforward update: add --baseline naive")
    th.set_num_threads(args.threads)
    if args.sizes is None:
        args.sizes = ["quick", "dreamer-v1"] if args.baseline == "naive" else [s for s in SIZES if s != "quick"]
    if args.baseline == "naive":
        main_naive(args)
        return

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


def main_naive(args: argparse.Namespace) -> None:
    sizes = [s for s in args.sizes if SIZES[s].get("n_channels", 3) == 3]
    if not sizes:
        raise SystemExit("--baseline naive compares on 3-channel images: pass --sizes quick, dreamer-v1 or small")
    device = th.device(args.device)
    name = th.cuda.get_device_name(device) if device.type == "cuda" else cpu_description()
    print(f"device: {name}; {th.get_num_threads()} torch threads; torch {th.__version__}; float32")
    print(f"DBD options: {args.dbd_kwargs or 'defaults'}; {args.steps} updates per turn, median of {args.rounds} rounds")
    print("ratio = DBD.train() s/update / NaiveDreamer s/update (lower is better; the issue asks <= 0.8x)")
    for index, size_name in enumerate(sizes):
        compare_with_naive(
            size_name, args.steps, args.rounds, args.device, args.dbd_kwargs, describe=index == 0, profile=args.profile
        )


if __name__ == "__main__":
    main()
