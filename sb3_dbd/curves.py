"""Learning curves over seeds: the statistics that reports and figures draw for a setting run with several seeds.

A curve is a pair ``(steps, values)`` of 1-D arrays of one length (e.g. agent steps and the evaluation return at
each evaluation). The functions are pure numpy, so they work on any logged curve (SB3's ``progress.csv``, the
``curve.csv`` of ``scripts/benchmark_learning.py``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["Curve", "aggregate_seeds"]

Curve = tuple[np.ndarray, np.ndarray]


def _checked(curve: Curve, index: int) -> Curve:
    steps, values = (np.asarray(array, dtype=np.float64) for array in curve)
    if steps.ndim != 1 or steps.shape != values.shape or steps.size == 0:
        raise ValueError(
            f"curve {index}: steps and values must be non-empty 1-D arrays of one length, "
            f"got shapes {steps.shape} and {values.shape}"
        )
    order = np.argsort(steps, kind="stable")
    return steps[order], values[order]


def aggregate_seeds(curves: Sequence[Curve]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """
    Mean, min and max over seeds on a shared step grid.

    The grid is the union of all logged steps, restricted to the steps every seed covers (its first to last
    logged step); each seed is linearly interpolated onto it. Seeds evaluated at the same steps are therefore
    averaged exactly, with no interpolation. If the seeds share no step range, the statistics at each step use the
    seeds that cover it.

    :param curves: ``(steps, values)`` per seed, each two 1-D arrays of one length (in any order of steps).
    :return: ``(grid, mean, low, high)``, each of shape ``(n_grid,)``.
    :raises ValueError: If there is no curve, or a curve is empty or its arrays differ in shape.
    """
    if not curves:
        raise ValueError("aggregate_seeds needs at least one curve")
    curves = [_checked(curve, index) for index, curve in enumerate(curves)]
    grid = np.unique(np.concatenate([steps for steps, _ in curves]))
    values = np.full((len(curves), len(grid)), np.nan)
    for row, (steps, ys) in enumerate(curves):
        inside = (grid >= steps[0]) & (grid <= steps[-1])
        values[row, inside] = np.interp(grid[inside], steps, ys)
    covered = ~np.isnan(values)
    keep = covered.all(axis=0) if covered.all(axis=0).any() else covered.any(axis=0)
    grid, values = grid[keep], values[:, keep]
    return grid, np.nanmean(values, axis=0), np.nanmin(values, axis=0), np.nanmax(values, axis=0)
