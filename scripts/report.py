"""Write ``report.md`` and PNG figures from a folder of finished (or running) training runs.

Usage::

    python scripts/report.py RUNS_ROOT [--out OUTDIR]

A run is any directory below ``RUNS_ROOT`` (at any depth) that contains a ``run.json``::

    <run dir>/
      run.json                 {"algo": "dbd", "env_id": "...", "seed": 0, optional "action_repeat", "scale", ...}
      progress.csv             SB3 CSV logger output (time/total_timesteps, rollout/..., train/..., eval/...)
      evaluations.npz          optional, SB3 EvalCallback format, training distractors
      heldout_evaluations.npz  optional, same format, held-out distractors
      latents.npz              optional, arrays "latents" (N, D) and "states" (N, S)

Nothing is re-run: every number comes from what training logged. With rliable installed (the ``report`` extra), the
report also gives each algo's interquartile mean of the final held-out return over every env and seed, with its
stratified-bootstrap 95% interval, and draws rliable's interval plot and performance profile
(``iqm_intervals.png``, ``performance_profile.png``). Runs are grouped by ``(algo, env_id)``;
curves show the mean over seeds with a min-max band, against agent steps (``time/total_timesteps``).
Missing files or columns only drop the matching figure or table cell, with a note in the report.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

sys.path.insert(0, str(Path(__file__).resolve().parent))  # rliable_scores beside this script
import rliable_scores

try:
    from sb3_dbd.curves import Curve, aggregate_seeds
    from sb3_dbd.metrics import linear_probe_r2, order_distance, rank_correlation
except ImportError:  # running from a checkout without the package installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from sb3_dbd.curves import Curve, aggregate_seeds
    from sb3_dbd.metrics import linear_probe_r2, order_distance, rank_correlation

matplotlib.use("Agg")  # figures are only written to files

STEP_COLUMN = "time/total_timesteps"
MAX_LATENT_POINTS = 400  # samples drawn from latents.npz for the distance picture (all pairs are shown)
DPI = 100


@dataclass(frozen=True)
class Metric:
    """One logged quantity: a ``progress.csv`` column, optionally with an ``.npz`` fallback."""

    column: str
    label: str
    npz: str | None = None  # attribute of Run holding an EvalCallback-format fallback
    log_y: bool = False


HELDOUT_RETURN = Metric("eval/heldout/mean_reward", "Held-out distractors: eval return", "heldout_evaluations")
TRAIN_RETURN = Metric("eval/mean_reward", "Training distractors: eval return", "evaluations")
ROLLOUT_RETURN = Metric("rollout/ep_rew_mean", "Training episodes: return (rollout/ep_rew_mean)")
HELDOUT_DISCOUNTED = Metric("eval/heldout/mean_discounted_reward", "Held-out distractors: discounted return")
REWARD_LOSS = Metric("train/reward_loss", "Reward loss")
KL_LOSS = Metric("train/kl_loss", "KL (dynamics) loss, log scale", log_y=True)
WORLD_MODEL_LOSS = Metric("train/world_model_loss", "World-model loss")
BISIM_LOSS = Metric("train/bisim_loss", "Bisimulation loss")
RECONSTRUCTION_LOSS = Metric("train/reconstruction_loss", "Reconstruction loss")
RANK_CORRELATION = Metric("eval/heldout/rank_correlation", "Rank correlation of distances (higher is better)")
ORDER_DISTANCE = Metric("eval/heldout/order_distance", "Order distance (lower is better)")
LINEAR_PROBE = Metric("eval/heldout/linear_probe_r2", "Linear probe R² (higher is better)")


@dataclass(frozen=True)
class FigureSpec:
    name: str
    title: str
    metrics: tuple[Metric, ...]


CURVE_FIGURES = (
    FigureSpec("returns", "Episode return", (HELDOUT_RETURN, TRAIN_RETURN, ROLLOUT_RETURN, HELDOUT_DISCOUNTED)),
    FigureSpec("model_losses", "Reward and KL losses (cf. paper Fig. 3a/b)", (REWARD_LOSS, KL_LOSS)),
    FigureSpec("other_losses", "Other training losses", (WORLD_MODEL_LOSS, BISIM_LOSS, RECONSTRUCTION_LOSS)),
    FigureSpec(
        "representation",
        "Representation metrics on held-out distractors (cf. paper Fig. 3c)",
        (RANK_CORRELATION, ORDER_DISTANCE, LINEAR_PROBE),
    ),
)

# (metric, column header) of the final-results table
TABLE_COLUMNS = (
    (HELDOUT_RETURN, "Held-out return"),
    (HELDOUT_DISCOUNTED, "Held-out disc. return"),
    (TRAIN_RETURN, "Train-distr. return"),
    (REWARD_LOSS, "Reward loss"),
    (KL_LOSS, "KL loss"),
    (RANK_CORRELATION, "Rank corr."),
    (ORDER_DISTANCE, "Order dist."),
    (LINEAR_PROBE, "Probe R²"),
)

CURVE_CAPTION = (
    "Line: mean over seeds; shaded band: min-max over seeds (where seeds logged at different steps, each is "
    "linearly interpolated onto the steps they share). x axis: agent steps (`time/total_timesteps`)."
)


@dataclass
class Run:
    path: Path
    algo: str
    env_id: str
    seed: object
    meta: dict
    progress: pd.DataFrame | None = None
    evaluations: Curve | None = None
    heldout_evaluations: Curve | None = None
    latents: tuple[np.ndarray, np.ndarray] | None = None
    files: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------------------------- loading


def _read_progress(path: Path, notes: list[str]) -> pd.DataFrame | None:
    try:
        frame = pd.read_csv(path)
    except (pd.errors.EmptyDataError, pd.errors.ParserError, OSError, UnicodeDecodeError) as error:
        notes.append(f"`{path}` could not be read ({type(error).__name__}: {error}); its curves are skipped.")
        return None
    return frame.apply(pd.to_numeric, errors="coerce")


def _read_evaluations(path: Path, notes: list[str]) -> Curve | None:
    """Mean return per evaluation from an EvalCallback ``.npz``: ``(timesteps, results.mean(axis=1))``."""
    try:
        with np.load(path) as data:
            timesteps = np.asarray(data["timesteps"], dtype=np.float64).reshape(-1)
            results = np.asarray(data["results"], dtype=np.float64)
    except (OSError, KeyError, ValueError) as error:
        notes.append(f"`{path}` could not be read ({type(error).__name__}: {error}); it is ignored.")
        return None
    results = results.reshape(len(results), -1) if results.size else results.reshape(0, 1)
    if len(results) != len(timesteps) or len(timesteps) == 0:
        notes.append(f"`{path}` has {len(timesteps)} timesteps but {len(results)} result rows; it is ignored.")
        return None
    return timesteps, results.mean(axis=1)


def _read_latents(path: Path, notes: list[str]) -> tuple[np.ndarray, np.ndarray] | None:
    try:
        with np.load(path) as data:
            latents, states = np.asarray(data["latents"]), np.asarray(data["states"])
    except (OSError, KeyError, ValueError) as error:
        notes.append(f"`{path}` could not be read ({type(error).__name__}: {error}); it is ignored.")
        return None
    if latents.ndim != 2 or states.ndim != 2 or len(latents) != len(states) or len(latents) < 3:
        notes.append(
            f"`{path}` needs 'latents' (N, D) and 'states' (N, S) with the same N >= 3, "
            f"got {latents.shape} and {states.shape}; it is ignored."
        )
        return None
    return latents, states


def _read_run_json(path: Path, notes: list[str]) -> dict | None:
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        notes.append(f"`{path}` is not valid JSON ({error}); the run is skipped.")
        return None
    if not isinstance(meta, dict) or not all(isinstance(meta.get(key), str) for key in ("algo", "env_id")):
        notes.append(f"`{path}` lacks the string keys 'algo' and 'env_id'; the run is skipped.")
        return None
    return meta


def load_run(run_json: Path, notes: list[str]) -> Run | None:
    """Read one run directory; missing optional files stay ``None``."""
    meta = _read_run_json(run_json, notes)
    if meta is None:
        return None
    directory = run_json.parent
    run = Run(path=directory, algo=meta["algo"], env_id=meta["env_id"], seed=meta.get("seed"), meta=meta)
    readers = {
        "progress.csv": ("progress", _read_progress),
        "evaluations.npz": ("evaluations", _read_evaluations),
        "heldout_evaluations.npz": ("heldout_evaluations", _read_evaluations),
        "latents.npz": ("latents", _read_latents),
    }
    for filename, (attribute, reader) in readers.items():
        if (directory / filename).is_file():
            setattr(run, attribute, reader(directory / filename, notes))
            run.files.append(filename)
    if run.progress is None and run.evaluations is None and run.heldout_evaluations is None:
        notes.append(f"Run `{directory}` has no readable progress.csv or evaluation files.")
    return run


def find_runs(root: Path, notes: list[str]) -> list[Run]:
    """All runs below ``root``: every directory holding a ``run.json``, at any depth."""
    runs = [load_run(path, notes) for path in sorted(root.rglob("run.json"))]
    return [run for run in runs if run is not None]


def _seed_key(seed: object) -> tuple:
    return (0, seed, "") if isinstance(seed, int | float) else (1, 0, str(seed))


def group_runs(runs: Sequence[Run]) -> dict[tuple[str, str], list[Run]]:
    """Runs grouped by ``(algo, env_id)``, groups sorted by env then algo, runs sorted by seed."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for run in runs:
        groups.setdefault((run.algo, run.env_id), []).append(run)
    ordered = sorted(groups, key=lambda key: (key[1], key[0]))
    return {key: sorted(groups[key], key=lambda run: _seed_key(run.seed)) for key in ordered}


# --------------------------------------------------------------------------------------------- curves


def _csv_curve(progress: pd.DataFrame | None, column: str) -> Curve | None:
    if progress is None or column not in progress or STEP_COLUMN not in progress:
        return None
    rows = progress[[STEP_COLUMN, column]].dropna()
    if rows.empty:
        return None
    rows = rows.groupby(STEP_COLUMN, sort=True).last()  # one value per step: the last logged
    return rows.index.to_numpy(dtype=np.float64), rows[column].to_numpy(dtype=np.float64)


def run_curve(run: Run, metric: Metric) -> Curve | None:
    """``(steps, values)`` of one metric in one run: the CSV column, else the ``.npz`` fallback."""
    curve = _csv_curve(run.progress, metric.column)
    if curve is None and metric.npz is not None:
        curve = getattr(run, metric.npz)
    return curve


def final_value(run: Run, metric: Metric) -> float | None:
    curve = run_curve(run, metric)
    return None if curve is None else float(curve[1][-1])


def final_step(run: Run) -> float | None:
    """Last agent step a run logged (progress.csv, else the evaluation files)."""
    candidates = []
    if run.progress is not None and STEP_COLUMN in run.progress:
        candidates.append(run.progress[STEP_COLUMN].max())
    candidates += [curve[0].max() for curve in (run.evaluations, run.heldout_evaluations) if curve is not None]
    candidates = [value for value in candidates if np.isfinite(value)]
    return max(candidates) if candidates else None


# --------------------------------------------------------------------------------------------- text helpers


def _fmt(value: float | None) -> str:
    if value is None or not np.isfinite(value):
        return "n/a"
    return f"{value:.4g}"


def _fmt_int(value: float) -> str:
    return f"{round(value):,}"


def _range_text(values: Sequence[float]) -> str:
    low, high = min(values), max(values)
    return _fmt_int(low) if low == high else f"{_fmt_int(low)}-{_fmt_int(high)}"


def steps_text(runs: Sequence[Run]) -> str:
    """E.g. ``"10,000 agent steps (20,000 frames at action repeat 2)"``."""
    steps = [step for step in map(final_step, runs) if step is not None]
    if not steps:
        return "no logged steps"
    text = f"{_range_text(steps)} agent steps"
    repeats = [run.meta.get("action_repeat") for run in runs]
    if all(isinstance(repeat, int | float) for repeat in repeats):
        frames = [step * repeat for run, repeat in zip(runs, repeats, strict=True) if (step := final_step(run)) is not None]
        repeat_text = f" at action repeat {_fmt_int(repeats[0])}" if len(set(repeats)) == 1 else ""
        text += f" ({_range_text(frames)} frames{repeat_text})"
    return text


def scale_text(runs: Sequence[Run]) -> str:
    scales = sorted({str(run.meta["scale"]) for run in runs if run.meta.get("scale") is not None})
    scale = "scale: " + (" / ".join(scales) if scales else "not given in run.json")
    return f"{scale}; {steps_text(runs)}"


def _seed_list(runs: Sequence[Run]) -> str:
    return ", ".join(str(run.seed) for run in runs)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-").lower() or "env"


def _common_action_repeat(runs: Sequence[Run]) -> float | None:
    repeats = {run.meta.get("action_repeat") for run in runs}
    repeat = repeats.pop() if len(repeats) == 1 else None
    return repeat if isinstance(repeat, int | float) and repeat > 0 else None


# --------------------------------------------------------------------------------------------- figures


def _colours(groups: dict[tuple[str, str], list[Run]]) -> dict[str, str]:
    algos = sorted({algo for algo, _ in groups})
    return {algo: f"C{index % 10}" for index, algo in enumerate(algos)}


def _new_figure(n_panels: int, title: str) -> tuple[Figure, list]:
    ncols = n_panels if n_panels <= 3 else 2
    nrows = -(-n_panels // ncols)
    figure = Figure(figsize=(5.0 * ncols, 3.8 * nrows + 0.6), dpi=DPI, layout="constrained")
    axes = figure.subplots(nrows, ncols, squeeze=False).ravel().tolist()
    for extra in axes[n_panels:]:
        extra.set_visible(False)
    # Wrap each line of the title to the figure's width (about 10 characters per inch at the default font size).
    width = int(10 * 5.0 * ncols)
    figure.suptitle("\n".join(textwrap.fill(line, width) for line in title.split("\n")))
    return figure, axes[:n_panels]


def _plot_metric(ax, metric: Metric, groups: dict, colours: dict[str, str], action_repeat: float | None) -> bool:
    """One panel: mean and min-max band per algorithm. Returns whether anything was drawn."""
    drawn = False
    for (algo, _), runs in groups.items():
        curves = [curve for curve in (run_curve(run, metric) for run in runs) if curve is not None]
        if not curves:
            continue
        steps, mean, low, high = aggregate_seeds(curves)
        label = f"{algo} ({len(curves)} seed{'s' * (len(curves) != 1)})"
        if len(steps) == 1:  # a line through one point draws nothing: a marker with the seeds' min-max range
            ax.errorbar(steps, mean, yerr=[mean - low, high - mean], fmt="o", capsize=4, color=colours[algo], label=label)
        else:
            ax.plot(steps, mean, color=colours[algo], label=label)
            ax.fill_between(steps, low, high, color=colours[algo], alpha=0.25, linewidth=0)
        drawn = True
    ax.set_title(metric.label, fontsize=10)
    ax.set_xlabel("agent steps")
    if action_repeat is not None:
        ax.secondary_xaxis("top", functions=(lambda x: x * action_repeat, lambda x: x / action_repeat)).set_xlabel("frames")
    if drawn:
        ax.legend(fontsize=8)
        if metric.log_y:
            ax.set_yscale("log")
    else:
        ax.text(0.5, 0.5, f"{metric.column}\nnot logged", ha="center", va="center", transform=ax.transAxes)
    return drawn


def plot_curve_figure(spec: FigureSpec, env_id: str, groups: dict, colours: dict, path: Path) -> bool:
    """Write one multi-panel curve figure for one environment; ``False`` (nothing written) if no data."""
    runs = [run for group in groups.values() for run in group]
    figure, axes = _new_figure(len(spec.metrics), f"{spec.title}: {env_id}\n{scale_text(runs)}")
    repeat = _common_action_repeat(runs)
    drawn = [_plot_metric(ax, metric, groups, colours, repeat) for ax, metric in zip(axes, spec.metrics, strict=True)]
    if any(drawn):
        figure.savefig(path)
    return any(drawn)


def _subsample(run: Run) -> tuple[np.ndarray, np.ndarray]:
    latents, states = run.latents
    if len(latents) > MAX_LATENT_POINTS:
        index = np.sort(np.random.default_rng(0).choice(len(latents), MAX_LATENT_POINTS, replace=False))
        latents, states = latents[index], states[index]
    return latents.astype(np.float64), states.astype(np.float64)


def _latent_panel(ax, algo: str, run: Run) -> None:
    from scipy.spatial.distance import pdist

    latents, states = _subsample(run)
    cells = ax.hexbin(pdist(states), pdist(latents), gridsize=40, mincnt=1, bins="log", cmap="viridis")
    ax.figure.colorbar(cells, ax=ax, label="pairs")
    try:
        summary = (
            f"rank corr. {_fmt(rank_correlation(latents, states))}\n"
            f"order dist. {_fmt(order_distance(latents, states))}\n"
            f"probe R² {_fmt(linear_probe_r2(latents, states))}"
        )
    except ValueError as error:
        summary = f"metrics unavailable: {error}"
    ax.text(0.02, 0.98, summary, ha="left", va="top", fontsize=8, transform=ax.transAxes, backgroundcolor="white")
    ax.set_title(f"{algo} (seed {run.seed}; {len(latents)} of {len(run.latents[0])} samples)", fontsize=10)
    ax.set_xlabel("ground-truth state distance")
    ax.set_ylabel("latent distance")


def plot_latent_figure(env_id: str, groups: dict, path: Path) -> list[str]:
    """Pairwise latent vs ground-truth distances, one panel per algorithm; returns the algorithms drawn."""
    chosen = {algo: next((run for run in runs if run.latents is not None), None) for (algo, _), runs in groups.items()}
    chosen = {algo: run for algo, run in chosen.items() if run is not None}
    if not chosen:
        return []
    runs = list(chosen.values())
    figure, axes = _new_figure(
        len(chosen), f"Latent vs ground-truth pairwise distances (cf. paper Fig. 2a): {env_id}\n{scale_text(runs)}"
    )
    for ax, (algo, run) in zip(axes, chosen.items(), strict=True):
        _latent_panel(ax, algo, run)
    figure.savefig(path)
    return list(chosen)


# --------------------------------------------------------------------------------------------- report text


def _spread_cell(values: Sequence[float], n_runs: int) -> str:
    """``"mean ± sample std"`` over seeds, plus how many seeds logged it when not all did."""
    if not values:
        return "n/a"
    mean = float(np.mean(values))
    cell = f"{_fmt(mean)} ± {_fmt(float(np.std(values, ddof=1)))}" if len(values) > 1 else _fmt(mean)
    return cell if len(values) == n_runs else f"{cell} ({len(values)}/{n_runs} seeds)"


def results_table(groups: dict[tuple[str, str], list[Run]]) -> list[str]:
    header = ["Algo", "Env", "Seeds", "Final steps (frames)"] + [title for _, title in TABLE_COLUMNS]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for (algo, env_id), runs in groups.items():
        cells = [algo, f"`{env_id}`", str(len(runs)), steps_text(runs).replace(" agent steps", "")]
        for metric, _ in TABLE_COLUMNS:
            values = [value for value in (final_value(run, metric) for run in runs) if value is not None]
            cells.append(_spread_cell(values, len(runs)))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _group_mean(runs: Sequence[Run], metric: Metric) -> float | None:
    values = [value for value in (final_value(run, metric) for run in runs) if value is not None]
    return float(np.mean(values)) if values else None


def paper_comparison_lines(groups: dict[tuple[str, str], list[Run]]) -> list[str]:
    """Final-loss ratios Dreamer / DBD next to the paper's (reward loss about 15% higher, KL about 10^4 larger)."""
    lines = []
    for env_id in sorted({env for _, env in groups}):
        if ("dbd", env_id) not in groups or ("dreamer", env_id) not in groups:
            continue
        parts = []
        for metric, paper in ((REWARD_LOSS, "about 1.15x"), (KL_LOSS, "about 10^4 x")):
            dbd, dreamer = _group_mean(groups["dbd", env_id], metric), _group_mean(groups["dreamer", env_id], metric)
            if dbd is None or dreamer is None or dbd <= 0 or dreamer <= 0:
                parts.append(f"{metric.column}: n/a")
                continue
            ratio = dreamer / dbd
            parts.append(f"{metric.column} dreamer / dbd = {_fmt(ratio)}x, 10^{np.log10(ratio):.2f} (paper: {paper})")
        lines.append(f"- `{env_id}` (means of the final values): " + "; ".join(parts) + ".")
    return ["## Comparison with the paper's Figure 3a/b", "", *lines, ""] if lines else []


def coverage_lines(root: Path, groups: dict[tuple[str, str], list[Run]]) -> list[str]:
    n_runs = sum(len(runs) for runs in groups.values())
    lines = [
        f"This report covers **{n_runs} runs** found under `{root}`, in {len(groups)} (algorithm, environment) groups:",
        "",
    ]
    for (algo, env_id), runs in groups.items():
        seeds = f"{len(runs)} seed{'s' * (len(runs) != 1)} ({_seed_list(runs)})"
        lines.append(f"- **{algo}** on `{env_id}`: {seeds}, {steps_text(runs)}; {scale_text(runs).split(';')[0]}.")
    lines += [
        "",
        "Table values are final values: the last value each run logged, then the mean over seeds ± the sample "
        "standard deviation over seeds (ddof=1; no ± with a single seed). A count such as (1/2 seeds) means only "
        "some seeds logged that quantity. With this few seeds the spread is only indicative.",
    ]
    return lines


def run_lines(root: Path, groups: dict[tuple[str, str], list[Run]]) -> list[str]:
    lines = ["| Run | Algo | Env | Seed | Final step | Files |", "|---|---|---|---|---|---|"]
    for runs in groups.values():
        for run in runs:
            step = final_step(run)
            relative = run.path.relative_to(root) if run.path.is_relative_to(root) else run.path
            files = ", ".join(run.files) or "none"
            cells = [
                f"`{relative}`",
                run.algo,
                f"`{run.env_id}`",
                str(run.seed),
                "n/a" if step is None else _fmt_int(step),
                files,
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


# --------------------------------------------------------------------------------------------- driver


def write_figures(groups: dict, out: Path, notes: list[str]) -> list[str]:
    """Write every figure; return the Markdown of the figures section."""
    colours = _colours(groups)
    lines = []
    for env_id in sorted({env for _, env in groups}):
        env_groups = {key: runs for key, runs in groups.items() if key[1] == env_id}
        lines += [f"### `{env_id}`", ""]
        for spec in CURVE_FIGURES:
            filename = f"{spec.name}_{_slug(env_id)}.png"
            if plot_curve_figure(spec, env_id, env_groups, colours, out / filename):
                lines += [f"![{spec.title}]({filename})", "", f"*{spec.title}.* {CURVE_CAPTION}", ""]
            else:
                notes.append(f"{spec.title} for `{env_id}`: none of {', '.join(m.column for m in spec.metrics)} was logged.")
        filename = f"latent_distances_{_slug(env_id)}.png"
        drawn = plot_latent_figure(env_id, env_groups, out / filename)
        if drawn:
            caption = (
                f"*Latent vs ground-truth pairwise distances*, from `latents.npz` of the lowest seed with one, per algorithm "
                f"({', '.join(drawn)}); colour: number of pairs (log). Up to {MAX_LATENT_POINTS} samples are drawn at random "
                "and all their pairs are shown; the metrics in each panel are computed on those samples."
            )
            lines += [f"![Latent distances]({filename})", "", caption, ""]
        missing = sorted({algo for algo, _ in env_groups} - set(drawn))
        if missing:
            notes.append(f"No readable latents.npz for {', '.join(missing)} on `{env_id}`: no latent-distance panel.")
    return lines


def final_heldout_scores(groups: dict[tuple[str, str], list[Run]]) -> tuple[dict[str, list[list[float]]], list[str]]:
    """
    Per algo, the final held-out return of each seed on each env where every algo has the same number of seeds with
    one, in rliable's layout (``scores[algo][env] = [seed returns]``), and those envs.
    """
    algos = sorted({algo for algo, _ in groups})
    per_env: dict[str, dict[str, list[float]]] = {}
    for (algo, env_id), runs in groups.items():
        values = [value for value in (final_value(run, HELDOUT_RETURN) for run in runs) if value is not None]
        per_env.setdefault(env_id, {})[algo] = values
    envs = [
        env for env, by_algo in sorted(per_env.items())
        if set(by_algo) == set(algos) and len({len(values) for values in by_algo.values()}) == 1 and by_algo[algos[0]]
    ]  # fmt: skip
    return {algo: [per_env[env][algo] for env in envs] for algo in algos}, envs


def aggregate_lines(groups: dict[tuple[str, str], list[Run]], out: Path, notes: list[str]) -> list[str]:
    """The rliable section: IQM of the final held-out return with its 95% CI per algo over every env, and figures."""
    scores, envs = final_heldout_scores(groups)
    if not envs:
        notes.append("No env where every algo logged a final held-out return for as many seeds: no IQM.")
        return []
    if not rliable_scores.available():
        notes.append(f"No IQM or performance profile: {rliable_scores.INSTALL_HINT}.")
        return []
    intervals = rliable_scores.iqm_intervals(scores)
    n_runs = len(scores[next(iter(scores))][0])
    lines = [
        "## Aggregate over envs (rliable)",
        "",
        f"Interquartile mean of the final held-out return over {n_runs} seed(s) × {len(envs)} env(s) "
        f"({', '.join(f'`{env}`' for env in envs)}), with its 95% stratified-bootstrap confidence interval "
        f"({rliable_scores.BOOTSTRAP_REPS} replications; Agarwal et al., NeurIPS 2021), beside the mean ± std over all "
        "those runs:",
        "",
        "| Algo | IQM | 95% CI | mean ± std |",
        "|---|---|---|---|",
    ]
    for algo, value in intervals.items():
        flat = np.concatenate([np.asarray(returns, dtype=float) for returns in scores[algo]])
        low, high = value["iqm_ci95"]
        lines.append(
            f"| {algo} | {_fmt(value['iqm'])} | [{_fmt(low)}, {_fmt(high)}] | {_fmt(flat.mean())} ± {_fmt(flat.std())} |"
        )
    rliable_scores.plot_intervals(intervals, out / "iqm_intervals.png")
    rliable_scores.plot_performance_profile(scores, out / "performance_profile.png")
    lines += [
        "",
        "![IQM and its 95% CI](iqm_intervals.png)",
        "",
        "![Performance profile](performance_profile.png)",
        "",
        "*Performance profile:* the fraction of runs whose final held-out return is above each return τ, with 95% CI bands.",
        "",
    ]
    return lines


def build_report(root: Path, out: Path, runs: Sequence[Run], notes: list[str]) -> str:
    groups = group_runs(runs)
    figure_lines = write_figures(groups, out, notes)
    lines = ["# Training report", "", *coverage_lines(root, groups), "", "## Final results", "", *results_table(groups)]
    lines += ["", *aggregate_lines(groups, out, notes)]
    lines += [*paper_comparison_lines(groups)]
    lines += ["## Figures", "", *(figure_lines or ["No figure could be drawn (see notes).", ""])]
    lines += ["## Runs", "", *run_lines(root, groups), ""]
    if notes:
        lines += ["## Notes", "", *(f"- {note}" for note in notes), ""]
    return "\n".join(lines)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs_root", type=Path, help="folder searched (recursively) for run directories holding run.json")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: RUNS_ROOT/report)")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (0 on success, 2 when there is nothing to report)."""
    args = parse_args(argv)
    root: Path = args.runs_root
    if not root.is_dir():
        print(f"error: runs folder {root} does not exist or is not a directory", file=sys.stderr)
        return 2
    notes: list[str] = []
    runs = find_runs(root, notes)
    if not runs:
        reason = "no run.json found" if not notes else "no usable run.json found (" + " ".join(notes) + ")"
        print(f"error: {reason} under {root}", file=sys.stderr)
        return 2
    out: Path = args.out if args.out is not None else root / "report"
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(build_report(root, out, runs, notes))
    print(f"wrote {out / 'report.md'} ({len(runs)} runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
