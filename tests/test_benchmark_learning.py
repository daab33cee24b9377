"""scripts/benchmark_learning.py: the settings it takes from an rl-zoo YAML block."""

import importlib.util
import pathlib
import sys

import pytest
from torch import nn

ROOT = pathlib.Path(__file__).resolve().parents[1]
CPU_CONFIG = ROOT / "zoo_configs" / "dbd_cpu.yml"


@pytest.fixture(scope="module")
def learning():
    spec = importlib.util.spec_from_file_location("benchmark_learning_script", ROOT / "scripts" / "benchmark_learning.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


def test_zoo_block_splits_algorithm_and_experiment_keys(learning):
    kwargs, experiment = learning.zoo_block(CPU_CONFIG, "Pendulum-v1")
    assert experiment == {"n_timesteps": 10_000.0, "policy": "MlpPolicy"}
    assert kwargs["kl_free_nats"] == 0.0 and kwargs["bisim_latent"] == "mean" and kwargs["bisim_coef"] == 0.05
    assert kwargs["policy_kwargs"] == dict(deter_size=64, stoch_size=16, rssm_hidden_size=64, hidden_size=64)


def test_zoo_block_resolves_merged_anchors_and_evaluates_policy_kwargs(learning):
    kwargs, experiment = learning.zoo_block(CPU_CONFIG, "sb3_dbd/cartpole-balance-video-train-v0")
    assert experiment["frame_stack"] == 3 and experiment["policy"] == "CnnPolicy"
    assert kwargs["train_freq"] == 100 and kwargs["gradient_steps"] == 25  # from the shared anchor
    assert kwargs["auxiliary_losses"] == {"self_prediction": {"horizon": 5}}  # the block's own
    assert kwargs["bisim_coef"] == pytest.approx(2e-5)
    assert kwargs["policy_kwargs"]["activation_fn"] is nn.ELU and kwargs["policy_kwargs"]["deter_size"] == 128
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
    assert call["steps"] == 25_000 and call["frame_stack"] == 3  # the block's n_timesteps and frame_stack
    assert call["env_kwargs"] == {"action_repeat": 8}  # and its env_kwargs
    assert call["task"]["kwargs"]["auxiliary_losses"] == {"self_prediction": {"horizon": 5}}
    assert call["hyperparams"] == {"batch_size": 8}
    monkeypatch.setattr(sys, "argv", [*argv, "--zoo-config", str(CPU_CONFIG), "--steps", "500", "--frame-stack", "1"])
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
