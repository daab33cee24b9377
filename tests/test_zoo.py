"""rl_zoo3 front end (train / enjoy / record), the zoo_configs files and scripts/run_grid.py."""

import argparse
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import yaml

from sb3_dbd import DBD
from sb3_dbd.callbacks import HeldOutEvalCallback
from sb3_dbd.evaluation import heldout_env_id
from sb3_dbd.envs import ENV_IDS, STATE_ENV_IDS
from sb3_dbd.packaged_configs import packaged_configs, resolve_conf_file
from sb3_dbd.zoo import ExperimentManager, ZooConfigError, check_hyperparameters, main, register

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
PIXEL_ID = "sb3_dbd/cartpole-balance-video-train-v0"
RUN_NAME = PIXEL_ID.replace("/", "-")
TINY_BLOCK = {
    "n_timesteps": 200,
    "batch_size": 4,
    "sequence_length": 8,
    "learning_starts": 100,
    "train_freq": 50,
    "gradient_steps": 2,
    "buffer_size": 2000,
    "imagination_horizon": 5,
    "policy_kwargs": "dict(deter_size=16, stoch_size=4, rssm_hidden_size=16, hidden_size=16, cnn_depth=4)",
}
# Short episodes everywhere (training, rl_zoo3's evaluation, enjoy and record read it back from args.yml).
SHORT_EPISODES = ["--env-kwargs", "max_episode_steps:50"]


def write_config(path: Path, env_id: str, **extra) -> Path:
    path.write_text(yaml.safe_dump({env_id: {**TINY_BLOCK, **extra}}))
    return path


def run(command: list[str], cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    result = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, f"{' '.join(command)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """One zoo training run on a pixel env with the held-out callback (the subprocess most tests share)."""
    root = tmp_path_factory.mktemp("zoo")
    callback = {"eval_freq": 100, "n_eval_episodes": 1, "eval_env_kwargs": {"max_episode_steps": 50}}
    config = write_config(
        root / "tiny.yml", PIXEL_ID, policy="CnnPolicy", callback=[{"sb3_dbd.callbacks.HeldOutEvalCallback": callback}]
    )
    command = [sys.executable, "-m", "sb3_dbd.zoo", "train", "--algo", "dbd", "--env", PIXEL_ID, "--conf-file", str(config)]
    command += ["-f", "logs", "--seed", "3", "--eval-freq", "100", "--eval-episodes", "1", "--num-threads", "1"]
    run(command + SHORT_EPISODES, cwd=root)
    return root


def test_train_writes_a_loadable_model_and_the_report_layout(trained):
    run_dir = trained / "logs" / "dbd" / f"{RUN_NAME}_1"
    model = DBD.load(run_dir / f"{RUN_NAME}.zip")  # no env needed
    assert model.num_timesteps == 200 and model.policy_kwargs["deter_size"] == 16
    obs = gym.make(PIXEL_ID).observation_space.sample().transpose(2, 0, 1)
    action, state = model.predict(obs[None], episode_start=np.ones(1, dtype=bool), deterministic=True)
    assert action.shape == (1, 1) and state[1].shape == (1, 4)

    info = json.loads((run_dir / "run.json").read_text())
    assert info["algo"] == "dbd" and info["env_id"] == PIXEL_ID and info["seed"] == 3 and info["action_repeat"] == 2
    progress = pd.read_csv(run_dir / "progress.csv")
    for column in ["time/total_timesteps", "train/world_model_loss", "eval/mean_reward", "eval/heldout/mean_reward"]:
        assert column in progress.columns, column
    for metric in ["mean_discounted_reward", "rank_correlation", "order_distance", "linear_probe_r2"]:
        assert progress[f"eval/heldout/{metric}"].notna().any(), metric
    with np.load(run_dir / "heldout_evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [100, 200])
        np.testing.assert_array_equal(data["ep_lengths"], [[50], [50]])
    with np.load(run_dir / "evaluations.npz") as data:
        assert data["results"].shape == (2, 1)
    with np.load(run_dir / "latents.npz") as data:
        assert data["latents"].shape == (50, 4) and data["states"].shape == (50, 4)


@pytest.mark.parametrize("train_id", STATE_ENV_IDS)
def test_a_state_id_has_no_heldout_env_id(train_id):
    assert heldout_env_id(train_id) is None


@pytest.mark.parametrize("train_id", ["sb3_dbd/cartpole-swingup-video-train-v0", "sb3_dbd/cartpole-swingup-v0"])
def test_a_pixel_id_has_its_video_test_counterpart(train_id):
    assert heldout_env_id(train_id) == "sb3_dbd/cartpole-swingup-video-test-v0"


def test_train_on_a_state_id_skips_the_heldout_evaluation_and_says_so_once(tmp_path):
    state_id = "sb3_dbd/cartpole-swingup_sparse-state-noise32-v0"
    callback = [{"sb3_dbd.callbacks.HeldOutEvalCallback": {"eval_freq": 50, "n_eval_episodes": 1}}]
    policy_kwargs = "dict(deter_size=16, stoch_size=4, rssm_hidden_size=16, hidden_size=16)"
    block = {"policy": "MlpPolicy", "n_timesteps": 100, "learning_starts": 1000, "policy_kwargs": policy_kwargs}
    config = write_config(tmp_path / "state.yml", state_id, **block, callback=callback)
    command = ["train", "--algo", "dbd", "--env", state_id, "--conf-file", str(config), "-f", str(tmp_path / "logs")]
    with pytest.warns(UserWarning, match="no held-out counterpart") as record:
        main([*command, "--seed", "0", "--num-threads", "1", "--eval-freq", "-1", "--log-interval", "1", *SHORT_EPISODES])
    skipped = [str(warning.message) for warning in record if "no held-out counterpart" in str(warning.message)]
    assert skipped == [
        f"HeldOutEvalCallback: {state_id} has no held-out counterpart (a state id: there are no distractor videos to "
        "hold out), so no held-out evaluation is run; pass eval_env_id to evaluate on another id"
    ]
    run_dir = tmp_path / "logs" / "dbd" / f"{state_id.replace('/', '-')}_1"
    assert DBD.load(run_dir / f"{state_id.replace('/', '-')}.zip").num_timesteps == 100
    assert not (run_dir / "heldout_evaluations.npz").exists() and not (run_dir / "latents.npz").exists()
    columns = pd.read_csv(run_dir / "progress.csv").columns
    assert "rollout/ep_rew_mean" in columns and not any(column.startswith("eval/heldout/") for column in columns)


def test_enjoy_runs_the_trained_model(trained):
    command = [str(BIN / "dbd-enjoy"), "--algo", "dbd", "--env", PIXEL_ID, "-f", "logs", "--no-render", "-n", "60"]
    result = run(command, cwd=trained)
    assert "Episode Reward" in result.stdout  # one 50-step episode finished


def test_record_writes_a_video(trained):
    command = [sys.executable, "-m", "sb3_dbd.zoo", "record", "--algo", "dbd", "--env", PIXEL_ID, "-f", "logs"]
    result = run([*command, "-n", "20", "-o", "videos"], cwd=trained)
    assert result.stdout.count("Loading logs/dbd/") == 1  # rl_zoo3 prints it twice
    videos = list((trained / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0


def test_train_requires_an_existing_conf_file(tmp_path, capsys):
    with pytest.raises(SystemExit) as error:
        main(["train", "--algo", "dbd", "--env", PIXEL_ID])
    assert error.value.code == 2
    assert "--conf-file is required (e.g. --conf-file dbd_cpu, a packaged config, or a path)" in capsys.readouterr().err
    with pytest.raises(SystemExit) as error:
        main(["train", "--algo", "dreamer", "--env", PIXEL_ID, "--conf-file", str(tmp_path / "missing.yml")])
    assert error.value.code == 2
    assert "missing.yml' is neither a file nor the name of a packaged config" in capsys.readouterr().err
    with pytest.raises(SystemExit) as error:
        main(["train", "--algo", "dreamer", "--env", PIXEL_ID, "--conf-file", "dreamer_cpuu"])
    message = capsys.readouterr().err
    assert "Did you mean 'dreamer_cpu'? Packaged: dbd, dbd_cpu, dreamer, dreamer_cpu, hybrid, hybrid_cpu." in message


def test_a_conf_file_name_finds_the_packaged_config_and_a_path_wins(tmp_path, monkeypatch):
    configs = packaged_configs()
    assert list(configs) == ["dbd", "dbd_cpu", "dreamer", "dreamer_cpu", "hybrid", "hybrid_cpu"]
    assert configs["dbd_cpu"].read_text() == (REPO / "zoo_configs" / "dbd_cpu.yml").read_text()
    assert resolve_conf_file("dbd_cpu") == resolve_conf_file("dbd_cpu.yml") == str(configs["dbd_cpu"])
    monkeypatch.chdir(tmp_path)
    (tmp_path / "dbd_cpu.yml").write_text("Pendulum-v1: {}\n")
    assert resolve_conf_file("dbd_cpu.yml") == "dbd_cpu.yml"  # a file of that name here wins
    assert resolve_conf_file("dbd_cpu") == str(configs["dbd_cpu"])
    with pytest.raises(ValueError, match=r"'dbd-cpu' is neither a file .* Did you mean 'dbd_cpu'\?"):
        resolve_conf_file("dbd-cpu")


def test_train_rejects_unknown_hyperparameters(tmp_path, capsys):
    config = write_config(tmp_path / "typo.yml", "Pendulum-v1", policy="MlpPolicy", bisim_coeff=0.5)
    with pytest.raises(SystemExit) as error:
        main(["train", "--algo", "dbd", "--env", "Pendulum-v1", "--conf-file", str(config), "-f", str(tmp_path / "logs")])
    assert error.value.code == 2
    message = capsys.readouterr().err
    assert "unknown key 'bisim_coeff' (did you mean 'bisim_coef'?)" in message and "typo.yml" in message
    assert not (tmp_path / "logs" / "dbd").exists() or not any((tmp_path / "logs" / "dbd").iterdir())


def train_exit(config: Path, tmp_path: Path, capsys, env_id: str = "Pendulum-v1") -> str:
    """stderr of a zoo training that fails before it starts, checking it exits with status 2."""
    with pytest.raises(SystemExit) as error:
        main(["train", "--algo", "dbd", "--env", env_id, "--conf-file", str(config), "-f", str(tmp_path / "logs")])
    assert error.value.code == 2
    return capsys.readouterr().err


def test_train_rejects_typos_in_policy_kwargs_and_callback_arguments(tmp_path, capsys):
    policy_kwargs = "dict(deter_size=16, cnn_dept=4)"
    config = write_config(tmp_path / "policy.yml", "Pendulum-v1", policy="MlpPolicy", policy_kwargs=policy_kwargs)
    message = train_exit(config, tmp_path, capsys)
    assert "Invalid policy_kwargs for MlpPolicy in" in message and "policy.yml (block 'Pendulum-v1'" in message
    assert "unknown key 'cnn_dept' (did you mean 'cnn_depth'?)" in message and "Traceback" not in message
    callback = [{"sb3_dbd.callbacks.HeldOutEvalCallback": {"eval_frq": 100}}]
    config = write_config(tmp_path / "callback.yml", "Pendulum-v1", policy="MlpPolicy", callback=callback)
    message = train_exit(config, tmp_path, capsys)
    assert "arguments of the callback sb3_dbd.callbacks.HeldOutEvalCallback in" in message and "callback.yml" in message
    assert "unknown key 'eval_frq' (did you mean 'eval_freq'?)" in message


def test_train_reports_an_env_id_typo_in_one_line(tmp_path, capsys):
    config = write_config(tmp_path / "tiny.yml", "Pendulum-v1", policy="MlpPolicy")
    message = train_exit(config, tmp_path, capsys, env_id="Pendulum-v2")
    assert message == "dbd-train: error: --env Pendulum-v2 not found in gym registry, you maybe meant Pendulum-v1?\n"


def test_usage_names_the_command(capsys):
    from sb3_dbd.zoo import enjoy, train

    for command, name in ((train, "dbd-train"), (enjoy, "dbd-enjoy")):
        with pytest.raises(SystemExit) as error:
            command(["--help"])
        assert error.value.code == 0
        assert capsys.readouterr().out.startswith(f"usage: {name} ")


def test_config_scale_comes_from_the_file_name():
    from sb3_dbd.zoo import config_scale

    assert config_scale("zoo_configs/dbd_cpu.yml") == "cpu"
    assert config_scale("zoo_configs/hybrid_cpu.yml") == "cpu"
    assert config_scale("zoo_configs/dreamer.yml") == "full"
    assert config_scale("my_sweep.yml") is None
    assert config_scale(None) is None


def test_ctrl_c_says_what_it_does_and_saves(tmp_path):
    config = write_config(tmp_path / "tiny.yml", "Pendulum-v1", policy="MlpPolicy", n_timesteps=100_000)
    command = [sys.executable, "-m", "sb3_dbd.zoo", "train", "--algo", "dbd", "--env", "Pendulum-v1"]
    command += ["--conf-file", str(config), "-f", "logs", "--num-threads", "1"]
    process = subprocess.Popen(
        command,
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        for line in process.stdout:  # interrupt in the first update phase
            if line.startswith("Update phase at step"):
                step = int(line.split()[4].rstrip(":"))
                process.send_signal(signal.SIGINT)
                break
        out, err = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode == 0, err[-2000:]
    model = tmp_path / "logs" / "dbd" / "Pendulum-v1_1" / "Pendulum-v1.zip"
    assert "of 100,000 agent steps: finishing the callbacks (e.g. a last held-out evaluation), then saving the model to" in err
    assert "logs/dbd/Pendulum-v1_1/Pendulum-v1.zip. Press Ctrl-C again to stop at once without saving." in err
    assert f"Saved the model at {step} agent steps to logs/dbd/Pendulum-v1_1/Pendulum-v1.zip" in out
    assert DBD.load(model).num_timesteps == step


def test_check_hyperparameters_messages():
    from sb3_dbd import Dreamer

    check_hyperparameters(Dreamer, {"bisim_coef": 0.1, "batch_size": 8, "policy_kwargs": {}}, "test")  # DBD's kwargs
    with pytest.raises(ZooConfigError, match=r"'seed' is set by rl_zoo3 from the command line \(--seed\)"):
        check_hyperparameters(DBD, {"seed": 1}, "test")
    with pytest.raises(ZooConfigError, match="use exploration_noise"):
        check_hyperparameters(DBD, {"noise_type": "normal", "noise_std": 0.1}, "test")


def test_unknown_command(capsys):
    with pytest.raises(SystemExit):
        main(["fit"])
    assert "unknown command 'fit'" in capsys.readouterr().err
    main([])
    assert "train" in capsys.readouterr().out


CONFIGS = ["dbd", "dreamer", "hybrid", "dbd_cpu", "dreamer_cpu", "hybrid_cpu"]


def zoo_hyperparameters(config: Path, algo: str, env_id: str, tmp_path: Path):
    """The hyperparameters rl_zoo3 would pass to the constructor, through our ExperimentManager."""
    register()
    manager = ExperimentManager(argparse.Namespace(), algo, env_id, str(tmp_path), config=str(config))
    hyperparams, _ = manager.read_hyperparameters()
    return manager, manager._preprocess_hyperparams(hyperparams)


@pytest.mark.parametrize("name", CONFIGS)
def test_config_has_a_valid_block_per_pixel_env(name, tmp_path):
    path = REPO / "zoo_configs" / f"{name}.yml"
    blocks = yaml.safe_load(path.read_text())
    assert set(ENV_IDS) <= set(blocks), sorted(set(ENV_IDS) - set(blocks))
    algo = name.removesuffix("_cpu")
    for env_id in ENV_IDS:
        manager, (hyperparams, _, callbacks, _) = zoo_hyperparameters(path, algo, env_id, tmp_path)
        assert manager.n_timesteps == (5e5 if algo == name else 1.25e4)
        assert isinstance(hyperparams["policy_kwargs"], dict) and hyperparams["policy"] == "CnnPolicy"
        assert [type(c) for c in callbacks] == [HeldOutEvalCallback]
        assert callbacks[0].log_path == manager.save_path
    expected_bisim = {"dbd": 0.5, "dreamer": 0.0, "hybrid": 0.5}[algo]
    assert hyperparams["bisim_coef"] == expected_bisim
    assert hyperparams["reconstruction_coef"] == (0.0 if algo == "dbd" else 1.0)
    if algo == name:  # Dreamer-v1 defaults in agent steps (action repeat 2)
        expected = dict(learning_starts=2500, train_freq=500, gradient_steps=100, batch_size=50, sequence_length=50)
        expected.update(imagination_horizon=15, actor_learning_rate=8e-5, exploration_noise=0.3)
        # Dreamer keeps v1's 3 free nats (its decoder holds the KL above them); DBD and the hybrid have no floor.
        expected.update({"kl_free_nats": 3.0} if algo == "dreamer" else {"kl_free_nats": 0.0, "kl_balance": 0.8})
        assert {key: hyperparams[key] for key in expected} == expected
        assert hyperparams["learning_rate"](1.0) == pytest.approx(6e-4) and hyperparams["max_grad_norm"] == 100
    else:  # the CPU block builds a model
        import rl_zoo3

        env = gym.make(PIXEL_ID)
        model = rl_zoo3.ALGOS[algo](env=env, **hyperparams)
        assert model.policy.deter_size == 64 and (model.world_model.decoder is None) == (algo == "dbd")
        env.close()


@pytest.mark.parametrize("algo", ["dbd", "dreamer"])
def test_cpu_config_has_a_pendulum_block(algo, tmp_path):
    import rl_zoo3

    manager, (hyperparams, _, callbacks, _) = zoo_hyperparameters(
        REPO / "zoo_configs" / f"{algo}_cpu.yml", algo, "Pendulum-v1", tmp_path
    )
    assert manager.n_timesteps == 1e4 and hyperparams["policy"] == "MlpPolicy" and callbacks == []
    model = rl_zoo3.ALGOS[algo](env=gym.make("Pendulum-v1"), **hyperparams)
    assert model.symlog_values and model.uses_target_critic and model.tau == 0.02
    assert (model.world_model.decoder is None) == (algo == "dbd") and model.policy.deter_size == 64
    if algo == "dbd":  # the measured remedies of the decoder-free model (docs/benchmarks.md)
        assert (model.kl_free_nats, model.kl_balance, model.bisim_latent) == (0.0, 0.8, "mean")
        assert model.bisim_coef == 0.05


def test_cpu_cartpole_balance_block_is_the_pixel_setting_at_action_repeat_8(tmp_path):
    import rl_zoo3

    path = REPO / "zoo_configs" / "dbd_cpu.yml"
    for env_id in ("sb3_dbd/cartpole-balance-video-train-v0", "sb3_dbd/cartpole-balance-v0"):
        manager, (hyperparams, _, callbacks, _) = zoo_hyperparameters(path, "dbd", env_id, tmp_path)
        assert manager.frame_stack is None and manager.n_timesteps == 1.25e4 and len(callbacks) == 1
        assert manager.env_kwargs == manager.eval_env_kwargs == {"action_repeat": 8}  # rl_zoo3's evaluation too
    expected = dict(kl_free_nats=0.0, kl_balance=0.8, image_shift=4, keep_freed_memory=True, train_freq=125)
    expected.update(auxiliary_losses={"self_prediction": {"horizon": 5, "coef": 10.0}, "return_prediction": {"horizon": 8}})
    expected.update(gradient_steps=100, batch_size=16, sequence_length=16, learning_starts=625, buffer_size=12500)
    assert {key: hyperparams[key] for key in expected} == expected
    env = gym.make(PIXEL_ID)
    model = rl_zoo3.ALGOS["dbd"](env=env, **hyperparams)
    assert model.observation_space.shape == (3, 64, 64) and model.image_shift == 4
    assert (model.policy.deter_size, model.policy.stoch_size, model.policy.hidden_size) == (64, 16, 64)
    assert sorted(model.world_model.auxiliary) == ["return_prediction", "self_prediction"]
    assert model.world_model.auxiliary["self_prediction"].coef == 10.0
    env.close()


@pytest.mark.parametrize(
    ("command_line", "train", "evaluate"),
    [
        ({}, {"action_repeat": 4}, {"action_repeat": 4}),  # rl_zoo3 alone would evaluate with {}
        ({"env_kwargs": {"action_repeat": 2}}, {"action_repeat": 2}, {"action_repeat": 2}),  # --env-kwargs replaces
        ({"eval_env_kwargs": {"action_repeat": 1}}, {"action_repeat": 4}, {"action_repeat": 1}),
    ],
)
def test_block_env_kwargs_reach_the_evaluation_env(tmp_path, command_line, train, evaluate):
    config = write_config(tmp_path / "tiny.yml", PIXEL_ID, env_kwargs={"action_repeat": 4})
    register()
    manager = ExperimentManager(argparse.Namespace(), "dbd", PIXEL_ID, str(tmp_path), config=str(config), **command_line)
    hyperparams, _ = manager.read_hyperparameters()
    manager._preprocess_hyperparams(hyperparams)
    assert manager.env_kwargs == train and manager.eval_env_kwargs == evaluate


def test_hybrid_is_dreamer_with_bisimulation():
    import rl_zoo3

    from sb3_dbd import Dreamer

    register()
    assert rl_zoo3.ALGOS["dbd"] is DBD and rl_zoo3.ALGOS["dreamer"] is Dreamer and rl_zoo3.ALGOS["hybrid"] is Dreamer


# ------------------------------------------------------------------------------------------------ run_grid


def load_script(name: str):
    sys.path.insert(0, str(REPO / "scripts"))
    try:
        return __import__(name)
    finally:
        sys.path.pop(0)


def test_run_grid_runs_in_parallel_and_resumes(tmp_path):
    config = write_config(tmp_path / "pendulum.yml", "Pendulum-v1", policy="MlpPolicy", n_timesteps=150)
    root = tmp_path / "runs"
    command = [sys.executable, str(REPO / "scripts" / "run_grid.py"), "--algos", "dbd", "--envs", "Pendulum-v1"]
    command += ["--seeds", "0", "1", "--runs-root", str(root), "--jobs", "2", "--conf-file", f"dbd={config}"]
    command += ["--scale", "tiny test", "--", "--eval-freq", "100", "--eval-episodes", "1", "--verbose", "0"]
    result = run(command, cwd=tmp_path)
    assert result.stdout.count("[done]") == 2

    report = load_script("report")
    for seed in (0, 1):
        run_dir = root / f"dbd__Pendulum-v1__seed{seed}"
        assert (run_dir / "done.json").is_file()
        (run_json,) = run_dir.rglob("run.json")
        notes: list[str] = []
        loaded = report.load_run(run_json, notes)
        assert (loaded.algo, loaded.env_id, loaded.seed) == ("dbd", "Pendulum-v1", seed)
        assert loaded.meta["scale"] == "tiny test" and loaded.meta["grid_run"] == run_dir.name
        assert loaded.progress is not None and loaded.evaluations is not None, notes

    again = run(command, cwd=tmp_path)  # everything finished: nothing is started again
    assert again.stdout.count("[skip]") == 2 and "[start]" not in again.stdout


def test_run_grid_grid_and_states(tmp_path):
    run_grid = load_script("run_grid")
    base = ["--algos", "dbd", "dreamer", "--envs", "a-v0", "b-v0", "--seeds", "0", "1", "--runs-root", str(tmp_path)]
    runs = run_grid.build_grid(run_grid.parse_args(base))
    assert len(runs) == 8 and all(run.directory.is_absolute() and run.conf_file.is_absolute() for run in runs)
    with pytest.raises(SystemExit):  # one way to spread a grid over machines: --ray
        run_grid.parse_args([*base, "--shard", "0/3"])
    on_ray = run_grid.build_grid(run_grid.parse_args([*base, "--ray", "--cpus-per-run", "2"]))[0]
    assert on_ray.command[on_ray.command.index("--num-threads") + 1] == "2"  # the CPUs its Ray task declares

    first = run_grid.build_grid(run_grid.parse_args([*base, "--", "-n", "100"]))[0]
    assert first.command[-2:] == ["-n", "100"] and "--num-threads" in first.command
    assert run_grid.run_state(first) == "new"
    first.directory.mkdir()
    (first.directory / "stray.txt").write_text("not ours")
    assert run_grid.run_state(first) == "foreign"
    (first.directory / run_grid.LOCK).write_text(json.dumps({"host": os.uname().nodename, "pid": 2**22 + 1}))
    assert run_grid.run_state(first) == "stale"  # no such process: restarted next time
    (first.directory / run_grid.LOCK).write_text(json.dumps({"host": os.uname().nodename, "pid": os.getpid()}))
    assert run_grid.run_state(first) == "running"
    (first.directory / run_grid.DONE).write_text("{}")
    assert run_grid.run_state(first) == "done"


def test_runs_started_together_get_their_own_folders(tmp_path):
    # Both managers are built before either creates its folder, as when two runs start at once with one -f.
    managers = [ExperimentManager(argparse.Namespace(), "dbd", "Pendulum-v1", str(tmp_path)) for _ in range(2)]
    assert managers[0].save_path == managers[1].save_path  # rl_zoo3's numbering alone
    for manager in managers:
        manager._claim_save_path()
    assert [Path(manager.save_path).name for manager in managers] == ["Pendulum-v1_1", "Pendulum-v1_2"]
    assert all(Path(manager.save_path).is_dir() for manager in managers)
    assert managers[1].params_path == f"{managers[1].save_path}/Pendulum-v1"


def test_run_grid_on_ray_without_ray_says_how_to_install_it(tmp_path, monkeypatch, capsys):
    run_grid = load_script("run_grid")
    config = write_config(tmp_path / "pendulum.yml", "Pendulum-v1", policy="MlpPolicy", n_timesteps=150)
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails as where it is not installed
    argv = ["--algos", "dbd", "--envs", "Pendulum-v1", "--seeds", "0", "--runs-root", str(tmp_path / "runs")]
    assert run_grid.main([*argv, "--conf-file", f"dbd={config}", "--ray"]) == 2
    assert 'run_grid.py: error: --ray needs Ray: pip install -e ".[cluster]"' in capsys.readouterr().err
    assert not any((tmp_path / "runs").iterdir())  # nothing started


def test_a_ray_task_whose_run_is_already_done_starts_nothing(tmp_path):
    run_grid = load_script("run_grid")
    argv = ["--algos", "dbd", "--envs", "Pendulum-v1", "--seeds", "0", "--runs-root", str(tmp_path), "--ray"]
    (run,) = run_grid.build_grid(run_grid.parse_args(argv))
    run.directory.mkdir()
    (run.directory / run_grid.DONE).write_text('{"returncode": 0, "seconds": 12.5}')
    assert run_grid.train_on_worker(run, None) is None  # the driver then leaves its done.json as it is
    assert sorted(path.name for path in run.directory.iterdir()) == [run_grid.DONE]
