"""Plot the evaluation curves of ``scripts/benchmark_learning.py`` runs, with the baseline policies as lines.

Each run folder (or its ``curve.csv``) gives one curve: the mean evaluation return at each evaluation, against agent
steps or wall-clock minutes. Runs given the same label are one setting over several seeds: each seed is drawn thin,
their mean thick. A ``--baseline NAME=VALUE`` (e.g. the random policy's return) is drawn as a horizontal line.

``--summary FILE`` draws the curves of a ``summary.json`` of ``benchmark_learning.py`` instead, against frames (agent
steps × action repeat): each algo's seeds and their mean, and a policy that does not learn (``random``, ``zero``) as a
line at its mean return.

Usage::

    python scripts/plot_learning.py runs/os/cartpole-balance/dbd_A_s0 runs/os/cartpole-balance/dbd_A_s1 \\
        --labels "setting A" "setting A" --baseline "random policy=252" --out docs/images/curves.png
    python scripts/plot_learning.py RUN ... --x minutes   # against the run's wall-clock time
    python scripts/plot_learning.py --summary docs/results/cartpole-swingup-state/summary.json \\
        --out docs/results/cartpole-swingup-state/curves.png
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

try:
    from sb3_dbd.curves import aggregate_seeds
except ImportError:  # running from a checkout without the package installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from sb3_dbd.curves import aggregate_seeds

matplotlib.use("Agg")  # figures are only written to files

CURVE_FILE = "curve.csv"
REQUIRED_COLUMNS = ("steps", "seconds", "mean")
SUMMARY_KEYS = ("task", "frames", "action_repeat", "seeds", "algos")  # what a summary.json needs to be drawn
X_AXES = {
    "steps": ("steps", 1.0, "agent steps"),
    "minutes": ("seconds", 1 / 60, "wall-clock minutes"),
    "frames": ("frames", 1.0, "frames (agent steps × action repeat)"),  # the curves of a summary.json
}


def read_curve(path: Path) -> pd.DataFrame:
    """
    :param path: A run folder of ``benchmark_learning.py`` (holding ``curve.csv``) or the CSV file itself.
    :return: Its rows, sorted by steps.
    """
    file = path / CURVE_FILE if path.is_dir() else path
    if not file.is_file():
        raise ValueError(f"{file}: no such file (pass a run folder of scripts/benchmark_learning.py or its {CURVE_FILE})")
    try:
        curve = pd.read_csv(file, float_precision="round_trip")  # exact, whatever pandas' default parser
    except (pd.errors.EmptyDataError, pd.errors.ParserError) as error:
        raise ValueError(f"{file}: not a readable CSV file ({error})") from error
    missing = [column for column in REQUIRED_COLUMNS if column not in curve.columns]
    if missing:
        raise ValueError(f"{file}: missing column(s) {missing}; a curve needs {list(REQUIRED_COLUMNS)}")
    if curve.empty:
        raise ValueError(f"{file}: no evaluations yet")
    return curve.sort_values("steps", ignore_index=True)


def parse_baseline(text: str) -> tuple[str, float]:
    """``"random policy=252"`` → ``("random policy", 252.0)``."""
    name, sep, value = text.rpartition("=")
    try:
        number = float(value)
    except ValueError:
        number = None
    if not sep or not name or number is None:
        raise ValueError(f"baseline {text!r}: expected NAME=VALUE, e.g. 'random policy=252'")
    return name, number


def seed_mean(curves: Sequence[pd.DataFrame], column: str) -> tuple[np.ndarray, np.ndarray]:
    """
    Mean return over the seeds on the steps they all cover (:func:`sb3_dbd.curves.aggregate_seeds`).

    :return: ``(x, mean return)``: x is the steps, or the seeds' mean of ``column`` at those steps (e.g. seconds).
    """
    steps, mean_return, _, _ = aggregate_seeds([(curve["steps"], curve["mean"]) for curve in curves])
    if column == "steps":
        return steps, mean_return
    _, mean_x, _, _ = aggregate_seeds([(curve["steps"], curve[column]) for curve in curves])
    return mean_x, mean_return


def plot_curves(
    curves: Sequence[tuple[str, pd.DataFrame]],
    baselines: Sequence[tuple[str, float]] = (),
    x: str = "steps",
    title: str = "",
) -> Figure:
    """
    :param curves: ``(label, curve)`` pairs; curves of one label are seeds of one setting.
    :param baselines: ``(name, return)`` pairs, drawn as dashed horizontal lines.
    :param x: ``"steps"`` (agent steps), ``"minutes"`` (wall-clock) or ``"frames"`` (curves with a ``frames`` column,
        as :func:`summary_curves` makes).
    :return: The figure: per label, a thin line per seed and, for two or more seeds, their mean as a thick line.
    :raises ValueError: If ``x`` is not one of :data:`X_AXES` or a curve lacks its column.
    """
    if x not in X_AXES:
        raise ValueError(f"x must be one of {sorted(X_AXES)}, got {x!r}")
    column, factor, x_label = X_AXES[x]
    if any(column not in curve.columns for _, curve in curves):
        raise ValueError(f"x={x!r} needs a {column!r} column in every curve (frames: the curves of a --summary)")
    figure = Figure(figsize=(7, 4.2), dpi=100)
    ax = figure.add_subplot()
    labels = list(dict.fromkeys(label for label, _ in curves))
    colours = {label: f"C{i}" for i, label in enumerate(labels)}
    for label in labels:
        seeds = [curve for name, curve in curves if name == label]
        alpha = 0.35 if len(seeds) > 1 else 1.0
        for i, curve in enumerate(seeds):
            line_label = label if len(seeds) == 1 else (f"{label}, each seed" if i == 0 else None)
            ax.plot(curve[column] * factor, curve["mean"], color=colours[label], lw=1, alpha=alpha, label=line_label)
        if len(seeds) > 1:
            mean_x, mean_return = seed_mean(seeds, column)
            ax.plot(mean_x * factor, mean_return, color=colours[label], lw=2.5, label=f"{label}, mean of {len(seeds)}")
    for i, (name, value) in enumerate(baselines):
        ax.axhline(value, color="0.3", ls=("--", ":", "-.")[i % 3], lw=1.2, label=name)
    ax.set_xlabel(x_label)
    ax.set_ylabel("evaluation return")
    ax.set_title(title, fontsize="medium")  # a task name and its budget fit the 7-inch width
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    figure.tight_layout()
    return figure


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, nargs="*", help="run folders of benchmark_learning.py, or their curve.csv")
    parser.add_argument("--summary", type=Path, help="a summary.json of benchmark_learning.py, in place of run folders")
    parser.add_argument("--labels", nargs="+", help="one label per run (default: the folder names)")
    parser.add_argument("--baseline", action="append", default=[], help="NAME=VALUE, a return drawn as a line")
    parser.add_argument("--x", choices=sorted(X_AXES), help="default: steps for run folders, frames for a --summary")
    parser.add_argument("--title", help="default: none for run folders, the task and its budget for a --summary")
    parser.add_argument("--out", type=Path, required=True, help="the PNG file to write")
    args = parser.parse_args(argv)
    if bool(args.runs) == (args.summary is not None):
        parser.error("pass run folders or --summary FILE (one of the two)")
    return args


def summary_curves(summary: dict) -> tuple[list[tuple[str, pd.DataFrame]], list[tuple[str, float]]]:
    """
    The curves of a ``summary.json`` of ``benchmark_learning.py``.

    :return: ``(curves, baselines)``: ``(algo, curve)`` per seed of each algo that learns (columns ``frames``,
        ``steps``, ``mean``) and ``(algo, mean return over its seeds)`` for each that does not (evaluated once, at 0).
    :raises ValueError: If an algo has no ``returns`` or its curve lacks ``frames``, ``steps`` or ``returns``.
    """
    curves: list[tuple[str, pd.DataFrame]] = []
    baselines: list[tuple[str, float]] = []
    for name, algo in summary["algos"].items():
        curve = algo.get("curve", {}) if isinstance(algo, dict) else {}
        missing = [key for key in ("frames", "steps", "returns") if key not in curve]
        if missing or "returns" not in algo:
            raise ValueError(f"algo {name!r}: no final returns or its curve lacks {missing}")
        if list(curve["frames"]) == [0]:
            baselines.append((name, float(np.mean(algo["returns"]))))
            continue
        for returns in curve["returns"]:
            curves.append((name, pd.DataFrame({"frames": curve["frames"], "steps": curve["steps"], "mean": returns})))
    return curves, baselines


def summary_title(summary: dict) -> str:
    """E.g. ``cartpole-swingup-state: 100,000 frames at action repeat 8, 3 seeds``."""
    budget = f"{summary['frames']:,} frames at action repeat {summary['action_repeat']}"
    return f"{summary['task']}: {budget}, {len(summary['seeds'])} seeds"


def plot_summary(
    summary: dict, baselines: Sequence[tuple[str, float]] = (), x: str = "frames", title: str | None = None
) -> Figure:
    """:func:`plot_curves` of :func:`summary_curves`, the extra ``baselines`` added, titled by :func:`summary_title`."""
    curves, own = summary_curves(summary)
    return plot_curves(curves, [*own, *baselines], x=x, title=summary_title(summary) if title is None else title)


def read_summary(path: Path) -> dict:
    """:raises ValueError: If ``path`` is not a readable JSON file with the keys of :data:`SUMMARY_KEYS`."""
    try:
        summary = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not a readable JSON file ({error})") from error
    missing = [key for key in SUMMARY_KEYS if key not in summary] if isinstance(summary, dict) else list(SUMMARY_KEYS)
    if missing or not isinstance(summary["algos"], dict):
        raise ValueError(f"{path}: missing {missing or 'algos'} (pass a summary.json of scripts/benchmark_learning.py)")
    return summary


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(argv)
    try:
        baselines = [parse_baseline(text) for text in args.baseline]
        if args.summary is not None:
            figure = plot_summary(read_summary(args.summary), baselines, x=args.x or "frames", title=args.title)
        else:
            labels = args.labels or [(run if run.is_dir() else run.parent).name for run in args.runs]
            if len(labels) != len(args.runs):
                raise SystemExit(f"plot_learning.py: error: {len(labels)} labels for {len(args.runs)} runs")
            curves = [(label, read_curve(run)) for label, run in zip(labels, args.runs, strict=True)]
            figure = plot_curves(curves, baselines, x=args.x or "steps", title=args.title or "")
    except ValueError as error:
        raise SystemExit(f"plot_learning.py: error: {error}") from error
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
