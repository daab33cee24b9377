"""The committed learning results: each ``docs/results/<task>/summary.json`` agrees with the curves beside it.

The README's tables quote these summaries, so a summary edited by hand, or a curve replaced without rewriting its
summary, fails here.
"""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
SUMMARIES = sorted((ROOT / "docs" / "results").glob("*/summary.json"))


def load_plot_learning():
    spec = importlib.util.spec_from_file_location("plot_learning", ROOT / "scripts" / "plot_learning.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_there_are_committed_summaries():
    assert len(SUMMARIES) >= 3, "the learning checks' summaries are committed under docs/results/<task>/"


@pytest.mark.parametrize("path", SUMMARIES, ids=lambda path: path.parent.name)
def test_summary_matches_its_curves(path):
    summary = load_plot_learning().read_summary(path)
    assert summary["task"] == path.parent.name
    assert summary["frames"] == summary["steps"] * summary["action_repeat"]
    assert (path.parent / "curves.png").is_file()
    for algo, entry in summary["algos"].items():
        assert len(entry["returns"]) == len(entry["seconds"]) == len(summary["seeds"])
        per_seed = []
        for seed, final_return, seconds in zip(summary["seeds"], entry["returns"], entry["seconds"], strict=True):
            curve = pd.read_csv(path.parent / algo / f"seed{seed}" / "curve.csv").sort_values("steps")
            last = curve.iloc[-1]
            assert last["steps"] == summary["steps"] or algo in ("random", "zero"), (algo, seed)
            assert last["mean"] == pytest.approx(final_return), (algo, seed)
            assert last["seconds"] == pytest.approx(seconds), (algo, seed)
            per_seed.append(curve.set_index("steps")["mean"])
        table = pd.concat(per_seed, axis=1, join="inner")  # the evaluations every seed made
        np.testing.assert_array_equal(entry["curve"]["steps"], table.index.to_numpy())
        np.testing.assert_array_equal(entry["curve"]["frames"], table.index.to_numpy() * summary["action_repeat"])
        np.testing.assert_allclose(entry["curve"]["returns"], table.to_numpy().T)
        np.testing.assert_allclose(entry["curve"]["mean"], table.mean(axis=1).to_numpy())


def test_summary_json_is_what_benchmark_learning_writes():
    for path in SUMMARIES:
        summary = json.loads(path.read_text())
        assert summary["command"].startswith(f"python scripts/benchmark_learning.py {summary['task']} "), path
        assert summary["commit"] and summary["machine"], path
