"""Optuna samplers and distributed tuning through a shared database.

The distributed test needs a PostgreSQL server: set ``SB3_DBD_TEST_POSTGRES_URL`` (e.g. from ``.ci/postgres.sh``,
``postgresql+psycopg2://optuna:optuna@127.0.0.1:5432/optuna``); without it the test is skipped.
"""

import argparse
import os
import subprocess
import sys
import uuid
from pathlib import Path

import optuna
import pytest
import yaml
from rl_zoo3 import hyperparams_opt as zoo_hyperparams_opt
from torch import nn

from sb3_dbd import DBD, Dreamer
from sb3_dbd.hyperparams_opt import (
    MODEL_SIZES,
    convert_dbd_params,
    sample_dbd_params,
    sample_dreamer_params,
    sample_hybrid_params,
)
from sb3_dbd.zoo import ExperimentManager, _with_base_policy_kwargs, register

POSTGRES_URL_ENV = "SB3_DBD_TEST_POSTGRES_URL"
TINY_BLOCK = {
    "n_timesteps": 300,
    "policy": "MlpPolicy",
    "batch_size": 4,
    "sequence_length": 8,
    "learning_starts": 100,
    "train_freq": 50,
    "gradient_steps": 2,
    "buffer_size": 2000,
    "policy_kwargs": "dict(deter_size=16, stoch_size=4, rssm_hidden_size=16, hidden_size=16, activation_fn=nn.Tanh)",
}


def write_config(path: Path) -> Path:
    path.write_text(yaml.safe_dump({"Pendulum-v1": TINY_BLOCK}))
    return path


@pytest.mark.parametrize(
    "sampler, algo_class, bisim",
    [(sample_dbd_params, DBD, True), (sample_dreamer_params, Dreamer, False), (sample_hybrid_params, Dreamer, True)],
)
def test_sampler_gives_valid_constructor_kwargs(sampler, algo_class, bisim):
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0), direction="maximize")
    for _ in range(4):
        trial = study.ask()
        kwargs = sampler(trial, n_actions=1, n_envs=1, additional_args={})
        assert ("bisim_coef" in kwargs) == bisim
        assert ("bisim_latent" in kwargs) == ("bisim_reward_scale" in kwargs) == bisim
        assert kwargs["policy_kwargs"] in MODEL_SIZES.values()
        assert kwargs == convert_dbd_params(trial.params)  # what --trial-id uses
        model = algo_class("MlpPolicy", "Pendulum-v1", buffer_size=100, **kwargs)
        assert model.sequence_length == kwargs["sequence_length"]
        assert model.kl_balance == kwargs["kl_balance"]
        horizon = trial.params["self_prediction_horizon"]
        assert kwargs["auxiliary_losses"] == ({"self_prediction": {"horizon": horizon}} if horizon else {})
        assert list(model.world_model.auxiliary) == (["self_prediction"] if horizon else [])
        if horizon:
            assert model.world_model.auxiliary["self_prediction"].horizon == horizon < model.sequence_length
        assert model.policy.deter_size == kwargs["policy_kwargs"]["deter_size"]
        study.tell(trial, 0.0)


@pytest.mark.parametrize("sampler", [sample_dbd_params, sample_dreamer_params, sample_hybrid_params])
def test_samplers_propose_symlog_values_only_with_a_target_critic(sampler):
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0), direction="maximize")
    combinations = set()
    for _ in range(40):
        trial = study.ask()
        kwargs = sampler(trial, n_actions=1, n_envs=1, additional_args={})
        combinations.add((kwargs["tau"], kwargs.get("symlog_values", False)))
        study.tell(trial, 0.0)
    assert combinations == {(1.0, False), (0.02, False), (0.02, True)}


def test_samplers_are_registered():
    register()
    for algo in ("dbd", "dreamer", "hybrid"):
        assert algo in zoo_hyperparams_opt.HYPERPARAMS_SAMPLER
        assert zoo_hyperparams_opt.HYPERPARAMS_CONVERTER[algo] is convert_dbd_params


@pytest.mark.parametrize("trial_id", [0, 1])
def test_trial_id_merges_model_size_into_yaml_policy_kwargs(tmp_path, trial_id):
    storage = str(tmp_path / "study.log")
    journal = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))
    sampler = optuna.samplers.RandomSampler(seed=0)
    study = optuna.create_study(storage=journal, study_name="merge", direction="maximize", sampler=sampler)
    for _ in range(2):
        trial = study.ask()
        sample_dbd_params(trial, 1, 1, {})
        study.tell(trial, 1.0)
    register()
    manager = ExperimentManager(
        argparse.Namespace(),
        "dbd",
        "Pendulum-v1",
        str(tmp_path / "logs"),
        storage=storage,
        study_name="merge",
        trial_id=trial_id,
        config=str(write_config(tmp_path / "tiny.yml")),
    )
    hyperparams, _ = manager.read_hyperparameters()
    hyperparams = manager._preprocess_hyperparams(hyperparams)[0]
    params = study.trials[trial_id].params  # trial 0 is Optuna's first, and loads like any other
    assert params["sequence_length"] != TINY_BLOCK["sequence_length"]  # the trial's values, not the YAML's
    assert hyperparams["sequence_length"] == params["sequence_length"]
    assert hyperparams["bisim_coef"] == params["bisim_coef"]
    # Sizes of the trial, other policy options of the YAML.
    assert hyperparams["policy_kwargs"] == {**MODEL_SIZES[params["model_size"]], "activation_fn": nn.Tanh}
    # The model is built with them.
    model, _ = ExperimentManager(
        argparse.Namespace(),
        "dbd",
        "Pendulum-v1",
        str(tmp_path / "built"),
        storage=storage,
        study_name="merge",
        trial_id=trial_id,
        config=str(tmp_path / "tiny.yml"),
    ).setup_experiment()
    assert (model.sequence_length, model.bisim_coef) == (params["sequence_length"], params["bisim_coef"])


def test_sampled_model_size_keeps_other_yaml_policy_kwargs():
    sample = _with_base_policy_kwargs(sample_dbd_params, {"activation_fn": nn.Tanh, "use_continuation": False})
    trial = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=1)).ask()
    kwargs = sample(trial, 1, 1, {})
    size = MODEL_SIZES[trial.params["model_size"]]
    assert kwargs["policy_kwargs"] == {"activation_fn": nn.Tanh, "use_continuation": False, **size}


@pytest.fixture
def postgres_url() -> str:
    url = os.environ.get(POSTGRES_URL_ENV)
    if not url:
        pytest.skip(f"{POSTGRES_URL_ENV} is not set (start a server with .ci/postgres.sh)")
    from sqlalchemy import create_engine, text
    from sqlalchemy.exc import SQLAlchemyError

    try:
        with create_engine(url).connect() as connection:
            connection.execute(text("SELECT 1"))
    except (SQLAlchemyError, ImportError) as error:
        pytest.skip(f"PostgreSQL at {POSTGRES_URL_ENV} is not reachable: {error}")
    return url


def test_two_workers_share_one_study(postgres_url, tmp_path):
    study_name = f"sb3_dbd_test_{uuid.uuid4().hex[:12]}"
    config = write_config(tmp_path / "tiny.yml")
    command = [sys.executable, "-m", "sb3_dbd.zoo", "train", "--algo", "dbd", "--env", "Pendulum-v1"]
    command += ["--conf-file", str(config), "-optimize", "--n-trials", "1", "--n-evaluations", "1", "--eval-episodes", "1"]
    command += ["--storage", postgres_url, "--study-name", study_name, "--sampler", "random", "--pruner", "none"]
    command += ["--no-optim-plots", "--num-threads", "1", "--verbose", "0"]
    workers = [
        subprocess.Popen(
            [*command, "-f", str(tmp_path / f"worker{i}")], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        for i in range(2)
    ]
    try:
        outputs = [worker.communicate(timeout=300)[0] for worker in workers]
        for worker, output in zip(workers, outputs, strict=True):
            assert worker.returncode == 0, output[-3000:]
        study = optuna.load_study(study_name=study_name, storage=postgres_url)
        assert len(study.trials) == 2
        assert {trial.state for trial in study.trials} == {optuna.trial.TrialState.COMPLETE}
        assert all("learning_rate" in trial.params and "model_size" in trial.params for trial in study.trials)
    finally:
        for worker in workers:
            worker.kill()
        try:
            optuna.delete_study(study_name=study_name, storage=postgres_url)
        except KeyError:
            pass
