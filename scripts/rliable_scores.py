"""Few-seed aggregates of final returns with rliable (Agarwal et al., NeurIPS 2021): the interquartile mean (IQM) with
stratified-bootstrap 95% confidence intervals, performance profiles, and their figures.

Not a command: ``benchmark_learning.py`` and ``report.py`` import it. rliable comes with the ``report`` extra
(``pip install -e ".[report]"``); without it :func:`available` is False and the callers leave the IQM out, saying so.
"""

from __future__ import annotations

import pathlib

import numpy as np

#: Bootstrap replications and the seed of their random state: the same scores give the same intervals.
BOOTSTRAP_REPS = 2000
BOOTSTRAP_SEED = 0
INSTALL_HINT = 'the IQM and its 95% CI need rliable: pip install -e ".[report]"'


def available() -> bool:
    """Whether rliable can be imported."""
    try:
        import rliable.library  # noqa: F401
    except ImportError:
        return False
    return True


def score_matrix(scores: dict[str, list[list[float]]]) -> dict[str, np.ndarray]:
    """
    :param scores: Per algo, its runs' final returns per task: ``scores[algo][task] = [run 0, run 1, ...]``.
    :return: Per algo, rliable's ``(num_runs, num_tasks)`` matrix.
    :raises ValueError: If an algo's tasks have different numbers of runs, or an algo has none.
    """
    matrices = {}
    for algo, per_task in scores.items():
        lengths = {len(runs) for runs in per_task}
        if len(lengths) != 1 or 0 in lengths:
            raise ValueError(f"{algo}: every task needs the same, non-zero number of runs, got {sorted(lengths)}")
        matrices[algo] = np.asarray(per_task, dtype=np.float64).T
    return matrices


def iqm_intervals(scores: dict[str, list[list[float]]]) -> dict[str, dict[str, float | list[float]]]:
    """
    :param scores: As :func:`score_matrix` takes them (one task: ``{algo: [[run returns]]}``).
    :return: Per algo, ``iqm`` over all its runs and tasks and ``iqm_ci95`` ``[low, high]`` (rliable's stratified
        bootstrap over runs within each task, :data:`BOOTSTRAP_REPS` replications, seeded).
    """
    from rliable import library, metrics

    matrices = score_matrix(scores)
    point, interval = library.get_interval_estimates(
        matrices,
        lambda matrix: np.array([metrics.aggregate_iqm(matrix)]),
        reps=BOOTSTRAP_REPS,
        random_state=np.random.RandomState(BOOTSTRAP_SEED),
    )
    return {algo: {"iqm": float(point[algo][0]), "iqm_ci95": [float(v) for v in interval[algo][:, 0]]} for algo in matrices}


def plot_intervals(intervals: dict[str, dict[str, float | list[float]]], path: pathlib.Path) -> pathlib.Path:
    """rliable's interval plot of each algo's IQM and its 95% CI (:func:`iqm_intervals`), written to ``path`` (PNG)."""
    from rliable import plot_utils

    points = {algo: np.array([value["iqm"]]) for algo, value in intervals.items()}
    cis = {algo: np.array(value["iqm_ci95"])[:, None] for algo, value in intervals.items()}
    figure, _ = plot_utils.plot_interval_estimates(
        points,
        cis,
        metric_names=["IQM of the final return"],
        algorithms=list(intervals),
        xlabel="return",
        row_height=0.5,
        xlabel_y_coordinate=-0.35 / len(intervals) - 0.25,
    )
    figure.savefig(path, dpi=100, bbox_inches="tight")
    return path


def plot_performance_profile(scores: dict[str, list[list[float]]], path: pathlib.Path, n_thresholds: int = 81) -> pathlib.Path:
    """rliable's performance profile (the fraction of runs above each return, with 95% CI bands), written to ``path``."""
    import matplotlib.pyplot as plt
    from rliable import library, plot_utils

    matrices = score_matrix(scores)
    values = np.concatenate([matrix.ravel() for matrix in matrices.values()])
    thresholds = np.linspace(min(0.0, values.min()), max(values.max(), 1e-9), n_thresholds)
    profiles, cis = library.create_performance_profile(matrices, thresholds, reps=BOOTSTRAP_REPS)
    figure, axes = plt.subplots(figsize=(6, 4))
    plot_utils.plot_performance_profiles(profiles, thresholds, performance_profile_cis=cis, ax=axes, xlabel="return τ")
    axes.legend(loc="upper right")
    figure.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(figure)
    return path
