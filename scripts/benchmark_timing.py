"""Timing shared by the ``scripts/benchmark_*.py`` comparisons: medians, with the compared paths taking turns, the
machine they ran on and the commit they measured."""

import argparse
import os
import pathlib
import platform
import subprocess
import time
from collections.abc import Callable

import numpy as np
import torch as th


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


def add_timing_arguments(parser: argparse.ArgumentParser, repeats: int, rounds: int) -> None:
    """Add ``--repeats`` (timed calls per round), ``--rounds`` and ``--threads`` (torch intra-op threads) to ``parser``."""
    parser.add_argument("--repeats", type=int, default=repeats, help="timed calls per round")
    parser.add_argument("--rounds", type=int, default=rounds)
    parser.add_argument("--threads", type=int, default=th.get_num_threads())


def compare_ms(baseline: Callable[[], object], ours: Callable[[], object], repeats: int, rounds: int) -> tuple[float, float]:
    """
    Median milliseconds of ``baseline`` and of ``ours``, taking turns in ``rounds`` rounds of ``repeats`` calls each.

    :return: ``(baseline_ms, ours_ms)``
    """
    medians = take_turns({"baseline": lambda: median_ms(baseline, repeats), "ours": lambda: median_ms(ours, repeats)}, rounds)
    return medians["baseline"], medians["ours"]


def cpu_description() -> str:
    """The CPU model, its core count and its vector extensions (from ``lscpu``; the platform's name without it)."""
    try:
        lines = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout.splitlines()
    except (OSError, subprocess.CalledProcessError):
        return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
    fields = dict(line.split(":", 1) for line in lines if ":" in line)
    flags = fields.get("Flags", "").split()
    extensions = [f for f in ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile") if f in flags]
    listed = " ".join(extensions) or "none of avx2/avx512/amx"
    return f"{fields.get('Model name', '?').strip()}, {os.cpu_count()} cores, flags: {listed}"


def load_average() -> str:
    """The 1-, 5- and 15-minute load averages, for the line of a figure taken on a shared machine."""
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def git_commit() -> str:
    """The repository's commit, with ``+changes`` when the work tree differs from it (``unknown`` outside git)."""
    root = pathlib.Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True, text=True
        )
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head.stdout.strip() + ("+changes" if status.stdout.strip() else "")
