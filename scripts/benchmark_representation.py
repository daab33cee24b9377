"""Does the latent ignore the distractors? World models fitted on paired renders, scored on held-out videos.

For each env and seed a paired dataset is collected (:func:`sb3_dbd.datasets.collect_paired`: one cartpole
trajectory under two training videos A, B and a held-out video C; cached under ``OUT/datasets`` and reused), plus a
second, held-out trajectory for scoring. Each model of :data:`MODELS` fits its world model alone on the A and B
renders (:func:`sb3_dbd.representation.fit_world_model`, the update :meth:`DBD.train` takes, without actor and critic),
and is scored before and after fitting (:func:`sb3_dbd.representation.evaluate_representation`).

Writes ``OUT/results.json`` (per env and model: mean, std and values over seeds of every metric), ``OUT/README.md``
(a table per env), ``OUT/<env>-metrics.png`` (bars per metric) and ``OUT/<env>-scatter.png`` (latent L1 distance
against an on-data bisimulation distance, the first seed, as Figure 2a of the paper; its points in
``OUT/<env>-scatter.npz``). A run merges its envs and models into an earlier ``OUT/results.json`` of the same sizes
and seeds (``--fresh`` replaces it).

``--time-steps N`` measures instead: seconds per gradient step of each model, per evaluation and per collected
entry at the chosen sizes, and prints the estimated time of the full run.

Usage::

    python scripts/benchmark_representation.py --env cartpole-swingup --models dreamer dbd dbd-paper hybrid reward-only \\
        --seeds 0 1 2 --out docs/results/representation
    python scripts/benchmark_representation.py --env cartpole-swingup --time-steps 5 --out /tmp/representation
    python scripts/benchmark_representation.py --quick --out /tmp/representation-quick
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import pathlib
import sys
import time
from collections.abc import Iterator
from typing import Any

import matplotlib
import numpy as np
import torch as th

matplotlib.use("Agg")  # figures are only written to files
from matplotlib.figure import Figure

from benchmark_timing import cpu_description, git_commit, load_average

from sb3_dbd import DBD, Dreamer
from sb3_dbd.datasets import TRAINING_VIEWS, PairedDataset, collect_paired, parse_env_id
from sb3_dbd.representation import (
    bisimulation_scatter,
    evaluate_representation,
    fit_world_model,
    model_buffer,
)

#: eq. 3 of the paper as written: the posterior sample, γ = 0.99, reward scale 1, the partner's next state under the
#: row's action, 3 free nats, plain KL.
PAPER_EQ3: dict[str, Any] = dict(
    bisim_latent="sample",
    gamma=0.99,
    bisim_gamma=None,
    bisim_reward_scale=1.0,
    bisim_pairing="same_action",
    kl_free_nats=3.0,
    kl_balance=0.5,
)
#: The metric on the posterior mean, the prior trained by an unclamped, balanced KL (no free nats, DreamerV2's
#: α = 0.8), at DBC's weight scaled down to 0.05: the setting that learns Pendulum (zoo_configs/dbd_cpu.yml).
MEAN_LATENT: dict[str, Any] = dict(bisim_latent="mean", bisim_coef=0.05, kl_free_nats=0.0, kl_balance=0.8)
#: DBC's released form on the posterior mean: ``|Δr| + γ·W2`` (reward scale 1/(1 − γ) = 100), each state's next state
#: under its own stored action, DBC's weight 0.5, with Dreamer v1's KL (3 free nats, unbalanced): DBD's default
#: before its KL changed, under which a decoder-free prior does not train.
DBC_RELEASED: dict[str, Any] = dict(
    bisim_latent="mean",
    bisim_reward_scale=100.0,
    bisim_pairing="own_action",
    bisim_coef=0.5,
    gamma=0.99,
    kl_free_nats=3.0,
    kl_balance=0.5,
)
#: DreamerV3's KL weights: ``0.5·max(KL(sg(q) ‖ p), 1) + 0.1·max(KL(q ‖ sg(p)), 1)`` = ``0.6·[(5/6)·… + (1/6)·…]``,
#: with the 1-nat floor on the batch mean (DreamerV3 floors each step's KL); DBD's default otherwise.
DREAMERV3_KL: dict[str, Any] = dict(kl_coef=0.6, kl_balance=5 / 6, kl_free_nats=1.0)
#: name -> (algorithm class, keyword arguments); every other argument is the class default at run time.
MODELS: dict[str, tuple[type[DBD], dict[str, Any]]] = {
    "dreamer": (Dreamer, {}),  # reconstruction, no bisimulation
    "dbd": (DBD, {}),  # DBD's defaults
    "dbd-paper": (DBD, PAPER_EQ3),
    "hybrid": (Dreamer, {"bisim_coef": 0.5}),  # reconstruction plus DBD's default bisimulation term
    "reward-only": (DBD, {"bisim_coef": 0.0}),  # decoder-free, no bisimulation
    # Candidates for DBD's default formulation:
    "dbd-mean": (DBD, MEAN_LATENT),
    "dbd-dbc": (DBD, DBC_RELEASED),
    "dbd-v3kl": (DBD, DREAMERV3_KL),
}
#: Metrics in the README table and the bar figure, with the direction that is better.
TABLE_METRICS = {
    "invariance_ratio": "lower",
    "state_sensitivity": "higher",
    "untrained_state_sensitivity": "reference",
    "trajectory_invariance_ratio": "lower",
    "probe_r2_transfer": "higher",
    "probe_r2_train_video": "higher",
    "reward_error_heldout": "lower",
    "order_distance": "lower",
    "rank_correlation": "higher",
    "open_loop_reward_error_5": "lower",
    "open_loop_reward_error_15": "lower",
    "prior_kl": "lower",
    "kl_below_floor": "lower",
}
#: Sizes of the full run: one env, five models, three seeds within 60 minutes on the 2-core machine (``--time-steps``
#: measures the step, evaluation and collection times at these sizes and prints the estimate).
FULL = dict(
    train_steps=3000,
    eval_steps=1000,
    gradient_steps=800,
    batch_size=16,
    sequence_length=16,
    deter_size=128,
    stoch_size=24,
    hidden_size=128,
    cnn_depth=16,
    rank_samples=300,
    scatter_pairs=1000,
    scatter_horizon=30,
)
#: Sizes of ``--quick``: seconds, for the test of this script.
QUICK = dict(
    train_steps=40,
    eval_steps=30,
    gradient_steps=2,
    batch_size=2,
    sequence_length=8,
    deter_size=16,
    stoch_size=4,
    hidden_size=16,
    cnn_depth=4,
    rank_samples=20,
    scatter_pairs=50,
    scatter_horizon=5,
)
SIZE_HELP = {
    "train_steps": "entries of the dataset the world models are fitted on",
    "eval_steps": "entries of the held-out trajectory that is scored",
    "gradient_steps": "world-model updates per model and seed",
    "batch_size": "windows per update",
    "sequence_length": "length of each window",
    "deter_size": "width of the RSSM's deterministic state h",
    "stoch_size": "width of the stochastic state s",
    "hidden_size": "width of the RSSM's and heads' hidden layers",
    "cnn_depth": "channels of the first encoder (and last decoder) layer",
    "rank_samples": "held-out steps scored by order_distance and rank_correlation",
    "scatter_pairs": "pairs of held-out steps in the scatter figure",
    "scatter_horizon": "rewards after each step summed into the scatter's bisimulation distance",
}
EVAL_SEED_OFFSET = 1000  # the held-out trajectory of seed s is collected with seed s + 1000


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    parser.add_argument("--env", nargs="+", default=["cartpole-swingup"], help="tasks, 'domain-task'")
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS), help="models of MODELS")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="seeds (dataset, network, sampling)")
    parser.add_argument("--out", type=pathlib.Path, required=True, help="output folder")
    parser.add_argument("--quick", action="store_true", help="tiny networks and datasets (seconds; for the test)")
    parser.add_argument(
        "--fresh", action="store_true", help="replace OUT/results.json instead of merging this run's envs and models into it"
    )
    parser.add_argument("--time-steps", type=int, default=0, help="only time N gradient steps per model and estimate")
    parser.add_argument("--action-repeat", type=int, default=8, help="environment steps per agent step (8)")
    parser.add_argument("--size", type=int, default=64, help="image height and width (64)")
    parser.add_argument("--device", default="cpu", help="torch device (cpu)")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch intra-op threads (default: torch's). On the shared 2-core machine with other work running, an "
        "update took 5 s with 2 threads and 0.3 s with 1",
    )
    for name, value in FULL.items():
        flag = "--" + name.replace("_", "-")
        parser.add_argument(flag, type=int, default=None, help=f"{SIZE_HELP[name]} ({value}; {QUICK[name]} with --quick)")
    args = parser.parse_args(argv)
    sizes = QUICK if args.quick else FULL
    for name, value in sizes.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.threads is not None and args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    for env_id in args.env:
        try:
            parse_env_id(env_id)
        except ValueError as error:
            parser.error(f"--env: {error}")
    if args.train_steps < args.sequence_length:
        parser.error(f"--train-steps ({args.train_steps}) must be at least --sequence-length ({args.sequence_length})")
    return args


def model_kwargs(args: argparse.Namespace, seed: int) -> dict[str, Any]:
    """Keyword arguments shared by every model: the sizes of ``args`` and the seed."""
    policy_kwargs = dict(
        deter_size=args.deter_size,
        stoch_size=args.stoch_size,
        rssm_hidden_size=args.hidden_size,
        hidden_size=args.hidden_size,
        cnn_depth=args.cnn_depth,
    )
    return dict(
        batch_size=args.batch_size,
        sequence_length=args.sequence_length,
        buffer_size=args.sequence_length,  # the algorithm's own buffer is never filled
        policy_kwargs=policy_kwargs,
        channels_last=True,  # a speed option: the same values, a faster convolution layout
        seed=seed,
        device=args.device,
    )


def make_model(name: str, env, args: argparse.Namespace, seed: int) -> DBD:
    algorithm, kwargs = MODELS[name]
    return algorithm("CnnPolicy", env, **{**model_kwargs(args, seed), **kwargs})


def dataset(args: argparse.Namespace, env_id: str, n_steps: int, seed: int) -> PairedDataset:
    """The paired dataset of ``env_id`` and ``seed``, from ``OUT/datasets`` when it was collected before."""
    path = args.out / "datasets" / f"{env_id}-ar{args.action_repeat}-size{args.size}-n{n_steps}-seed{seed}.npz"
    if path.is_file():
        return PairedDataset.load(path)
    paired = collect_paired(env_id, n_steps, seed=seed, action_repeat=args.action_repeat, size=args.size)
    paired.save(path)
    return paired


def make_env(env_id: str, args: argparse.Namespace):
    from sb3_dbd.envs import make_dmc_env

    domain, task = parse_env_id(env_id)
    return make_dmc_env(domain, task, distractor="video", action_repeat=args.action_repeat, size=args.size)


def check_rewards_vary(paired: PairedDataset, option: str) -> None:
    """
    :raises SystemExit: If every reward of ``paired`` is the same (a sparse task on a short trajectory), so that the
        reward errors relative to their spread are undefined; say which ``option`` makes it longer.
    """
    if np.ptp(paired.rewards[~paired.is_first]) == 0:
        raise SystemExit(
            f"benchmark_representation.py: error: every reward of the {len(paired)}-entry {paired.env_id} trajectory of "
            f"seed {paired.seed} is {paired.rewards[-1]:g}, so no reward error can be scored: collect more entries "
            f"({option})"
        )


def run_one(name: str, env, fit: PairedDataset, heldout: PairedDataset, args: argparse.Namespace, seed: int) -> dict:
    """Fit one model on ``fit`` and score it on ``heldout``, before and after: metric name -> value, and the scatter."""
    model = make_model(name, env, args, seed)
    untrained = evaluate_representation(model, fit, heldout, n_rank_samples=args.rank_samples, seed=seed)
    start = time.perf_counter()
    history = fit_world_model(model, fit, args.gradient_steps, progress_bar=not args.quick)
    fit_seconds = time.perf_counter() - start
    metrics = evaluate_representation(model, fit, heldout, n_rank_samples=args.rank_samples, seed=seed)
    for key in ("state_sensitivity", "invariance_ratio", "trajectory_state_sensitivity", "trajectory_invariance_ratio"):
        metrics[f"untrained_{key}"] = untrained[key]
    tail = max(1, args.gradient_steps // 10)
    metrics.update({f"final_{key}": float(np.mean(values[-tail:])) for key, values in history.items()})
    metrics["kl_below_floor"] = float(np.mean(history["kl_below_floor"]))  # the updates whose prior got no KL gradient
    metrics["seconds_per_step"] = fit_seconds / args.gradient_steps
    latent, bisim = bisimulation_scatter(
        model, heldout, n_pairs=args.scatter_pairs, horizon=min(args.scatter_horizon, len(heldout) - 2), seed=seed
    )
    return {"metrics": metrics, "scatter": (latent, bisim)}


def summarise(values: list[float]) -> dict[str, Any]:
    array = np.asarray(values, dtype=np.float64)
    std = float(array.std(ddof=1)) if len(array) > 1 else 0.0
    return {"mean": float(array.mean()), "std": std, "values": [float(v) for v in array]}


def write_readme(
    path: pathlib.Path, results: dict, config: dict, runs: list[dict] | None = None, provenance: dict | None = None
) -> None:
    runs = runs or [config]
    lines = ["# Representation benchmark", "", "Runs, in order (a later run replaces the models it ran):", ""]
    lines += [f"{i}. `{run['command']}` (commit {run.get('commit', 'not recorded')})" for i, run in enumerate(runs)]
    lines.append("")
    lines += [
        f"Datasets of {config['train_steps']} entries (fit) and {config['eval_steps']} (scored) at action repeat "
        f"{config['action_repeat']}; {config['gradient_steps']} world-model updates of batch {config['batch_size']} × "
        f"{config['sequence_length']}; seeds {config['seeds']}; mean ± std over seeds. Machine: {config['machine']}.",
        "",
    ]
    for env_id, models in results.items():
        lines += [f"## {env_id}", "", "| model | run | " + " | ".join(TABLE_METRICS) + " |"]
        lines.append("|---" * (len(TABLE_METRICS) + 2) + "|")
        for name, metrics in models.items():
            cells = [f"{metrics[m]['mean']:.3g} ± {metrics[m]['std']:.2g}" if m in metrics else "–" for m in TABLE_METRICS]
            run = (provenance or {}).get(env_id, {}).get(name, len(runs) - 1)
            lines.append(f"| {name} | {run} | " + " | ".join(cells) + " |")
        better = ", ".join(f"{m}: {d}" for m, d in TABLE_METRICS.items())
        lines += [
            "",
            f"Better is: {better}. –: not measured by the row's run.",
            "",
            f"![metrics]({env_id}-metrics.png)",
            f"![scatter]({env_id}-scatter.png)",
        ]
        lines.append("")
    path.write_text("\n".join(lines))


def plot_metrics(path: pathlib.Path, env_id: str, models: dict) -> None:
    names = list(models)
    columns = 4
    rows = -(-len(TABLE_METRICS) // columns)
    figure = Figure(figsize=(3.2 * columns, 2.6 * rows), layout="constrained")
    axes = figure.subplots(rows, columns).flat
    for axis in axes[len(TABLE_METRICS) :]:
        axis.set_visible(False)
    for axis, metric in zip(axes, TABLE_METRICS, strict=False):
        missing = {"mean": np.nan, "std": 0.0}  # a row whose run did not measure the metric: no bar
        means = [models[n].get(metric, missing)["mean"] for n in names]
        stds = [models[n].get(metric, missing)["std"] for n in names]
        axis.bar(range(len(names)), means, yerr=stds, color=[f"C{i}" for i in range(len(names))], capsize=3)
        axis.set_xticks(range(len(names)), names, rotation=30, fontsize=7)
        axis.set_title(f"{metric} ({TABLE_METRICS[metric]})", fontsize=8)
    figure.suptitle(f"{env_id}: metrics on held-out videos (mean ± std over seeds)")
    figure.savefig(path, dpi=110)


def plot_scatter(path: pathlib.Path, env_id: str, scatters: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    figure = Figure(figsize=(3.0 * len(scatters), 3.0), layout="constrained")
    axes = np.atleast_1d(figure.subplots(1, len(scatters)))
    for axis, (name, (latent, bisim)) in zip(axes, scatters.items(), strict=True):
        axis.scatter(bisim, latent, s=3, alpha=0.4)
        axis.set_title(name, fontsize=9)
        axis.set_xlabel("bisimulation distance (on data)", fontsize=8)
    axes[0].set_ylabel("latent L1 distance (held-out video)", fontsize=8)
    figure.suptitle(f"{env_id}: pairs of held-out steps")
    figure.savefig(path, dpi=110)


def machine() -> str:
    return f"{cpu_description()}, {th.get_num_threads()} torch threads, {load_average()}"


class Clock:
    """Wall-clock and process CPU seconds of a block (CPU time counts every thread of this process)."""

    def __enter__(self) -> Clock:
        self._wall, self._cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc_info) -> None:
        self.wall, self.cpu = time.perf_counter() - self._wall, time.process_time() - self._cpu


def time_models(args: argparse.Namespace) -> dict:
    """
    Seconds per gradient step, per evaluation and per collected entry, and the estimated full-run time.

    The models take turns, one update each per round, and the fastest of the ``--time-steps`` rounds is the figure
    (the least disturbed by other work on a shared machine). Each is measured as wall-clock time (what the run takes
    on the machine as loaded now) and as process CPU time summed over torch's threads (the work itself, whatever
    the load; with both cores to itself the run takes about half of it on the 2-core machine).
    """
    env_id = args.env[0]
    n_collect = max(args.sequence_length * 2, min(args.train_steps, 200))
    with Clock() as clock:
        fit = collect_paired(env_id, n_collect, seed=0, action_repeat=args.action_repeat, size=args.size)
    timing: dict[str, Any] = {"collection_per_entry": {"wall": clock.wall / n_collect, "cpu": clock.cpu / n_collect}}
    timing["models"] = {}
    env = make_env(env_id, args)
    models = {name: make_model(name, env, args, seed=0) for name in args.models}
    buffer = model_buffer(next(iter(models.values())), fit, TRAINING_VIEWS, args.sequence_length)
    steps: dict[str, list[Clock]] = {name: [] for name in models}
    for round_ in range(args.time_steps + 1):  # the models take turns; round 0 is a warm-up
        for name, model in models.items():
            with Clock() as clock:
                model._world_model_step(buffer.sample(args.batch_size))
            if round_ > 0:
                steps[name].append(clock)
    scale = (args.train_steps + args.eval_steps) / (2 * n_collect)  # the evaluation filters both datasets
    for name, model in models.items():
        with Clock() as evaluation:
            evaluate_representation(model, fit, fit, n_rank_samples=args.rank_samples)
        step = {kind: min(getattr(clock, kind) for clock in steps[name]) for kind in ("wall", "cpu")}
        timing["models"][name] = {
            "step": step,
            "step_median": {kind: float(np.median([getattr(c, kind) for c in steps[name]])) for kind in ("wall", "cpu")},
            "evaluation": {"wall": evaluation.wall * scale, "cpu": evaluation.cpu * scale},
        }
        print(
            f"{name:12s} step {step['wall']:6.3f} s wall, {step['cpu']:6.3f} s CPU (fastest of {args.time_steps}; "
            f"median {timing['models'][name]['step_median']['wall']:.3f} s wall); "
            f"evaluation ≈ {evaluation.wall * scale:5.1f} s wall, {evaluation.cpu * scale:5.1f} s CPU",
            flush=True,
        )
    collection = {
        kind: timing["collection_per_entry"][kind] * (args.train_steps + args.eval_steps) for kind in ("wall", "cpu")
    }
    for key, step_key in (("estimated_seconds_per_env", "step"), ("estimated_seconds_per_env_median", "step_median")):
        timing[key] = {}
        for kind in ("wall", "cpu"):
            per_seed = sum(
                2 * m["evaluation"][kind] + args.gradient_steps * m[step_key][kind] for m in timing["models"].values()
            )
            timing[key][kind] = len(args.seeds) * (per_seed + collection[kind])
    timing["machine"] = machine()
    estimate, median = timing["estimated_seconds_per_env"], timing["estimated_seconds_per_env_median"]
    print(
        f"collection {timing['collection_per_entry']['wall'] * 1e3:.1f} ms/entry wall; estimated full run per env "
        f"({len(args.models)} models, {len(args.seeds)} seeds, {args.gradient_steps} steps): {estimate['wall'] / 60:.1f} "
        f"min from the fastest steps ({median['wall'] / 60:.1f} min from the median steps) at this load, "
        f"{estimate['cpu'] / 60:.1f} min of CPU time (all threads) [{timing['machine']}]"
    )
    return timing


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.threads is not None:
        th.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.time_steps:
        timing = time_models(args)
        (args.out / "timing.json").write_text(json.dumps({"args": _config(args, argv), **timing}, indent=2))
        return
    commit = git_commit()  # of the code that runs, before this run's own results change the work tree
    results: dict[str, dict[str, dict]] = {}
    for env_id in args.env:
        env = make_env(env_id, args)
        per_model: dict[str, list[dict[str, float]]] = {name: [] for name in args.models}
        scatters: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for seed in args.seeds:
            fit = dataset(args, env_id, args.train_steps, seed)
            heldout = dataset(args, env_id, args.eval_steps, seed + EVAL_SEED_OFFSET)
            for paired, option in ((fit, "--train-steps"), (heldout, "--eval-steps")):
                check_rewards_vary(paired, option)
            for name in args.models:
                run = run_one(name, env, fit, heldout, args, seed)
                per_model[name].append(run["metrics"])
                scatters.setdefault(name, run["scatter"])
                metrics = run["metrics"]
                print(
                    f"{env_id} {name} seed {seed}: invariance {metrics['invariance_ratio']:.3f}, probe transfer "
                    f"{metrics['probe_r2_transfer']:.3f}, {metrics['seconds_per_step']:.3f} s/step",
                    flush=True,
                )
        env.close()
        results[env_id] = {
            name: {key: summarise([run[key] for run in runs]) for key in runs[0]} for name, runs in per_model.items()
        }
    config = {**_config(args, argv), "commit": commit}
    with exclusive(args.out / ".results.lock"):  # runs of other envs into the same OUT may end at the same time
        results, runs, provenance = merge_results(args.out / "results.json", results, config, fresh=args.fresh)
        for env_id in args.env:
            plot_metrics(args.out / f"{env_id}-metrics.png", env_id, results[env_id])
            merged = save_scatters(args.out / f"{env_id}-scatter.npz", scatters, fresh=args.fresh)
            plot_scatter(args.out / f"{env_id}-scatter.png", env_id, merged)
        output = {"config": config, "runs": runs, "provenance": provenance, "results": results}
        (args.out / "results.json").write_text(json.dumps(output, indent=2))
        write_readme(args.out / "README.md", results, config, runs, provenance)
    print(f"Wrote {args.out / 'results.json'} and {args.out / 'README.md'}")


@contextlib.contextmanager
def exclusive(path: pathlib.Path) -> Iterator[None]:
    """Hold an exclusive lock on ``path`` (created if missing) for the block: one process at a time merges and writes."""
    with open(path, "a") as file:
        fcntl.flock(file, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(file, fcntl.LOCK_UN)


#: Settings that must agree for the results of two runs to sit in one table.
COMPARABLE = ("train_steps", "eval_steps", "gradient_steps", "batch_size", "sequence_length", "action_repeat", "size", "seeds")


def merge_results(path: pathlib.Path, results: dict, config: dict, fresh: bool = False) -> tuple[dict, list[dict], dict]:
    """
    This run's results merged into those of ``path`` (an earlier ``results.json``): its envs and models replace the
    earlier ones, the rest is kept, models in the order of :data:`MODELS`. With ``fresh`` (or no file) this run's alone.

    :return: The merged results, the configs of the runs they come from (this one last) and the provenance: env ->
        model -> index of the run its numbers come from.
    :raises SystemExit: If the earlier run used other sizes or seeds (``--fresh`` starts a new file).
    """
    if fresh or not path.exists():
        return results, [config], {env_id: dict.fromkeys(models, 0) for env_id, models in results.items()}
    earlier = json.loads(path.read_text())
    runs = earlier.get("runs", [earlier["config"]])
    provenance = earlier.get("provenance", {})
    for env_id, models in earlier["results"].items():  # files without provenance: the last run of the env
        last = max((i for i, run in enumerate(runs) if env_id in run.get("env", [])), default=0)
        provenance[env_id] = {name: provenance.get(env_id, {}).get(name, last) for name in models}
    differing = [key for key in COMPARABLE if runs[-1].get(key) != config.get(key)]
    if differing:
        raise SystemExit(
            f"{path} holds results of a run with other {', '.join(differing)} "
            f"({', '.join(f'{key}={runs[-1].get(key)!r}' for key in differing)}): merging them into one table would "
            "compare unlike runs. Pass --fresh to replace the file, or another --out."
        )
    merged = earlier["results"]
    for env_id, models in results.items():
        combined = {**merged.get(env_id, {}), **models}
        merged[env_id] = {name: combined[name] for name in sorted(combined, key=_model_order)}
        provenance[env_id] = {name: (len(runs) if name in models else provenance[env_id][name]) for name in merged[env_id]}
    return merged, [*runs, config], provenance


def _model_order(name: str) -> int:
    return list(MODELS).index(name) if name in MODELS else len(MODELS)


def save_scatters(path: pathlib.Path, scatters: dict[str, tuple[np.ndarray, np.ndarray]], fresh: bool) -> dict:
    """This run's scatter points merged into those saved at ``path`` (``.npz``), saved back; model -> (latent, bisim)."""
    merged: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if path.exists() and not fresh:
        with np.load(path) as saved:
            merged = {key.removeprefix("latent/"): (saved[key], saved["bisim/" + key.removeprefix("latent/")])
                      for key in saved.files if key.startswith("latent/")}  # fmt: skip
    merged.update(scatters)
    merged = {name: merged[name] for name in sorted(merged, key=_model_order)}
    arrays = {f"{kind}/{name}": pair[i] for name, pair in merged.items() for i, kind in enumerate(("latent", "bisim"))}
    np.savez_compressed(path, **arrays)
    return merged


def _config(args: argparse.Namespace, argv: list[str] | None) -> dict[str, Any]:
    config = {key: (str(value) if isinstance(value, pathlib.Path) else value) for key, value in vars(args).items()}
    config["models"] = {name: {"class": MODELS[name][0].__name__, **MODELS[name][1]} for name in args.models}
    config["command"] = " ".join(["python", "scripts/benchmark_representation.py", *(sys.argv[1:] if argv is None else argv)])
    config["machine"] = machine()
    config["commit"] = git_commit()
    return config


if __name__ == "__main__":
    main()
