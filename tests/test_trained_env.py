"""A model is scored, watched and recorded at the action repeat of its run (scripts/evaluate.py, zoo enjoy/record)."""

import json
import sys
from pathlib import Path

import pytest
import yaml

from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD
from sb3_dbd.trained_env import TrainedEnv, read_trained_env
from sb3_dbd.zoo import main

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
try:
    import evaluate as evaluate_script
finally:
    sys.path.pop(0)

PIXEL_ID = "sb3_dbd/cartpole-balance-video-train-v0"
TEST_ID = "sb3_dbd/cartpole-balance-video-test-v0"
RUN_NAME = PIXEL_ID.replace("/", "-")
#: As the cartpole-balance blocks of zoo_configs/dbd_cpu.yml: the action repeat in the block's env_kwargs.
BLOCK = {
    "policy": "CnnPolicy",
    "n_timesteps": 16,
    "batch_size": 4,
    "sequence_length": 8,
    "learning_starts": 100,
    "buffer_size": 2000,
    "imagination_horizon": 5,
    "env_kwargs": {"action_repeat": 8, "max_episode_steps": 20},
    "policy_kwargs": "dict(deter_size=16, stoch_size=4, rssm_hidden_size=16, hidden_size=16, cnn_depth=4)",
}


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory) -> Path:
    """A zoo run trained at action repeat 8 on 20-step episodes."""
    root = tmp_path_factory.mktemp("action_repeat_8")
    config = root / "tiny.yml"
    config.write_text(yaml.safe_dump({PIXEL_ID: BLOCK}))
    command = ["train", "--algo", "dbd", "--env", PIXEL_ID, "--conf-file", str(config), "-f", str(root / "logs")]
    main([*command, "--seed", "0", "--num-threads", "1", "--eval-freq", "-1"])
    return root / "logs" / "dbd" / f"{RUN_NAME}_1"


def where(run_folder: Path) -> str:
    return f"{run_folder} (run.json, {RUN_NAME}/config.yml, {RUN_NAME}/args.yml)"


def test_the_run_folder_records_the_training_env(run_folder):
    trained = read_trained_env(run_folder / f"{RUN_NAME}.zip")
    assert trained == TrainedEnv(
        PIXEL_ID,
        "dbd",
        {"action_repeat": 8, "max_episode_steps": 20},
        8,
        (run_folder / "run.json", run_folder / RUN_NAME / "config.yml", run_folder / RUN_NAME / "args.yml"),
    )
    assert trained.where() == where(run_folder)


def test_evaluate_scores_at_the_trained_action_repeat_and_says_so(run_folder, capsys):
    report = evaluate_script.main([str(run_folder / f"{RUN_NAME}.zip"), "-n", "1"])
    assert report["env_id"] == TEST_ID and report["action_repeat"] == report["trained_action_repeat"] == 8
    assert report["env_kwargs"] == {"action_repeat": 8, "max_episode_steps": 20} and report["ep_lengths"] == [20]
    # cartpole-balance pays at most 1 per physics step: above 2 per agent step, more than 2 steps were repeated.
    assert 40 < report["returns"][0] <= 160 + 1e-6
    out = capsys.readouterr().out
    assert (
        f"{TEST_ID} at action repeat 8 (as trained: {where(run_folder)}); episodes of at most 20 agent steps "
        "(max_episode_steps), env_kwargs={'action_repeat': 8, 'max_episode_steps': 20}"
    ) in out
    assert f"{TEST_ID}, 1 episodes, gamma=0.99, action repeat 8:" in out
    assert "  episode length:    20.0 ± 0.0 agent steps" in out


def test_evaluate_refuses_another_action_repeat(run_folder):
    model = str(run_folder / f"{RUN_NAME}.zip")
    with pytest.raises(SystemExit) as error:
        evaluate_script.main([model, "--env-kwargs", "{'action_repeat': 2}"])
    assert str(error.value) == (
        f"evaluate.py: error: --env-kwargs sets action_repeat=2, but the model was trained at action repeat 8 "
        f"({where(run_folder)}): at another action repeat it acts at another rate and its scores are not those of the "
        "trained agent. Leave action_repeat out (it is taken from the run) or set it to 8."
    )
    trained = read_trained_env(model)
    same = evaluate_script.evaluation_env_kwargs(TEST_ID, trained, {"action_repeat": 8, "max_episode_steps": 5})
    assert same == {"action_repeat": 8, "max_episode_steps": 5}


def test_evaluate_says_when_nothing_records_the_training_env(tmp_path, run_folder, capsys):
    lone = tmp_path / "lone" / "model.zip"  # a model saved outside a run folder
    lone.parent.mkdir()
    lone.write_bytes((run_folder / f"{RUN_NAME}.zip").read_bytes())
    with pytest.raises(SystemExit) as error:
        evaluate_script.main([str(lone)])
    assert str(error.value) == (
        "evaluate.py: error: cannot tell which env the model was trained on (no run.json or rl_zoo3 "
        f"config.yml/args.yml next to {lone}); pass --env"
    )
    kwargs = evaluate_script.evaluation_env_kwargs(TEST_ID, read_trained_env(lone), {"max_episode_steps": 5})
    assert kwargs == {"max_episode_steps": 5}


def test_evaluate_scores_a_state_model_on_its_own_id_and_says_it_is_not_held_out(tmp_path, capsys):
    state_id = "sb3_dbd/cartpole-swingup_sparse-state-noise32-v0"
    model = tmp_path / "run" / "model.zip"
    DBD("MlpPolicy", state_id, seed=0, **TINY_ALGO_KWARGS).save(model)
    (model.parent / "run.json").write_text(json.dumps({"algo": "dbd", "env_id": state_id}))
    report = evaluate_script.main([str(model), "-n", "1", "--env-kwargs", "{'max_episode_steps': 5}"])
    assert report["env_id"] == report["train_env_id"] == state_id and report["ep_lengths"] == [5]
    assert (
        f"{state_id} has no held-out counterpart (a state id: there are no distractor videos to hold out): "
        "evaluating on the training env itself"
    ) in capsys.readouterr().out


def test_evaluate_asks_for_the_env_where_the_training_id_has_no_derivable_counterpart(tmp_path):
    model = tmp_path / "run" / "model.zip"
    DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS).save(model)
    (model.parent / "run.json").write_text(json.dumps({"algo": "dbd", "env_id": "Pendulum-v1"}))
    with pytest.raises(SystemExit, match=r"evaluate.py: error: Cannot derive a held-out .* from 'Pendulum-v1'.*--env"):
        evaluate_script.main([str(model), "-n", "1"])
    report = evaluate_script.main([str(model), "-n", "1", "--env", "Pendulum-v1", "--env-kwargs", "{'max_episode_steps': 5}"])
    assert report["env_id"] == "Pendulum-v1" and report["ep_lengths"] == [5]


def test_zoo_record_makes_the_env_at_the_trained_action_repeat(run_folder, tmp_path, capsys):
    # rl_zoo3's record alone reads env_kwargs from args.yml only, so the block's action repeat was lost.
    logs = str(run_folder.parent.parent)
    main(["record", "--algo", "dbd", "--env", PIXEL_ID, "-f", logs, "-n", "5", "-o", str(tmp_path / "videos")])
    out = capsys.readouterr().out
    assert f"{PIXEL_ID} at action repeat 8 (as trained: {where(run_folder)}); episodes of at most 20 agent steps" in out
    assert len(list((tmp_path / "videos").glob("*.mp4"))) == 1


def test_zoo_enjoy_plays_at_the_trained_action_repeat_and_refuses_another(run_folder, capsys):
    command = ["enjoy", "--algo", "dbd", "--env", PIXEL_ID, "-f", str(run_folder.parent.parent), "--no-render"]
    main([*command, "-n", "21"])
    out = capsys.readouterr().out
    assert f"{PIXEL_ID} at action repeat 8 (as trained: {where(run_folder)})" in out
    assert "Episode Length 20" in out
    with pytest.raises(SystemExit) as error:
        main([*command, "-n", "5", "--env-kwargs", "action_repeat:2"])
    assert error.value.code == 2
    assert capsys.readouterr().err == (
        f"dbd-enjoy: error: --env-kwargs sets action_repeat=2, but the model was trained at action repeat 8 "
        f"({where(run_folder)}): at another action repeat it acts at another rate and its scores are not those of the "
        "trained agent. Leave action_repeat out (it is taken from the run) or set it to 8.\n"
    )
