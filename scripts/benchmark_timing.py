"""Timing shared by the ``scripts/benchmark_*.py`` comparisons: medians, with the compared paths taking turns."""

import time
from collections.abc import Callable

import numpy as np


def median_ms(function: Callable[[], object], repeats: int) -> float:
    """Median milliseconds of ``repeats`` calls of ``function``, after one untimed call (warm-up)."""
    function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def take_turns(measurements: dict[str, Callable[[], float]], rounds: int) -> dict[str, float]:
    """
    Median of each measurement over ``rounds`` rounds, the measurements taking turns within each round, so that a
    change in the machine's load affects every one alike.

    :param measurements: Name to a function that measures once and returns the figure (e.g. seconds per step).
    :return: Name to the median figure.
    """
    figures: dict[str, list[float]] = {name: [] for name in measurements}
    for _ in range(rounds):
        for name, measure in measurements.items():
            figures[name].append(measure())
    return {name: float(np.median(values)) for name, values in figures.items()}
