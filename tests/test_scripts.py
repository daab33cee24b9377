"""scripts/: every script answers ``--help``, the index lists each one, and the scripts without a test of their own run
at tiny sizes. The others (evaluate, open_loop, plot_learning, probe_*, report, run_grid, benchmark_learning) are
tested in their own files."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th
from PIL import Image

from conftest import script_module

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = REPO / "scripts"
#: Imported by the benchmarks; not a command.
MODULES = {"benchmark_timing.py", "rliable_scores.py"}
COMMANDS = sorted(p.name for p in SCRIPTS.iterdir() if p.suffix in {".py", ".sh"} and p.name not in MODULES)
KINDS = {"user-facing", "diagnostic", "benchmark", "shared module"}


def run(*args: str, timeout: float = 300, cwd: Path = REPO) -> subprocess.CompletedProcess:
    """Run ``args`` from the repository root, with this interpreter first on ``PATH`` and the repository importable."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    env.setdefault("MUJOCO_GL", "egl")
    env["OMP_NUM_THREADS"] = "1"  # one torch thread unless a script's --threads says otherwise: tests share the cores
    return subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def run_script(name: str, *args: str) -> str:
    """:return: the stdout of ``scripts/name`` run with ``args``; fails the test with its stderr if it exits non-zero."""
    result = run(sys.executable, str(SCRIPTS / name), *args)
    assert result.returncode == 0, f"{name} {' '.join(args)} exited {result.returncode}:\n{result.stderr[-3000:]}"
    return result.stdout


def table_row(output: str, *first_cells: str) -> list[str]:
    """:return: the whitespace-separated cells after ``first_cells`` of the one output line that starts with them."""
    start = " ".join(first_cells)
    rows = [line.split() for line in output.splitlines() if " ".join(line.split()).startswith(start + " ")]
    assert len(rows) == 1, f"expected one line starting with {start!r} in:\n{output}"
    return rows[0][len(start.split()) :]


@pytest.mark.parametrize("name", COMMANDS)
def test_every_script_answers_help(name):
    command = ["bash"] if name.endswith(".sh") else [sys.executable]
    result = run(*command, str(SCRIPTS / name), "--help")
    assert result.returncode == 0, result.stderr[-3000:]
    if name.endswith(".py"):
        assert result.stdout.startswith(f"usage: {name}")
        assert "-h, --help" in result.stdout
    else:
        assert f"Usage: bash scripts/{name}" in result.stdout


def test_the_index_lists_every_script_once_with_its_kind():
    rows = re.findall(r"^\| `([^`]+)` \| ([^|]+?) \|", (SCRIPTS / "README.md").read_text(), flags=re.MULTILINE)
    names = [name for name, _ in rows]
    assert sorted(names) == sorted(p.name for p in SCRIPTS.iterdir() if p.name != "README.md" and p.is_file())
    assert len(names) == len(set(names))
    assert {kind for _, kind in rows} <= KINDS
    assert dict(rows)["benchmark_timing.py"] == "shared module"


def test_the_docs_and_configs_name_only_scripts_that_exist():
    # docs/lab/ is the dated history and may name a script that has since been removed.
    files = [REPO / "README.md", *REPO.glob("docs/*.md"), *REPO.glob("docs/results/**/*.md"), *REPO.glob("zoo_configs/*")]
    files += [*REPO.glob("sb3_dbd/**/*.py"), *REPO.glob("tests/*.py"), *SCRIPTS.iterdir()]
    named = {
        (path.relative_to(REPO).as_posix(), script)
        for path in files
        if path.is_file()
        for script in re.findall(r"scripts/(\w+\.(?:py|sh))", path.read_text(encoding="utf-8"))
    }
    missing = sorted((where, script) for where, script in named if not (SCRIPTS / script).exists())
    assert not missing, f"these files name scripts that do not exist: {missing}"


def test_benchmark_timing_takes_turns_and_reports_medians():
    sys.path.insert(0, str(SCRIPTS))
    try:
        from benchmark_timing import median_ms, take_turns
    finally:
        sys.path.remove(str(SCRIPTS))
    calls = []
    figures = {"a": iter([3.0, 1.0, 2.0]), "b": iter([10.0, 30.0, 20.0])}

    def measure(name):
        calls.append(name)
        return next(figures[name])

    medians = take_turns({"a": lambda: measure("a"), "b": lambda: measure("b")}, rounds=3)
    assert medians == {"a": 2.0, "b": 20.0}
    assert calls == ["a", "b", "a", "b", "a", "b"]  # one of each per round, so load changes hit both alike

    counted = []
    assert median_ms(lambda: counted.append(1), repeats=4) >= 0.0
    assert len(counted) == 5  # one untimed warm-up call, then the timed ones


def test_benchmark_buffer_stores_each_observation_about_once():
    output = run_script("benchmark_buffer.py", "--steps", "600")
    ours = re.search(r"SequenceReplayBuffer: .* = ([\d.]+) observations/step", output)
    sb3 = re.search(r"SB3 ReplayBuffer: .* = ([\d.]+) observations/step", output)
    assert 1.0 <= float(ours.group(1)) <= 1.05
    assert 2.0 <= float(sb3.group(1)) < 2.01  # observations and next_observations, plus a few bytes per step
    assert "sampling a 50 x 50 sequence batch" in output


def test_benchmark_env_steps_the_same_physics_as_dm_control():
    output = run_script("benchmark_env.py", "--steps", "12", "--baseline-steps", "6", "--rounds", "1", "--size", "32")
    assert "identical physics over 6 steps: True (max |state difference| = 0)" in output
    ours = table_row(output, "sb3_dbd (reused mujoco.Renderer, fast flags)")
    assert float(ours[0]) > 0 and ours[-1] == "1.0x"
    assert len([line for line in output.splitlines() if line.startswith("baseline: physics.render")]) == 2


def test_benchmark_predict_keeps_the_actions_and_reports_a_speed_up():
    output = run_script("benchmark_predict.py", "--width", "16", "--repeats", "2", "--rounds", "1", "--threads", "1")
    assert "observation (1, 9, 64, 64), width 16" in output
    baseline_ms, ours_ms, speed_up = output.strip().splitlines()[-1].split()
    assert float(baseline_ms) > 0 and float(ours_ms) > 0
    assert speed_up.endswith("x") and float(speed_up[:-1]) > 0


def test_benchmark_preprocess_matches_sb3_in_both_layouts():
    args = ["--batch-size", "2", "--sequence-length", "2", "--channels", "3", "--repeats", "1", "--rounds", "1"]
    output = run_script("benchmark_preprocess.py", *args, "--threads", "1")
    assert "uint8 images of shape (2, 2, 3, 64, 64)" in output
    for layout in ("contiguous", "channels_last"):
        baseline_ms, ours_ms, speed_up = table_row(output, layout)
        assert float(baseline_ms) > 0 and float(ours_ms) > 0 and speed_up.endswith("x")


def test_benchmark_encoder_reports_the_folded_centring_gradient_error():
    args = ["--frames", "4", "--channels", "3", "--cnn-depth", "4", "--repeats", "1", "--rounds", "1", "--threads", "1"]
    output = run_script("benchmark_encoder.py", *args)
    for layout in ("contiguous", "channels_last"):
        cells = table_row(output, layout)
        ours_error, baseline_error = float(cells[3]), float(cells[5])
        assert 0 <= ours_error < 1e-3 and 0 <= baseline_error < 1e-3  # float32 rounding against the float64 gradient


def test_benchmark_train_times_a_small_step_against_float32():
    args = ["--sizes", "small", "--variants", "float32", "channels_last", "--steps", "1", "--rounds", "1"]
    output = run_script("benchmark_train.py", *args, "--device", "cpu")
    assert re.search(r"fp32 2048x2048 matmul = [\d.]+ GFLOP/s", output)
    baseline, channels_last = table_row(output, "small", "dbd", "float32"), table_row(output, "small", "dbd", "channels_last")
    assert baseline[3] == "1.00x" and channels_last[3].endswith("x")
    assert float(baseline[4]) == float(channels_last[4]) > 0  # GFLOP per step: the same arithmetic in both layouts


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="keep_freed_memory needs glibc's malloc")
def test_benchmark_allocator_page_faults_fewer_with_freed_memory_kept():
    output = run_script("benchmark_allocator.py", "--steps", "1", "--rounds", "1", "--threads", "1")
    assert "dbd, sb3_dbd/cartpole-balance-video-train-v0 block of zoo_configs/dbd_cpu.yml" in output
    default, kept = table_row(output, "glibc default (baseline)"), table_row(output, "keep_freed_memory")
    assert default[1] == "1.00x"
    assert int(kept[2].replace(",", "")) < int(default[2].replace(",", ""))


def test_record_env_writes_the_side_by_side_video_and_still(tmp_path):
    video, still = tmp_path / "episode.gif", tmp_path / "still.png"
    args = ["--steps", "3", "--size", "32", "--render-size", "48", "--png-step", "2", "--out", str(video), "--png", str(still)]
    output = run_script("record_env.py", *args)
    assert f"wrote {video} (4 frames)" in output
    with Image.open(video) as gif:
        assert gif.n_frames == 4 and gif.size == (3 * 48, 2 * 48)  # clean / train / test panels; render over observation
    assert np.asarray(Image.open(still)).shape == (2 * 48, 3 * 48, 3)


def test_record_env_with_only_png_writes_no_video(tmp_path):
    still = tmp_path / "still.png"
    args = ("--steps", "2", "--size", "48", "--render-size", "48", "--png", str(still))
    result = run(sys.executable, str(SCRIPTS / "record_env.py"), *args, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert still.stat().st_size > 0
    assert not (tmp_path / "videos").exists()  # the default video is written only when neither output is given


@pytest.mark.skipif(th.cuda.is_available(), reason="on a CUDA machine the script runs its full benchmarks")
def test_gpu_checks_stops_before_any_benchmark_without_cuda(tmp_path):
    result = run("bash", str(SCRIPTS / "gpu_checks.sh"), str(tmp_path / "gpu"))
    assert result.returncode != 0
    assert "needs a CUDA device, and torch.cuda.is_available() is False" in result.stdout + result.stderr
    assert sorted(p.name for p in (tmp_path / "gpu").iterdir()) == ["device.txt"]


TINY_STUDY_MODEL = {
    "batch_size": 4,
    "sequence_length": 10,  # longer than the pixel blocks' 8-step return head
    "policy_kwargs": dict(deter_size=8, stoch_size=4, rssm_hidden_size=8, hidden_size=8, cnn_depth=4),
}


def test_study_world_model_scores_each_model_at_each_checkpoint(tmp_path):
    out = tmp_path / "study.json"
    variant = "tiny-dbd=dbd:" + json.dumps(TINY_STUDY_MODEL)
    run_script(
        "study_world_model.py", "sb3_dbd/cartpole-swingup_sparse-state-noise32-v0",
        "--models", "tiny-dbd", "--variant", variant, "--updates", "4", "--checkpoints", "2",
        "--train-episodes", "2", "--test-episodes", "1", "--out", str(out),
    )  # fmt: skip
    summary = json.loads(out.read_text())
    rows = summary["models"]["tiny-dbd"]["rows"]
    assert [row["updates"] for row in rows] == [2, 4] and summary["models"]["tiny-dbd"]["base"] == "dbd"
    assert summary["models"]["tiny-dbd"]["render"] == "state"
    for row in rows:
        assert 0 <= row["open_loop_reward_error_5"] < 10 and row["probe_r2_posterior"] <= 1 and row["prior_kl"] >= 0
        assert row["probe_r2_distractors"] <= 1  # the 32 noise dimensions
        assert row["seconds_per_update"] > 0 and row["prior_grad_norm"] > 0 and row["kl_below_floor"] == 0.0
        shares = [value for name, value in row.items() if name.startswith("grad_share_")]
        assert {"grad_share_reward_loss", "grad_share_kl_loss", "grad_share_bisim_loss"} <= set(row)
        assert sum(shares) == pytest.approx(1.0)
    result = run(
        sys.executable, str(SCRIPTS / "study_world_model.py"), "sb3_dbd/cartpole-swingup-state-v0", "--variant", "bad"
    )
    assert result.returncode != 0 and "--variant takes NAME=BASE:JSON, got 'bad'" in result.stderr
    result = run(sys.executable, str(SCRIPTS / "study_world_model.py"), "cartpole", "--updates", "1")
    assert result.returncode != 0 and "cartpole" in result.stderr


def test_study_world_model_fits_the_three_renders_of_one_trajectory(tmp_path):
    out, cache = tmp_path / "study.json", tmp_path / "data"
    variant = "tiny=dbd:" + json.dumps(TINY_STUDY_MODEL)
    arguments = [
        "study_world_model.py", "cartpole-swingup", "--renders", "video", "clean", "state", "--models", "tiny",
        "--variant", variant, "--updates", "2", "--train-episodes", "2", "--test-episodes", "1", "--cache", str(cache),
        "--out", str(out),
    ]  # fmt: skip
    run_script(*arguments)
    summary = json.loads(out.read_text())
    assert summary["data"]["entries"] == {"train": 2 * 126, "test": 126}  # 125 agent steps at action repeat 8, + o_0
    assert summary["data"]["replay_max_difference"]["train"] == {"reward": 0.0, "state": 0.0, "state_vector": 0.0}
    assert not set(summary["data"]["videos"]["train"]) & set(summary["data"]["videos"]["heldout"])
    models = summary["models"]
    assert {name: (model["render"], model["scored_on"]) for name, model in models.items()} == {
        "tiny@video": ("video", ["video-heldout", "clean", "video-train-split"]),
        "tiny@clean": ("clean", ["clean"]),
        "tiny@state": ("state", ["state"]),
    }
    video_row = models["tiny@video"]["rows"][0]
    assert set(video_row["control_clean"]) >= {"open_loop_reward_error_15", "probe_r2_posterior"}
    assert set(video_row["control_video-train-split"]) == set(video_row["control_clean"])
    assert "control_clean" not in models["tiny@clean"]["rows"][0]
    assert sorted(path.name for path in cache.iterdir()) == [
        "cartpole-swingup-ar8-seed0-252.npz", "cartpole-swingup-ar8-seed1-126.npz"
    ]  # fmt: skip
    run_script(*arguments)  # from the cache: the same data, the same first-update figures
    again = json.loads(out.read_text())["models"]["tiny@state"]["rows"][0]
    first = models["tiny@state"]["rows"][0]
    assert again["probe_r2_posterior"] == pytest.approx(first["probe_r2_posterior"])
    # The summary of the format, with its table.
    summary_path = tmp_path / "summary" / "summary.json"
    table = run_script("study_world_model.py", "summary", str(summary_path), str(out), "--chosen", "tiny@video")
    summary = json.loads(summary_path.read_text())
    assert summary["updates"] == 2 and summary["seeds"] == [0] and summary["chosen"] == "tiny@video"
    video = summary["models"]["tiny@video"]
    assert video["render"] == "video-heldout" and video["settings"]["base"] == "dbd"
    assert video["open_loop_reward_error_15"] == [models["tiny@video"]["rows"][-1]["open_loop_reward_error_15"]]
    assert len(video["probe_r2_posterior"]) == 1 and video["seconds_per_update"] > 0
    assert {"command", "commit", "machine"} <= set(summary)
    assert "| tiny@video (chosen) | video-heldout |" in table and "0 of 1 seeds" in table
    result = run(
        sys.executable, str(SCRIPTS / "study_world_model.py"), "summary", str(summary_path), str(out), "--chosen", "x"
    )
    assert result.returncode != 0 and "--chosen 'x' is none of the models" in result.stderr


def test_the_world_model_summary_merges_the_seeds_of_one_model_from_several_runs():
    def run_of(seed: int, error: float, overrides: dict) -> dict:
        row = {"updates": 5, "seconds_per_update": 0.1 * (seed + 1), "probe_r2_posterior": 0.5 + seed / 10}
        row.update(open_loop_reward_error_15=error, open_loop_reward_error_5=error / 2, probe_r2_prior_15=0.1)
        model = {"base": "dbd", "overrides": overrides, "render": "video", "seeds": {str(seed): [row]}, "rows": [row]}
        return {"data": {"entries": {"train": 10, "test": 5}}, "data_seed": 0, "models": {"m": model}}

    with script_module("study_world_model") as study:
        summary = study.summarise([run_of(1, 0.4, {}), run_of(0, 0.6, {})], chosen="m")
        model = summary["models"]["m"]
        assert model["seeds"] == [0, 1] and model["open_loop_reward_error_15"] == [0.6, 0.4]
        assert model["probe_r2_posterior"] == [0.5, 0.6] and model["seconds_per_update"] == pytest.approx(0.15)
        assert model["render"] == "video-heldout" and summary["updates"] == 5
        assert "| m (chosen) | video-heldout | 0.60 / 0.40 |" in study.summary_table(summary)
        assert "0 of 2 seeds" in study.summary_table(summary)  # 0.4 ≤ 0.45 but P 0.6 < 0.8
        with pytest.raises(ValueError, match="'m' has other settings in another run"):
            study.summarise([run_of(0, 0.6, {}), run_of(1, 0.4, {"image_shift": 4})], chosen=None)
