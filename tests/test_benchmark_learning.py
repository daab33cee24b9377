"""scripts/benchmark_learning.py: the settings it takes from an rl-zoo YAML block, seeds run side by side, the summary."""

import json
import os
import pathlib
import shlex
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from torch import nn

from sb3_dbd import DBD
from conftest import TINY_ALGO_KWARGS

ROOT = pathlib.Path(__file__).resolve().parents[1]
CPU_CONFIG = ROOT / "zoo_configs" / "dbd_cpu.yml"
DREAMER_CPU_CONFIG = ROOT / "zoo_configs" / "dreamer_cpu.yml"
STATE_TASK = "cartpole-swingup-state"
STATE_ID = "sb3_dbd/cartpole-swingup-state-v0"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SUMMARY_KEYS = {
    "task", "env_id", "eval_env_id", "policy", "frames", "action_repeat", "steps", "eval_freq", "eval_episodes",
    "seeds", "env_kwargs", "hyperparams", "algos", "command", "commit", "machine", "started", "finished",
}  # fmt: skip
ALGO_KEYS = {"class", "zoo_config", "overrides", "returns", "seconds", "curve", "return_mean", "return_std", "iqm", "iqm_ci95"}
# Tiny networks, a first train() call after 75 steps and a second after 100.
TINY_SCHEDULE = {**TINY_ALGO_KWARGS, "learning_starts": 50, "train_freq": 25}


def test_zoo_block_splits_algorithm_and_experiment_keys(learning):
    kwargs, experiment = learning.zoo_block(CPU_CONFIG, "Pendulum-v1")
    assert experiment == {"n_timesteps": 10_000.0, "policy": "MlpPolicy"}
    assert kwargs["kl_free_nats"] == 0.0 and kwargs["bisim_latent"] == "mean" and kwargs["bisim_coef"] == 0.05
    assert kwargs["policy_kwargs"] == dict(deter_size=64, stoch_size=16, rssm_hidden_size=64, hidden_size=64)


def test_zoo_block_resolves_merged_anchors_and_evaluates_policy_kwargs(learning):
    kwargs, experiment = learning.zoo_block(CPU_CONFIG, "sb3_dbd/cartpole-balance-video-train-v0")
    assert experiment["env_kwargs"] == {"action_repeat": 8} and experiment["policy"] == "CnnPolicy"
    assert "frame_stack" not in experiment
    assert kwargs["train_freq"] == 125 and kwargs["gradient_steps"] == 100  # from the shared anchor
    assert kwargs["auxiliary_losses"] == {"self_prediction": {"horizon": 5, "coef": 10.0}, "return_prediction": {"horizon": 8}}
    assert kwargs["bisim_coef"] == 0.5 and kwargs["image_shift"] == 4
    assert kwargs["policy_kwargs"]["activation_fn"] is nn.ELU and kwargs["policy_kwargs"]["deter_size"] == 64
    assert not set(kwargs) & set(learning.ZOO_KEYS)


def test_zoo_block_errors_name_the_file_and_the_missing_id(learning, tmp_path):
    with pytest.raises(ValueError, match=r"dbd_cpu.yml: no block for 'Walker-v9' \(blocks: .*Pendulum-v1"):
        learning.zoo_block(CPU_CONFIG, "Walker-v9")
    broken = tmp_path / "broken.yml"
    broken.write_text("Pendulum-v1: [unclosed\n")
    with pytest.raises(ValueError, match=r"broken\.yml: not a readable YAML file"):
        learning.zoo_block(broken, "Pendulum-v1")
    with pytest.raises(ValueError, match=r"missing\.yml: not a readable YAML file"):
        learning.zoo_block(tmp_path / "missing.yml", "Pendulum-v1")


def test_main_runs_the_block_with_command_line_overrides(learning, tmp_path, monkeypatch, capsys):
    calls = []

    def fake_run(task, algo, steps, *args, frame_stack, **kwargs):
        calls.append(dict(task=task, algo=algo, steps=steps, hyperparams=args[3], env_kwargs=args[4], frame_stack=frame_stack))
        return [dict(steps=steps, seconds=1.0, mean=0.0, std=0.0)]

    monkeypatch.setattr(learning, "run", fake_run)
    argv = ["benchmark_learning.py", "cartpole-balance", "--algos", "dbd", "--out", str(tmp_path)]
    monkeypatch.setattr(sys, "argv", [*argv, "--zoo-config", str(CPU_CONFIG), "--hyperparams", "{'batch_size': 8}"])
    learning.main()
    (call,) = calls
    assert call["steps"] == 12_500 and call["frame_stack"] == 1  # the block's n_timesteps, no frame_stack
    assert call["env_kwargs"] == {"action_repeat": 8}  # and its env_kwargs
    assert call["task"]["kwargs"]["image_shift"] == 4
    assert call["hyperparams"] == {"batch_size": 8}
    monkeypatch.setattr(
        sys, "argv", [*argv, "--zoo-config", str(CPU_CONFIG), "--steps", "500", "--eval-freq", "250", "--frame-stack", "1"]
    )
    learning.main()
    assert calls[-1]["steps"] == 500 and calls[-1]["frame_stack"] == 1
    monkeypatch.setattr(sys, "argv", [*argv, "--zoo-config", str(CPU_CONFIG), "--env-kwargs", "{'action_repeat': 4}"])
    learning.main()
    assert calls[-1]["env_kwargs"] == {"action_repeat": 4}  # replaced, as rl_zoo3's --env-kwargs replaces them
    monkeypatch.setattr(sys, "argv", argv)
    learning.main()
    assert calls[-1]["env_kwargs"] == {} and calls[-1]["task"]["kwargs"] == learning.TASKS["cartpole-balance"]["kwargs"]
    monkeypatch.setattr(sys, "argv", [*argv, "--zoo-config", str(tmp_path / "none.yml")])
    with pytest.raises(SystemExit):
        learning.main()
    assert "none.yml: not a readable YAML file" in capsys.readouterr().err


def test_the_state_task_runs_each_algo_with_its_block_and_summarises_the_seeds(learning, tmp_path, monkeypatch):
    calls = []

    def fake_run(task, algo, steps, eval_freq, n_eval_episodes, seed, hyperparams, env_kwargs, **kwargs):
        calls.append(dict(task=task, algo=algo, steps=steps, eval_freq=eval_freq, episodes=n_eval_episodes, seed=seed))
        calls[-1].update(env_kwargs=env_kwargs, frame_stack=kwargs["frame_stack"])
        evaluations = np.arange(eval_freq, steps + 1, eval_freq)
        offset = {"dbd": 0.0, "reward-only": 1.0, "dreamer": 2.0, "sac": 3.0}[algo]
        return [dict(steps=s, seconds=s / 10, mean=offset + 10 * seed + s / 1250, std=1.0) for s in evaluations]

    monkeypatch.setattr(learning, "run", fake_run)
    summary_path = tmp_path / "results" / "summary.json"
    argv = [STATE_TASK, "--algos", "dbd", "reward-only", "dreamer", "sac", "--seeds", "0", "1", "--out", str(tmp_path)]
    learning.main([*argv, "--summary", str(summary_path)])
    assert [(call["algo"], call["seed"]) for call in calls] == [  # seed by seed
        (algo, seed) for seed in (0, 1) for algo in ("dbd", "reward-only", "dreamer", "sac")
    ]
    for call in calls:  # 100k frames at the blocks' action repeat 8, an evaluation every 10k frames
        assert (call["steps"], call["eval_freq"], call["episodes"]) == (12_500, 1250, 10)
        assert call["env_kwargs"] == {"action_repeat": 8} and call["frame_stack"] == 1
        assert call["task"]["policy"] == "MlpPolicy" and call["task"]["train_env"] == STATE_ID
    kwargs = {call["algo"]: call["task"]["kwargs"] for call in calls}
    assert kwargs["dbd"] == kwargs["reward-only"] == learning.zoo_block(CPU_CONFIG, STATE_ID)[0]
    assert kwargs["dreamer"] == learning.zoo_block(DREAMER_CPU_CONFIG, STATE_ID)[0]
    assert kwargs["dbd"]["gradient_steps"] == 100 and kwargs["dreamer"]["reconstruction_coef"] == 1.0
    assert (tmp_path / STATE_TASK / "reward-only" / "seed1" / "curve.csv").is_file()

    summary = json.loads(summary_path.read_text())
    assert set(summary) == SUMMARY_KEYS and list(summary["algos"]) == ["dbd", "reward-only", "dreamer", "sac"]
    assert (summary["frames"], summary["action_repeat"], summary["steps"], summary["eval_freq"]) == (100_000, 8, 12_500, 1250)
    assert summary["seeds"] == [0, 1] and summary["env_id"] == STATE_ID
    assert summary["command"] == "python scripts/benchmark_learning.py " + " ".join([*argv, "--summary", str(summary_path)])
    dbd = summary["algos"]["dbd"]
    assert set(dbd) == ALGO_KEYS and dbd["class"] == "DBD" and dbd["zoo_config"] == "zoo_configs/dbd_cpu.yml"
    assert dbd["curve"]["frames"] == list(range(10_000, 100_001, 10_000))
    assert dbd["curve"]["returns"][1] == pytest.approx([10 + k for k in range(1, 11)])
    assert dbd["curve"]["mean"] == pytest.approx([5 + k for k in range(1, 11)]) and dbd["returns"] == [10.0, 20.0]
    assert summary["algos"]["reward-only"]["overrides"] == {"bisim_coef": 0.0}
    assert summary["algos"]["dreamer"]["zoo_config"] == "zoo_configs/dreamer_cpu.yml"
    sac = {key: value for key, value in summary["algos"]["sac"].items() if key not in ("iqm", "iqm_ci95", "return_std")}
    assert sac | {"curve": None} == dict(
        {"class": "SAC", "zoo_config": None, "overrides": {}, "curve": None},
        returns=[13.0, 23.0],
        seconds=[1250.0] * 2,
        return_mean=18.0,
    )
    # Two seeds: the IQM is their mean, and the bootstrap can only draw the two returns.
    assert summary["algos"]["sac"]["iqm"] == 18.0 and summary["algos"]["sac"]["iqm_ci95"] == [13.0, 23.0]
    assert summary["algos"]["sac"]["return_std"] == pytest.approx(np.std([13.0, 23.0], ddof=1))
    assert (summary_path.parent / "curves.png").read_bytes()[:8] == PNG_MAGIC

    # scripts/plot_learning.py draws it again from the summary
    plot_learning = sys.modules["plot_learning"]
    again = tmp_path / "again.png"
    plot_learning.main(["--summary", str(summary_path), "--out", str(again), "--baseline", "random=5"])
    assert again.read_bytes()[:8] == PNG_MAGIC
    figure = plot_learning.plot_summary(summary)
    labels = [line.get_label() for line in figure.axes[0].get_lines() if not line.get_label().startswith("_")]
    assert labels == [f"{algo}, {what}" for algo in summary["algos"] for what in ("each seed", "mean of 2")]
    assert figure.axes[0].get_xlabel().startswith("frames")
    (tmp_path / "other.json").write_text('{"algos": {}}')
    with pytest.raises(SystemExit, match=r"other\.json: missing \['task', 'frames', 'action_repeat', 'seeds'\]"):
        plot_learning.main(["--summary", str(tmp_path / "other.json"), "--out", str(again)])
    with pytest.raises(SystemExit, match=r"curve\.csv: not a readable JSON file"):
        plot_learning.main(["--summary", str(tmp_path / STATE_TASK / "dbd" / "seed0" / "curve.csv"), "--out", str(again)])


def test_resume_keeps_the_finished_curves_and_remakes_the_rest(learning, tmp_path, monkeypatch, capsys):
    calls = []

    def fake_run(task, algo, steps, eval_freq, n_eval_episodes, seed, hyperparams, env_kwargs, **kwargs):
        calls.append((algo, seed))
        return [dict(steps=s, seconds=1.0, mean=float(seed), std=0.0) for s in range(eval_freq, steps + 1, eval_freq)]

    monkeypatch.setattr(learning, "run", fake_run)
    tiny = [STATE_TASK, "--steps", "100", "--eval-freq", "50", "--out", str(tmp_path)]
    learning.main([*tiny, "--algos", "dbd", "sac", "--seeds", "0", "--no-summary"])
    assert calls == [("dbd", 0), ("sac", 0)]
    stopped = tmp_path / STATE_TASK / "dbd" / "seed1"  # a run stopped after its first evaluation
    stopped.mkdir(parents=True)
    learning.write_curve(stopped / "curve.csv", [dict(steps=50, seconds=1.0, mean=9.0, std=0.0)])
    calls.clear()
    learning.main([*tiny, "--algos", "dbd", "sac", "--seeds", "0", "1", "--resume", "--summary", str(tmp_path / "s.json")])
    assert calls == [("dbd", 1), ("sac", 1)]
    assert "[kept]   dbd seed 0: 0.0 ± 0.0 after 100 steps" in capsys.readouterr().out
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["algos"]["dbd"]["returns"] == [0.0, 1.0] and summary["algos"]["sac"]["curve"]["steps"] == [50, 100]

    with pytest.raises(SystemExit):  # curves of another schedule are not mixed in
        learning.main([*tiny, "--algos", "dbd", "--seeds", "0", "--resume", "--eval-freq", "25", "--no-summary"])
    assert "was evaluated at steps [50, 100], not every 25 up to 100" in capsys.readouterr().err


def test_resume_keeps_a_baseline_policy_evaluated_once_at_step_0(learning, tmp_path, monkeypatch, capsys):
    calls = []

    def fake_run(task, algo, steps, eval_freq, n_eval_episodes, seed, hyperparams, env_kwargs, **kwargs):
        calls.append((algo, seed))
        if algo in learning.BASELINE_POLICIES:
            return [dict(steps=0, seconds=0.0, mean=7.0, std=1.0)]
        return [dict(steps=s, seconds=1.0, mean=float(seed), std=0.0) for s in range(eval_freq, steps + 1, eval_freq)]

    monkeypatch.setattr(learning, "run", fake_run)
    tiny = [STATE_TASK, "--steps", "100", "--eval-freq", "50", "--out", str(tmp_path), "--seeds", "0"]
    learning.main([*tiny, "--algos", "dbd", "random", "--no-summary"])
    calls.clear()
    learning.main([*tiny, "--algos", "dbd", "random", "--resume", "--summary", str(tmp_path / "s.json")])
    assert calls == []
    assert "[kept]   random seed 0: 7.0 ± 1.0 after 0 steps" in capsys.readouterr().out
    assert json.loads((tmp_path / "s.json").read_text())["algos"]["random"]["returns"] == [7.0]

    stray = tmp_path / STATE_TASK / "random" / "seed0" / "curve.csv"  # a baseline's curve with a learner's steps
    learning.write_curve(stray, [dict(steps=50, seconds=1.0, mean=7.0, std=1.0)])
    with pytest.raises(SystemExit):
        learning.main([*tiny, "--algos", "random", "--resume", "--no-summary"])
    assert "was evaluated at steps [50], not once at step 0" in capsys.readouterr().err


def test_reward_only_is_dbd_without_the_bisimulation_term_whatever_the_overrides(learning):
    algo_class, kwargs = learning.algorithm("reward-only", {"bisim_coef": 0.5, "batch_size": 16}, {"bisim_coef": 2.0})
    assert algo_class is DBD and kwargs == {"bisim_coef": 0.0, "batch_size": 16}
    assert learning.algorithm("dbd", {"bisim_coef": 0.5}, {"batch_size": 8})[1] == {"bisim_coef": 0.5, "batch_size": 8}


def test_action_repeat_comes_from_the_env_kwargs_the_registration_or_the_factory(learning):
    assert learning.action_repeat(STATE_ID, {"action_repeat": 8}) == 8
    assert learning.action_repeat(STATE_ID, {}) == 2  # make_state_env's default
    assert learning.action_repeat(learning.STATE_ENV_ID, {}) == 8  # make_state_cartpole's default
    assert learning.action_repeat("Pendulum-v1", {}) == 1  # takes none


def test_seed_is_the_single_seed_form_of_seeds(learning):
    args, _ = learning.parse_args(["pendulum", "--seed", "3"])
    assert args.seeds == [3] and args.jobs == 1 and args.summary is None


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--jobs", "0"], "argument --jobs: must be at least 1, got 0"),
        (["--steps", "-5"], "argument --steps: must be at least 1, got -5"),
        (["--seeds"], "--seeds/--seed: expected at least one argument"),
        (["--seeds", "0", "1", "0"], "--seeds 0 1 0: each seed once"),
        (["--algos", "dbd", "sac", "dbd"], "--algos dbd sac dbd: each algo once"),
        (["--algos", "ppo"], "invalid choice: 'ppo'"),
        (["--steps", "1000", "--eval-freq", "2000"], "--eval-freq 2000 is more than the 1000 agent steps of a run"),
        (["--steps", "1000"], "--eval-freq 1250 is more than the 1000 agent steps"),  # the task's 10k frames
        (["--hyperparams", "[1]"], "expected a dict literal"),
        (["--env-kwargs", "{'action_repeat':"], "not a Python literal"),
        (["--summary", "s.json", "--no-summary"], "not allowed with argument"),
    ],
)
def test_argument_errors_say_what_is_wrong(learning, capsys, extra, message):
    with pytest.raises(SystemExit) as exit_info:
        learning.main([STATE_TASK, "--algos", "dbd", *extra] if "--algos" not in extra else [STATE_TASK, *extra])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_each_run_is_this_script_for_one_algo_and_seed_with_one_thread_niced(learning, tmp_path):
    args, _ = learning.parse_args([STATE_TASK, "--algos", "dbd", "sac", "--seeds", "4", "5", "--jobs", "2", "--tag=-a"])
    args.out = tmp_path
    plan = learning.plan_runs(args)
    command = learning.run_command(args, plan, "sac", 5)
    assert command[:6] == [
        sys.executable,
        str(ROOT / "scripts" / "benchmark_learning.py"),
        STATE_TASK,
        "--algos",
        "sac",
        "--seeds=5",
    ]
    assert {"--jobs=1", "--threads=1", "--nice=10", "--no-summary", "--steps=12500", "--eval-freq=1250"} <= set(command)
    assert {"--tag=-a", "--env-kwargs={'action_repeat': 8}", f"--out={tmp_path}"} <= set(command)
    child, _ = learning.parse_args(command[2:])
    assert (child.algos, child.seeds, child.tag, child.env_kwargs, child.hyperparams) == (
        ["sac"],
        [5],
        "-a",
        {"action_repeat": 8},
        {},
    )
    assert learning.run_folder(child, "sac", 5) == tmp_path / STATE_TASK / "sac-a" / "seed5"
    words = ["python", "x.py", "--hyperparams", "{'policy_kwargs': {'hidden_size': 16}}", "--tag=-a", 'a"b', "/tmp/x y"]
    line = learning.shell_line(words)  # the summary's command, as one would type it
    assert shlex.split(line) == words and "--hyperparams \"{'policy_kwargs': {'hidden_size': 16}}\"" in line


def test_algos_whose_blocks_differ_in_the_env_are_refused(learning, tmp_path, monkeypatch, capsys):
    other = tmp_path / "dreamer.yml"
    other.write_text(f"{STATE_ID}:\n  env_kwargs: {{action_repeat: 2}}\n  n_timesteps: 12500\n  policy: MlpPolicy\n")
    task = learning.TASKS[STATE_TASK]
    monkeypatch.setitem(learning.TASKS, STATE_TASK, {**task, "zoo_configs": {**task["zoo_configs"], "dreamer": other}})
    with pytest.raises(SystemExit):
        learning.main([STATE_TASK, "--algos", "dbd", "dreamer"])
    err = capsys.readouterr().err
    assert "dreamer.yml's block for 'sb3_dbd/cartpole-swingup-state-v0' differs from" in err
    assert "dbd_cpu.yml's in ['env_kwargs']" in err


@pytest.mark.slow  # four processes, each importing torch and SB3: about 30 s on 2 quiet cores
def test_tiny_runs_two_at_a_time_write_their_curves_and_the_summary(learning, tmp_path):
    summary_path = tmp_path / "summary.json"
    out = tmp_path / "runs"
    runs = [STATE_TASK, "--algos", "reward-only", "sac", "--seeds", "0", "1", "--jobs", "2", "--nice", "0"]
    tiny = ["--steps", "100", "--eval-freq", "50", "--eval-episodes", "1", "--hyperparams", repr(TINY_SCHEDULE)]
    learning.main([*runs, *tiny, "--out", str(out), "--summary", str(summary_path)])
    summary = json.loads(summary_path.read_text())
    assert set(summary) == SUMMARY_KEYS and list(summary["algos"]) == ["reward-only", "sac"]
    assert (summary["frames"], summary["action_repeat"], summary["seeds"]) == (800, 8, [0, 1])
    assert "2 run(s) at a time, 1 torch thread(s) each, load average" in summary["machine"]
    for algo, entry in summary["algos"].items():
        assert set(entry) == ALGO_KEYS
        assert entry["curve"]["frames"] == [400, 800] and entry["curve"]["steps"] == [50, 100]
        curves = [pd.read_csv(out / STATE_TASK / algo / f"seed{seed}" / "curve.csv") for seed in (0, 1)]
        for seed, curve in enumerate(curves):
            assert entry["curve"]["returns"][seed] == pytest.approx(curve["mean"].tolist())
            assert entry["returns"][seed] == pytest.approx(curve["mean"].iloc[-1])
            assert entry["seconds"][seed] == pytest.approx(curve["seconds"].iloc[-1])
            assert (out / STATE_TASK / algo / f"seed{seed}" / "log.txt").is_file()
            assert (out / STATE_TASK / algo / f"seed{seed}" / "model.zip").is_file() == (algo != "sac")
        assert entry["curve"]["mean"] == pytest.approx(np.mean(entry["curve"]["returns"], axis=0))
    # Whether the prior trains: NaN before the first train() call (after step 75), then DBD.train()'s means.
    prior = pd.read_csv(out / STATE_TASK / "reward-only" / "seed0" / "curve.csv")
    assert np.isnan(prior["kl_below_floor"].iloc[0]) and prior["kl_below_floor"].iloc[-1] == 0.0  # kl_free_nats=0
    assert prior["prior_grad_norm"].iloc[-1] > 0 and np.isfinite(prior["open_loop_reward_error"].iloc[-1])
    assert np.isnan(prior["open_loop_reward_error_5"].iloc[0]) and np.isfinite(prior["open_loop_reward_error_15"].iloc[-1])
    assert prior["value_return_correlation"].between(-1, 1).all() and np.isfinite(prior["critic_value"]).all()
    assert pd.read_csv(out / STATE_TASK / "sac" / "seed1" / "curve.csv")["kl_below_floor"].isna().all()
    model = DBD.load(out / STATE_TASK / "reward-only" / "seed1" / "model.zip", device="cpu")
    assert model.bisim_coef == 0.0 and model.observation_space.shape == (5,)
    assert (tmp_path / "curves.png").read_bytes()[:8] == PNG_MAGIC


def test_value_calibration_scores_the_first_half_of_each_finished_episode(learning):
    # gamma 0.5, rewards 1: the returns that followed are 1.875, 1.75, 1.5 and 1; the first half is t = 0, 1.
    values, rewards, dones = [1.0, 2.0, 3.0, 4.0, 9.0], [1.0] * 5, [False, False, False, True, False]
    calibration = learning.value_calibration(values, rewards, dones, gamma=0.5)
    assert calibration == pytest.approx(
        dict(critic_value=1.5, return_that_followed=1.8125, value_return_correlation=-1.0)
    )  # the unfinished episode (the last step) is left out
    assert all(np.isnan(v) for v in learning.value_calibration([1.0], [1.0], [False], 0.9).values())
    assert np.isnan(learning.value_calibration([1.0, 1.0], [1.0, 0.0], [False, True], 0.9)["value_return_correlation"])
    with pytest.raises(ValueError, match="one value, reward and done per step: got 2, 1 and 1"):
        learning.value_calibration([1.0, 2.0], [1.0], [True], 0.9)


@pytest.mark.parametrize(
    "task, obs_dim", [("cartpole-swingup_sparse-state", 5), ("cartpole-swingup_sparse-state-noise32", 37)]
)
def test_the_sparse_state_tasks_run_their_blocks_into_their_results_folders(learning, task, obs_dim):
    entry = learning.TASKS[task]
    assert entry["summary"] == ROOT / "docs" / "results" / task / "summary.json"
    assert entry["train_env"] == entry["eval_env"] == f"sb3_dbd/{task}-v0" and entry["frames"] == 100_000
    kwargs, experiment = learning.zoo_block(CPU_CONFIG, entry["train_env"])
    assert experiment["env_kwargs"] == {"action_repeat": 8} and kwargs["gradient_steps"] == 100
    assert learning.zoo_block(DREAMER_CPU_CONFIG, entry["train_env"])[0]["reconstruction_coef"] == 1.0
    env = gym.make(entry["train_env"], **experiment["env_kwargs"])
    assert env.observation_space.shape == (obs_dim,)
    env.close()


def test_the_pixel_task_at_action_repeat_8_runs_the_pixel_blocks_on_the_state_blocks_schedule(learning, tmp_path, monkeypatch):
    calls = []

    def fake_run(task, algo, steps, eval_freq, n_eval_episodes, seed, hyperparams, env_kwargs, **kwargs):
        calls.append(dict(task=task, algo=algo, steps=steps, eval_freq=eval_freq, env_kwargs=env_kwargs))
        return [dict(steps=s, seconds=1.0, mean=1.0, std=0.0) for s in range(eval_freq, steps + 1, eval_freq)]

    monkeypatch.setattr(learning, "run", fake_run)
    summary_path = tmp_path / "summary.json"
    argv = ["cartpole-swingup-ar8", "--algos", "dbd", "dreamer", "random", "--out", str(tmp_path)]
    learning.main([*argv, "--summary", str(summary_path)])
    pixel_id = "sb3_dbd/cartpole-swingup-video-train-v0"
    by_algo = {call["algo"]: call for call in calls}
    for algo, config in (("dbd", CPU_CONFIG), ("dreamer", DREAMER_CPU_CONFIG)):
        call = by_algo[algo]
        assert (call["steps"], call["eval_freq"], call["env_kwargs"]) == (12_500, 1250, {"action_repeat": 8})
        assert call["task"]["policy"] == "CnnPolicy" and call["task"]["eval_env"] == "sb3_dbd/cartpole-swingup-video-test-v0"
        block = learning.zoo_block(config, pixel_id)[0]
        assert {key: block[key] for key in learning.AR8_SCHEDULE} == learning.AR8_SCHEDULE  # the block's own now
        assert call["task"]["kwargs"] == {**block, **learning.AR8_SCHEDULE}
    # 100 updates per 125 agent steps of 8 frames: Dreamer v1's 100 per 1,000 frames, as in the state blocks
    state_block = learning.zoo_block(CPU_CONFIG, STATE_ID)[0]
    assert {key: state_block[key] for key in learning.AR8_SCHEDULE} == learning.AR8_SCHEDULE
    assert by_algo["random"]["env_kwargs"] == {"action_repeat": 8}
    summary = json.loads(summary_path.read_text())
    assert (summary["frames"], summary["action_repeat"], summary["env_kwargs"]) == (100_000, 8, {"action_repeat": 8})
    assert summary["algos"]["dbd"]["overrides"] == learning.AR8_SCHEDULE
    assert summary["algos"]["random"]["overrides"] == {}
    assert (
        learning.TASKS["cartpole-swingup-ar8"]["summary"]
        == ROOT / "docs" / "results" / "cartpole-swingup-ar8" / "summary.json"
    )


TINY_PENDULUM_HYPERPARAMS = (
    "{'learning_starts': 50, 'train_freq': 50, 'gradient_steps': 2, 'batch_size': 4, 'sequence_length': 8, "
    "'buffer_size': 1000, 'policy_kwargs': {'deter_size': 8, 'stoch_size': 4, 'rssm_hidden_size': 8, 'hidden_size': 8}}"
)


def test_a_killed_run_goes_on_from_its_checkpoint_with_every_evaluation_once_and_the_same_updates(tmp_path):
    script = ROOT / "scripts" / "benchmark_learning.py"
    command = [sys.executable, str(script), "pendulum", "--algos", "dbd", "--seeds", "0", "--steps", "400"]
    command += ["--eval-freq", "100", "--eval-episodes", "1", "--checkpoint-every", "1", "--no-summary"]
    command += ["--threads", "1", "--hyperparams", TINY_PENDULUM_HYPERPARAMS]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    whole = subprocess.run([*command, "--out", str(tmp_path / "whole")], env=env, capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr[-2000:]
    folder = tmp_path / "killed" / "pendulum" / "dbd" / "seed0"
    marker = folder / "checkpoint" / "checkpoint.json"
    process = subprocess.Popen(
        [*command, "--out", str(tmp_path / "killed")], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and process.poll() is None:
        if marker.is_file() and json.loads(marker.read_text())["steps"] >= 200:
            break
        time.sleep(0.05)
    process.kill()  # mid-run, as a preempted machine stops it
    process.wait()
    killed_at = json.loads(marker.read_text())
    assert 200 <= killed_at["steps"] < 400 and not (folder / "curve.csv").exists()
    resumed = subprocess.run(
        [*command, "--out", str(tmp_path / "killed"), "--resume"], env=env, capture_output=True, text=True, timeout=600
    )
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert f"resumed at {killed_at['steps']} steps" in resumed.stdout
    curve = pd.read_csv(folder / "curve.csv")
    assert curve["steps"].tolist() == [100, 200, 300, 400]  # every evaluation once
    assert curve["seconds"].is_monotonic_increasing and curve["seconds"].iloc[-1] > killed_at["seconds"]
    assert curve["mean"].tolist()[: len(killed_at["rows"])] == [row["mean"] for row in killed_at["rows"]]
    model, reference = (
        DBD.load(folder / "model.zip"),
        DBD.load(tmp_path / "whole" / "pendulum" / "dbd" / "seed0" / "model.zip"),
    )
    assert model.num_timesteps == reference.num_timesteps == 400
    assert model._n_updates == reference._n_updates > killed_at["n_updates"]
    assert not (folder / "checkpoint").exists()  # removed once the run finished


def test_the_clean_pixel_300k_video_and_main_job_tasks_run_the_cpu_pixel_blocks(learning, tmp_path, monkeypatch):
    calls = []

    def fake_run(task, algo, steps, eval_freq, n_eval_episodes, seed, hyperparams, env_kwargs, **kwargs):
        calls.append(dict(task=task, algo=algo, steps=steps, eval_freq=eval_freq, env_kwargs=env_kwargs))
        return [dict(steps=s, seconds=1.0, mean=1.0, std=0.0) for s in range(eval_freq, steps + 1, eval_freq)]

    monkeypatch.setattr(learning, "run", fake_run)
    learning.main(["cartpole-swingup-pixels", "--algos", "dbd", "sac", "--out", str(tmp_path), "--no-summary"])
    dbd, sac = calls
    assert (dbd["steps"], dbd["eval_freq"], dbd["env_kwargs"]) == (12_500, 1250, {"action_repeat": 8})
    assert dbd["task"]["train_env"] == dbd["task"]["eval_env"] == "sb3_dbd/cartpole-swingup-v0"
    block = learning.zoo_block(CPU_CONFIG, "sb3_dbd/cartpole-swingup-v0")[0]
    assert dbd["task"]["kwargs"] == block and block["image_shift"] == 4  # the blocks as they are
    assert sac["task"]["policy"] == "CnnPolicy"
    calls.clear()
    learning.main(["cartpole-swingup-video-300k", "--algos", "dbd", "--out", str(tmp_path), "--no-summary"])
    (video,) = calls
    assert (video["steps"], video["eval_freq"]) == (37_500, 6250)  # 300k frames, every 50k
    assert video["task"]["eval_env"] == "sb3_dbd/cartpole-swingup-video-test-v0"
    assert video["task"]["kwargs"]["buffer_size"] == 37_500  # every transition of the run
    calls.clear()
    learning.main(["cartpole-balance-pixels", "--algos", "dbd", "zero", "--out", str(tmp_path), "--no-summary"])
    main_job, zero = calls
    assert (main_job["steps"], main_job["eval_freq"], main_job["env_kwargs"]) == (12_500, 1250, {"action_repeat": 8})
    assert main_job["task"]["train_env"] == "sb3_dbd/cartpole-balance-video-train-v0"  # the README's command
    assert main_job["task"]["eval_env"] == "sb3_dbd/cartpole-balance-video-test-v0"
    assert main_job["task"]["kwargs"] == learning.zoo_block(CPU_CONFIG, "sb3_dbd/cartpole-balance-video-train-v0")[0]
    assert zero["algo"] == "zero"
    for task in ("cartpole-swingup-pixels", "cartpole-swingup-video-300k", "cartpole-balance-pixels"):
        assert learning.TASKS[task]["summary"] == ROOT / "docs" / "results" / task / "summary.json"


def test_sac_gets_a_replay_buffer_of_the_runs_transitions(learning, monkeypatch):
    built = {}

    class FakeSAC:
        def __init__(self, policy, env, seed, **kwargs):
            built.update(policy=policy, seed=seed, **kwargs)
            raise RuntimeError("built")

    monkeypatch.setattr(learning, "SAC", FakeSAC)
    task = dict(learning.TASKS["cartpole-swingup-state"], kwargs={})
    with pytest.raises(RuntimeError, match="built"):
        learning.run(task, "sac", 500, 250, 1, 0, {}, {})
    assert built == {"policy": "MlpPolicy", "seed": 0, "buffer_size": 500}


def test_the_summary_gives_each_algos_iqm_and_its_interval_beside_mean_and_std(learning, monkeypatch, capsys):
    algos = {"dbd": {"returns": [594.9, 664.2, 556.2]}, "sac": {"returns": [849.8, 855.6, 849.1]}}
    statistics = learning.return_statistics(algos)
    dbd = statistics["dbd"]
    assert dbd["return_mean"] == pytest.approx(np.mean([594.9, 664.2, 556.2]))
    assert dbd["return_std"] == pytest.approx(np.std([594.9, 664.2, 556.2], ddof=1))  # as the README's ± is
    assert dbd["iqm"] == pytest.approx(dbd["return_mean"])  # three runs: the interquartile mean keeps all three
    low, high = dbd["iqm_ci95"]
    assert 556.2 <= low < dbd["iqm"] < high <= 664.2
    assert learning.return_statistics(algos) == statistics  # a seeded bootstrap: the same intervals each time
    monkeypatch.setattr(learning.rliable_scores, "available", lambda: False)
    assert set(learning.return_statistics(algos)["sac"]) == {"return_mean", "return_std"}
    assert 'need rliable: pip install -e ".[report]"' in capsys.readouterr().out
