"""The committed learning results: each ``docs/results/<task>/summary.json`` agrees with the curves beside it.

The README's tables quote these summaries, so a summary edited by hand, or a curve replaced without rewriting its
summary, fails here.
"""

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SUMMARIES = sorted((ROOT / "docs" / "results").glob("*/summary.json"))


def test_there_are_committed_summaries():
    assert len(SUMMARIES) >= 3, "the learning checks' summaries are committed under docs/results/<task>/"


@pytest.mark.parametrize("path", SUMMARIES, ids=lambda path: path.parent.name)
def test_summary_matches_its_curves(learning, path):
    summary = sys.modules["plot_learning"].read_summary(path)
    assert summary["task"] == path.parent.name
    assert summary["frames"] == summary["steps"] * summary["action_repeat"]
    assert (path.parent / "curves.png").is_file()
    for algo, entry in summary["algos"].items():
        curves = [learning.read_curve(path.parent / algo / f"seed{seed}") for seed in summary["seeds"]]
        last_step = 0 if algo in learning.BASELINE_POLICIES else summary["steps"]
        assert [int(curve["steps"].iloc[-1]) for curve in curves] == [last_step] * len(curves), algo
        # The final returns, their seconds and the curve on the evaluations every seed made, from the curves on disk.
        from_curves = learning.algo_summary(curves, summary["action_repeat"])
        assert {key: entry[key] for key in from_curves} == from_curves, algo


def test_summary_json_is_what_benchmark_learning_writes():
    for path in SUMMARIES:
        summary = json.loads(path.read_text())
        assert summary["command"].startswith(f"python scripts/benchmark_learning.py {summary['task']} "), path
        assert summary["commit"] and summary["machine"], path
