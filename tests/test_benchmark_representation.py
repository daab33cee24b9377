"""scripts/benchmark_representation.py: the model table, the CLI and a --quick run end to end."""

import inspect
import json
import pathlib
import sys

import numpy as np
import pytest

from conftest import script_module

from sb3_dbd import DBD

ROOT = pathlib.Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ENV = "cartpole-swingup"


@pytest.fixture(scope="module")
def bench():
    with script_module("benchmark_representation") as module:
        yield module


def test_quick_run_writes_results_table_and_figures(bench, tmp_path, monkeypatch):
    bench.main(["--quick", "--out", str(tmp_path), "--models", "reward-only", "--seeds", "0", "1"])
    output = json.loads((tmp_path / "results.json").read_text())
    results = output["results"][ENV]
    assert list(results) == ["reward-only"]
    for metrics in results.values():
        assert set(bench.TABLE_METRICS) <= set(metrics)
        for summary in metrics.values():
            values = np.array(summary["values"])
            assert len(values) == 2
            assert summary["mean"] == pytest.approx(values.mean())
            assert summary["std"] == pytest.approx(values.std(ddof=1))
    assert output["config"]["models"]["reward-only"] == {"class": "DBD", "bisim_coef": 0.0}
    assert output["config"]["gradient_steps"] == bench.QUICK["gradient_steps"]
    readme = (tmp_path / "README.md").read_text()
    assert f"## {ENV}" in readme and "| reward-only | " in readme
    for figure in (f"{ENV}-metrics.png", f"{ENV}-scatter.png"):
        assert (tmp_path / figure).read_bytes()[:8] == PNG_MAGIC
    datasets = sorted(path.name for path in (tmp_path / "datasets").iterdir())
    assert datasets == [f"{ENV}-ar8-size64-n{n}-seed{seed}.npz" for n, seed in ((30, 1000), (30, 1001), (40, 0), (40, 1))]

    # Reruns reuse the cached datasets: nothing is collected again.
    def no_collection(*args, **kwargs):
        raise AssertionError("collect_paired was called although the dataset is cached")

    monkeypatch.setattr(bench, "collect_paired", no_collection)
    cached = bench.dataset(bench.parse_args(["--quick", "--out", str(tmp_path)]), ENV, 40, 1)
    assert (len(cached), cached.seed, cached.action_repeat) == (40, 1, 8)


def test_model_table(bench, tmp_path):
    expected = ["dreamer", "dbd", "dbd-paper", "hybrid", "reward-only", "dbd-mean", "dbd-dbc", "dbd-v3kl"]
    assert list(bench.MODELS) == expected
    args = bench.parse_args(["--quick", "--out", str(tmp_path)])
    env = bench.make_env(ENV, args)
    models = {name: bench.make_model(name, env, args, seed=0) for name in bench.MODELS}
    env.close()
    defaults = {name: p.default for name, p in inspect.signature(DBD.__init__).parameters.items()}
    compared = ("bisim_coef", "bisim_latent", "bisim_reward_scale", "kl_free_nats", "kl_balance", "gamma", "bisim_pairing")
    for name in (*compared, "auxiliary_losses"):
        assert getattr(models["dbd"], name) == defaults[name]  # "dbd" is whatever DBD's defaults are
    paper = models["dbd-paper"]
    assert (paper.bisim_latent, paper.gamma, paper.bisim_gamma, paper.bisim_reward_scale) == ("sample", 0.99, None, 1.0)
    assert (paper.bisim_pairing, paper.kl_free_nats, paper.kl_balance) == ("same_action", 3.0, 0.5)
    assert paper.bisim_coef > 0 and paper.world_model.decoder is None
    assert models["dreamer"].bisim_coef == 0 and models["dreamer"].world_model.decoder is not None
    assert models["hybrid"].bisim_coef > 0 and models["hybrid"].world_model.decoder is not None
    assert models["reward-only"].bisim_coef == 0 and models["reward-only"].world_model.decoder is None
    mean = models["dbd-mean"]
    assert (mean.bisim_latent, mean.bisim_coef, mean.kl_free_nats, mean.kl_balance) == ("mean", 0.05, 0.0, 0.8)
    dbc = models["dbd-dbc"]
    assert (dbc.bisim_latent, dbc.bisim_reward_scale, dbc.bisim_pairing, dbc.bisim_coef) == ("mean", 100.0, "own_action", 0.5)
    assert (dbc.kl_free_nats, dbc.kl_balance) == (3.0, 0.5)  # DBD's default before its KL changed
    v3 = models["dbd-v3kl"]  # DreamerV3's 0.5 dynamics + 0.1 representation loss, 1 free nat
    assert v3.kl_coef * v3.kl_balance == pytest.approx(0.5) and v3.kl_coef * (1 - v3.kl_balance) == pytest.approx(0.1)
    assert v3.kl_free_nats == 1.0 and v3.bisim_coef == defaults["bisim_coef"]
    assert mean.world_model.decoder is None and dbc.world_model.decoder is None
    for model in models.values():
        assert model.batch_size == bench.QUICK["batch_size"] and model.sequence_length == bench.QUICK["sequence_length"]
        assert model.policy.deter_size == bench.QUICK["deter_size"]


def test_arguments(bench, tmp_path, capsys):
    args = bench.parse_args(["--out", str(tmp_path)])
    assert {name: getattr(args, name) for name in bench.FULL} == bench.FULL
    assert args.env == [ENV] and args.models == list(bench.MODELS) and args.seeds == [0, 1, 2]
    assert args.action_repeat == 8
    args = bench.parse_args(["--quick", "--out", str(tmp_path), "--gradient-steps", "7"])
    assert args.gradient_steps == 7 and args.train_steps == bench.QUICK["train_steps"]
    for bad, message in (
        (["--env", "cartpole"], "env_id must name"),
        (["--batch-size", "0"], "--batch-size must be >= 1"),
        (["--threads", "0"], "--threads must be >= 1"),
        (["--models", "dbc"], "invalid choice"),
        (["--train-steps", "10"], "must be at least --sequence-length"),
    ):
        with pytest.raises(SystemExit):
            bench.parse_args(["--out", str(tmp_path), *bad])
        assert message in capsys.readouterr().err


def test_time_steps_estimate(bench, tmp_path, capsys):
    bench.main(["--quick", "--out", str(tmp_path), "--models", "dbd", "--seeds", "0", "1", "--time-steps", "1"])
    timing = json.loads((tmp_path / "timing.json").read_text())
    for kind in ("wall", "cpu"):
        step = timing["models"]["dbd"]["step"][kind]
        assert step > 0 and timing["collection_per_entry"][kind] > 0 and timing["models"]["dbd"]["evaluation"][kind] > 0
        assert timing["estimated_seconds_per_env"][kind] > 2 * bench.QUICK["gradient_steps"] * step
        assert timing["estimated_seconds_per_env_median"][kind] >= timing["estimated_seconds_per_env"][kind]
    assert "estimated full run per env" in capsys.readouterr().out
    assert not (tmp_path / "results.json").exists()


def test_a_second_run_merges_its_models_with_their_provenance(bench, tmp_path):
    bench.main(["--quick", "--out", str(tmp_path), "--models", "reward-only", "--seeds", "0"])
    first = json.loads((tmp_path / "results.json").read_text())["results"][ENV]["reward-only"]
    bench.main(["--quick", "--out", str(tmp_path), "--models", "dbd", "--seeds", "0"])
    output = json.loads((tmp_path / "results.json").read_text())
    assert list(output["results"][ENV]) == ["dbd", "reward-only"]  # the order of MODELS
    assert output["results"][ENV]["reward-only"] == first
    assert output["provenance"] == {ENV: {"dbd": 1, "reward-only": 0}}
    assert [run["models"] for run in output["runs"]] == [
        {"reward-only": {"class": "DBD", "bisim_coef": 0.0}},
        {"dbd": {"class": "DBD"}},
    ]
    assert all(run["commit"] for run in output["runs"])
    readme = (tmp_path / "README.md").read_text()
    assert "0. `python scripts/benchmark_representation.py --quick" in readme and "| dbd | 1 | " in readme
    with np.load(tmp_path / f"{ENV}-scatter.npz") as scatter:
        assert sorted(scatter.files) == ["bisim/dbd", "bisim/reward-only", "latent/dbd", "latent/reward-only"]
    # Runs of other sizes are not mixed into one table; --fresh starts a new file.
    with pytest.raises(SystemExit, match="other gradient_steps"):
        bench.main(["--quick", "--out", str(tmp_path), "--models", "dbd", "--seeds", "0", "--gradient-steps", "3"])
    bench.main(["--quick", "--out", str(tmp_path), "--models", "dbd", "--seeds", "0", "--gradient-steps", "3", "--fresh"])
    assert list(json.loads((tmp_path / "results.json").read_text())["results"][ENV]) == ["dbd"]


def test_a_trajectory_without_varied_rewards_is_refused_before_any_model_is_fitted(bench, tmp_path):
    # --quick's 40 entries of the sparse swing-up never reach the upright pole that alone is rewarded.
    with pytest.raises(SystemExit, match=r"every reward of the 40-entry cartpole-swingup_sparse trajectory of seed 0 is 0, "
                       r"so no reward error can be scored: collect more entries \(--train-steps\)"):  # fmt: skip
        bench.main(["--quick", "--env", "cartpole-swingup_sparse", "--out", str(tmp_path), "--models", "dbd", "--seeds", "0"])
    assert not (tmp_path / "results.json").exists()


def test_a_row_from_a_run_before_a_metric_existed_shows_a_dash(bench, tmp_path):
    measured = {metric: {"mean": 0.5, "std": 0.1, "values": [0.4, 0.6]} for metric in bench.TABLE_METRICS}
    earlier = {key: value for key, value in measured.items() if key not in ("prior_kl", "kl_below_floor")}
    results = {ENV: {"dbd": measured, "dreamer": earlier}}
    config = dict(command="python scripts/benchmark_representation.py", train_steps=1, eval_steps=1, gradient_steps=1)
    config.update(batch_size=1, sequence_length=1, seeds=[0], action_repeat=8, machine="m")
    bench.write_readme(tmp_path / "README.md", results, config)
    rows = {line.split(" | ")[0]: line for line in (tmp_path / "README.md").read_text().splitlines() if line.startswith("| ")}
    columns = ["| model", "run", *bench.TABLE_METRICS]
    dreamer = dict(zip(columns, rows["| dreamer"].removesuffix(" |").split(" | "), strict=True))
    assert dreamer["prior_kl"] == dreamer["kl_below_floor"] == "–" and dreamer["invariance_ratio"] == "0.5 ± 0.1"
    assert "–" not in rows["| dbd"]
    bench.plot_metrics(tmp_path / "metrics.png", ENV, results[ENV])
    assert (tmp_path / "metrics.png").read_bytes()[:8] == PNG_MAGIC


def test_merging_runs_hold_an_exclusive_lock(bench, tmp_path):
    import subprocess

    lock = tmp_path / ".results.lock"
    probe = (
        "import fcntl, sys\n"
        "file = open(sys.argv[1], 'a')\n"
        "try:\n    fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)\nexcept BlockingIOError:\n    sys.exit(3)\n"
    )
    with bench.exclusive(lock):
        assert subprocess.run([sys.executable, "-c", probe, str(lock)]).returncode == 3  # another process must wait
    assert subprocess.run([sys.executable, "-c", probe, str(lock)]).returncode == 0
