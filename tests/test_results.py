"""The committed learning results: each ``docs/results/<task>/summary.json`` agrees with the curves beside it.

The README's tables quote these summaries, so a summary edited by hand, or a curve replaced without rewriting its
summary, fails here.
"""

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: The world-model study's summary (scripts/study_world_model.py summary); every other one is a learning check's.
WORLD_MODEL_SUMMARY = ROOT / "docs" / "results" / "pixel-world-model" / "summary.json"
SUMMARIES = sorted(path for path in (ROOT / "docs" / "results").glob("*/summary.json") if path != WORLD_MODEL_SUMMARY)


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


def test_the_world_model_summary_is_what_its_runs_give():
    """The committed pixel world-model summary agrees with the per-seed runs beside the lab note."""
    summary = json.loads(WORLD_MODEL_SUMMARY.read_text())
    assert summary["chosen"] in summary["models"] and summary["updates"] == 9500 and summary["seeds"] == [0, 1, 2]
    data = ROOT / "docs" / "lab" / "data" / "pixel-world-model"
    for name, model in summary["models"].items():
        assert model["render"] == "video-heldout" and model["settings"]["base"] in ("dbd", "reward-only", "dreamer")
        for index, seed in enumerate(model["seeds"]):
            run = json.loads((data / f"final-{name}-s{seed}.json").read_text())
            last = run["models"][name]["seeds"][str(seed)][-1]
            assert last["updates"] == summary["updates"]
            for metric in ("open_loop_reward_error_15", "probe_r2_posterior"):
                assert model[metric][index] == last[metric], (name, seed, metric)
