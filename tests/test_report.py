import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import script_module

ENV_ID = "sb3_dbd/cartpole-swingup-video-train-v0"
SLUG = "sb3-dbd-cartpole-swingup-video-train-v0"
FIGURES = ["returns", "model_losses", "other_losses", "representation", "latent_distances"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

# Final held-out returns logged in progress.csv (at step 300; the step-400 row leaves the cell empty):
#   dbd: 100 and 120 -> mean 110, sample std sqrt(((-10)^2 + 10^2) / 1) = 14.142...
#   dreamer: 20 and 60 -> mean 40, sample std 28.28...
HELDOUT_FINAL = {("dbd", 0): 100.0, ("dbd", 1): 120.0, ("dreamer", 0): 20.0, ("dreamer", 1): 60.0}


@pytest.fixture(scope="module")
def report():
    with script_module("report") as module:
        yield module


def _progress(algo: str, seed: int) -> pd.DataFrame:
    """Four SB3-logger rows; eval columns are empty on rows where no evaluation ran."""
    heldout = HELDOUT_FINAL[(algo, seed)]
    offset = 0.0 if algo == "dbd" else 1.0
    rows = {
        "time/total_timesteps": [100, 200, 300, 400],
        "rollout/ep_rew_mean": [1.0, 2.0, 3.0, 4.0 + seed],
        "train/reward_loss": [0.5, 0.4, 0.3, 0.2 + offset],
        "train/kl_loss": [1e-3, 1e-3, 1e-4, 1e-4] if algo == "dbd" else [10.0, 5.0, 2.0, 1.0],
        "train/world_model_loss": [3.0, 2.0, 1.5, 1.0],
        "eval/mean_reward": [np.nan, 50.0, np.nan, 70.0 + seed],
        "eval/heldout/mean_reward": [np.nan, heldout / 2, heldout, np.nan],
        "eval/heldout/mean_discounted_reward": [np.nan, 5.0, 6.0, np.nan],
        "eval/heldout/rank_correlation": [np.nan, 0.1, 0.2, np.nan],
        "eval/heldout/order_distance": [np.nan, 30.0, 20.0, np.nan],
        "eval/heldout/linear_probe_r2": [np.nan, 0.3, 0.5 + 0.1 * seed, np.nan],
    }
    if algo == "dbd":
        rows["train/bisim_loss"] = [0.3, 0.2, 0.1, 0.05]
    else:
        rows["train/reconstruction_loss"] = [900.0, 800.0, 700.0, 600.0]
    if algo == "dbd" and seed == 1:
        del rows["eval/mean_reward"]  # this run only has evaluations.npz for the training distractors
    return pd.DataFrame(rows)


def _write_run(root: Path, algo: str, seed: int) -> Path:
    directory = root / "experiments" / algo / f"seed_{seed}"  # nested: run dirs may sit at any depth
    directory.mkdir(parents=True)
    meta = {"algo": algo, "env_id": ENV_ID, "seed": seed, "action_repeat": 2, "scale": "tiny test config"}
    (directory / "run.json").write_text(json.dumps(meta))
    _progress(algo, seed).to_csv(directory / "progress.csv", index=False, na_rep="")
    rng = np.random.default_rng([seed, len(algo)])
    if algo == "dbd":
        # Train-distribution evaluations: last row mean = (80 + 82) / 2 = 81 for seed 1.
        results = np.array([[40.0, 42.0], [80.0, 82.0]])
        np.savez(directory / "evaluations.npz", timesteps=np.array([200, 400]), results=results, ep_lengths=np.ones((2, 2)))
        np.savez(directory / "heldout_evaluations.npz", timesteps=np.array([200, 400]), results=results / 2)
    if not (algo == "dreamer" and seed == 1):
        states = rng.normal(size=(60, 4))
        latents = np.hstack([states @ rng.normal(size=(4, 4)), rng.normal(size=(60, 2))])
        np.savez(directory / "latents.npz", latents=latents, states=states)
    return directory


@pytest.fixture
def runs_root(tmp_path):
    root = tmp_path / "runs"
    for algo in ("dbd", "dreamer"):
        for seed in (0, 1):
            _write_run(root, algo, seed)
    return root


def _table_row(text: str, algo: str) -> dict[str, str]:
    lines = text.splitlines()
    header_index = next(i for i, line in enumerate(lines) if line.startswith("| Algo |"))
    header = [cell.strip() for cell in lines[header_index].strip("|").split("|")]
    for line in lines[header_index + 2 :]:
        if not line.startswith("|"):
            break
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        if cells[0] == algo:
            return dict(zip(header, cells, strict=True))
    raise AssertionError(f"no table row for {algo}")


def test_report_end_to_end(report, runs_root, capsys):
    assert report.main([str(runs_root)]) == 0
    out = runs_root / "report"
    assert "wrote" in capsys.readouterr().out
    for name in FIGURES:
        path = out / f"{name}_{SLUG}.png"
        assert path.is_file(), path
        data = path.read_bytes()
        assert len(data) > 1000 and data.startswith(PNG_MAGIC)

    text = (out / "report.md").read_text()
    # Every figure is embedded with a relative link that resolves inside the output folder.
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    rliable_figures = ["iqm_intervals.png", "performance_profile.png"]
    assert sorted(links) == sorted([*(f"{name}_{SLUG}.png" for name in FIGURES), *rliable_figures])
    assert all((out / link).is_file() and (out / link).read_bytes().startswith(PNG_MAGIC) for link in links)
    # rliable's IQM over the two seeds of the one env: with two runs the IQM is their mean, and the bootstrap draws
    # only the two returns, so the 95% interval spans them.
    aggregate = text.split("## Aggregate over envs (rliable)")[1]
    assert "over 2 seed(s) × 1 env(s)" in aggregate
    assert "| dbd | 110 | [100, 120] | 110 ± 10 |" in aggregate and "| dreamer | 40 | [20, 60] | 40 ± 20 |" in aggregate

    dbd, dreamer = _table_row(text, "dbd"), _table_row(text, "dreamer")
    assert dbd["Held-out return"] == "110 ± 14.14"
    assert dreamer["Held-out return"] == "40 ± 28.28"
    # Train-distribution return: seed 0 logs 70 in progress.csv; seed 1 falls back to evaluations.npz (81).
    assert dbd["Train-distr. return"] == f"75.5 ± {np.std([70.0, 81.0], ddof=1):.4g}"
    assert dreamer["Train-distr. return"] == f"70.5 ± {np.std([70.0, 71.0], ddof=1):.4g}"
    assert dbd["Reward loss"] == "0.2 ± 0"
    assert dbd["KL loss"] == "0.0001 ± 0"
    assert dreamer["KL loss"] == "1 ± 0"
    assert dbd["Probe R²"] == f"0.55 ± {np.std([0.5, 0.6], ddof=1):.4g}"
    assert dbd["Order dist."] == "20 ± 0"
    assert dbd["Seeds"] == "2"
    assert dbd["Final steps (frames)"] == "400 (800 frames at action repeat 2)"

    # Plain statement of what underlies the report.
    assert "**4 runs**" in text
    assert "2 seeds (0, 1), 400 agent steps (800 frames at action repeat 2)" in text
    assert "scale: tiny test config" in text
    assert "min-max over seeds" in text
    # Paper comparison: final KL dreamer / dbd = 1 / 1e-4 = 1e4; reward loss 1.2 / 0.2 = 6.
    assert "train/kl_loss dreamer / dbd = 1e+04x, 10^4.00" in text
    assert "train/reward_loss dreamer / dbd = 6x" in text
    # dreamer seed 1 has no latents.npz: the lowest seed that has one (seed 0) is drawn for each algorithm.
    assert "per algorithm (dbd, dreamer)" in text
    assert "No readable latents.npz" not in text


def test_out_option_and_missing_optional_files(report, tmp_path):
    root = tmp_path / "runs"
    directory = root / "only_csv"
    directory.mkdir(parents=True)
    (directory / "run.json").write_text(json.dumps({"algo": "hybrid", "env_id": ENV_ID, "seed": 3}))
    pd.DataFrame({"time/total_timesteps": [10, 20], "train/reward_loss": [1.0, np.nan]}).to_csv(
        directory / "progress.csv", index=False
    )
    out = tmp_path / "elsewhere"
    assert report.main([str(root), "--out", str(out)]) == 0
    text = (out / "report.md").read_text()
    assert (out / f"model_losses_{SLUG}.png").is_file()
    assert not (out / f"latent_distances_{SLUG}.png").exists()
    assert not (out / f"representation_{SLUG}.png").exists()
    assert "No readable latents.npz for hybrid" in text
    assert "eval/heldout/rank_correlation" in text  # the skipped figure is named in the notes
    row = _table_row(text, "hybrid")
    assert row["Reward loss"] == "1"  # single seed: no spread; the empty last cell is skipped
    assert row["Held-out return"] == "n/a"
    assert "scale: not given in run.json" in text
    assert "20 agent steps" in text


def test_empty_folder_is_an_error(report, tmp_path, capsys):
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    assert report.main([str(tmp_path / "empty")]) == 2
    error = capsys.readouterr().err
    assert "no run.json found" in error and str(tmp_path / "empty") in error
    assert not (tmp_path / "empty" / "report").exists()


def test_missing_folder_is_an_error(report, tmp_path, capsys):
    assert report.main([str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_bad_run_json_is_reported(report, tmp_path, capsys):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "run.json").write_text(json.dumps({"seed": 0}))
    assert report.main([str(tmp_path)]) == 2
    assert "lacks the string keys 'algo' and 'env_id'" in capsys.readouterr().err


def test_single_point_curves_are_drawn_as_markers(report, tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    runs = []
    for seed, value in ((0, 10.0), (1, 30.0)):
        directory = tmp_path / f"seed_{seed}"
        directory.mkdir()
        (directory / "run.json").write_text(json.dumps({"algo": "dbd", "env_id": ENV_ID, "seed": seed}))
        pd.DataFrame({"time/total_timesteps": [500], "eval/heldout/mean_reward": [value]}).to_csv(directory / "progress.csv")
        runs.append(report.load_run(directory / "run.json", []))
    figure, ax = plt.subplots()
    assert report._plot_metric(ax, report.HELDOUT_RETURN, {("dbd", ENV_ID): runs}, {"dbd": "C0"}, None)
    (marker,) = [line for line in ax.lines if line.get_marker() == "o"]
    np.testing.assert_array_equal(marker.get_xydata(), [[500, 20.0]])  # the mean of the two seeds
    (bar,) = ax.collections  # the seeds' range, 10 to 30
    np.testing.assert_array_equal(bar.get_segments()[0], [[500, 10.0], [500, 30.0]])
    plt.close(figure)


def test_without_rliable_the_report_says_how_to_get_the_iqm(report, runs_root, monkeypatch):
    monkeypatch.setattr(report.rliable_scores, "available", lambda: False)
    assert report.main([str(runs_root)]) == 0
    text = (runs_root / "report" / "report.md").read_text()
    assert "## Aggregate over envs" not in text and not (runs_root / "report" / "iqm_intervals.png").exists()
    assert 'No IQM or performance profile: the IQM and its 95% CI need rliable: pip install -e ".[report]".' in text
