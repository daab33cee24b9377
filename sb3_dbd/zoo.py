"""rl-baselines3-zoo (rl_zoo3) front end for DBD, Dreamer and the hybrid.

rl_zoo3 has no plugin mechanism: its ``--algo`` choices are the keys of ``rl_zoo3.ALGOS`` at the time its parser
is built. This module registers the algorithms, their Optuna samplers and the ``sb3_dbd/...`` env ids, then runs
rl_zoo3's own ``train`` / ``enjoy`` / ``record_video`` entry points unchanged, so every rl_zoo3 flag works::

    python -m sb3_dbd.zoo train --algo dbd --env sb3_dbd/cartpole-swingup-video-train-v0 --conf-file zoo_configs/dbd.yml
    python -m sb3_dbd.zoo enjoy --algo dbd --env sb3_dbd/cartpole-swingup-video-train-v0 -f logs --no-render
    python -m sb3_dbd.zoo record --algo dbd --env sb3_dbd/cartpole-swingup-video-train-v0 -f logs -n 1000

(also installed as ``dbd-train``, ``dbd-enjoy`` and ``dbd-record``). Compared with plain rl_zoo3, training

- requires ``--conf-file`` and checks it exists, and rejects hyperparameters that are neither constructor arguments
  of the algorithm nor rl_zoo3 keys, ``policy_kwargs`` the policy does not take and callback arguments the callback
  does not take, with a "did you mean" naming the YAML block (exit status 2); an ``--env`` typo is one line;
- on Ctrl-C says what it does next (the end-of-training callbacks, then saving) and where the model goes;
- writes ``progress.csv`` (SB3 CSV logger) and ``run.json`` (``algo``, ``env_id``, ``seed``, ``scale``, ...; extra fields from
  the JSON object in the ``SB3_DBD_RUN_INFO`` environment variable) into the run folder, the layout read by
  ``scripts/report.py``;
- gives each run its own numbered folder even when several start at once with the same ``-f`` (rl_zoo3 would give
  them the same one);
- points :class:`~sb3_dbd.callbacks.HeldOutEvalCallback` entries of the YAML without a ``log_path`` at the run folder;
- evaluates on the ``env_kwargs`` of the YAML block (rl_zoo3 uses them for training only, unless ``--env-kwargs`` is
  given too, which replaces them for both);
- merges sampled or ``--trial-id`` ``policy_kwargs`` (model sizes) into the YAML's ``policy_kwargs``;
- with ``--save-freq N --save-replay-buffer``, checkpoints the replay buffer with every model
  (:class:`~sb3_dbd.callbacks.CheckpointWithBufferCallback`; rl_zoo3 saves the buffer only at the end), and
  ``-i <run>/rl_model_<N>_steps.zip`` resumes with that checkpoint's buffer;
- with ``-i``, continues the step count of the loaded model (``-n`` more steps, no second ``learning_starts``
  warm-up, checkpoints named by the total), records that model in ``run.json`` (``trained_agent``, ``null`` for a
  fresh run) and removes the temporaries of killed saves in the folder it resumes from;
- with ``--progress``, shows the project's bars (:class:`sb3_dbd.progress.ProgressBarCallback`: time left at the
  average rate, and a bar over each update phase) instead of SB3's;
- gives a ``--storage`` database a connect timeout (:data:`STORAGE_CONNECT_TIMEOUT`), and fails with the URL (password
  hidden) when its server cannot be reached instead of hanging.

``enjoy`` and ``record`` make the env with the ``env_kwargs`` the run was trained with (rl_zoo3's ``record`` drops
the YAML block's), print its action repeat, and refuse an ``--env-kwargs`` action repeat other than the trained one.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import inspect
import json
import os
import random
import runpy
import select
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import rl_zoo3
from rl_zoo3 import exp_manager as zoo_exp_manager
from rl_zoo3 import hyperparams_opt as zoo_hyperparams_opt
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.callbacks import ProgressBarCallback as SB3ProgressBarCallback
from stable_baselines3.common.vec_env import VecEnv

from sb3_dbd import hyperparams_opt
from sb3_dbd.callbacks import CheckpointWithBufferCallback, HeldOutEvalCallback, ProgressCSVCallback, checkpoint_buffer_path
from sb3_dbd.checks import keyword_parameters, unknown_key
from sb3_dbd.dbd import DBD
from sb3_dbd.dreamer import Dreamer
from sb3_dbd.packaged_configs import resolve_conf_file
from sb3_dbd.persistence import remove_stale_temporaries_in
from sb3_dbd.progress import ProgressBarCallback
from sb3_dbd.trained_env import (
    ActionRepeatMismatch,
    TrainedEnv,
    action_repeat_line,
    check_action_repeat,
    env_action_repeat,
    read_trained_env,
)
from sb3_dbd.zoo_keys import ZOO_KEYS, yaml_numbers

__all__ = [
    "ALGOS",
    "RUN_INFO_ENV",
    "ExperimentManager",
    "ZooConfigError",
    "check_callback_kwargs",
    "check_hyperparameters",
    "check_policy_kwargs",
    "config_scale",
    "enjoy",
    "main",
    "record",
    "register",
    "train",
]

#: Algorithms added to ``rl_zoo3.ALGOS``. ``hybrid`` is Dreamer (with a decoder) whose YAML sets ``bisim_coef``.
ALGOS: dict[str, type[BaseAlgorithm]] = {"dbd": DBD, "dreamer": Dreamer, "hybrid": Dreamer}

#: Environment variable holding a JSON object merged into every ``run.json`` (used by ``scripts/run_grid.py``).
RUN_INFO_ENV = "SB3_DBD_RUN_INFO"

# Constructor arguments that rl_zoo3 fills from the command line.
CLI_KEYS = {"tensorboard_log": "--tensorboard-log", "seed": "--seed", "verbose": "--verbose", "device": "--device"}
# Keys rl_zoo3 turns into ``action_noise`` after the check.
NOISE_KEYS = ("noise_type", "noise_std")
# Policy constructor arguments that the algorithm passes itself.
POLICY_ARGUMENTS = {"observation_space", "action_space", "lr_schedule"}


class ZooConfigError(ValueError):
    """A hyperparameter file or command line that rl_zoo3 would fail on, or silently misread."""


class StorageError(ZooConfigError):
    """An Optuna ``--storage`` database that cannot be reached (its URL given with the password hidden)."""


#: Seconds to wait for the database server of ``--storage`` to answer a new connection, unless the URL sets
#: ``connect_timeout`` itself (PostgreSQL and MySQL; without it a server that accepts and never answers hangs the run).
STORAGE_CONNECT_TIMEOUT = 10
#: Seconds each round trip to a PostgreSQL storage waits for the server's answer once connected (Optuna's queries take
#: milliseconds): a server that logs in and then stalls fails the run instead of hanging it.
STORAGE_ANSWER_TIMEOUT = 60


def register() -> None:
    """Add DBD, Dreamer and the hybrid to rl_zoo3 (algorithms, Optuna samplers) and register the env ids."""
    import sb3_dbd.envs  # noqa: F401  (registers the sb3_dbd/... ids)

    try:  # dm_control/... ids; record_video has no --gym-packages
        import shimmy

        gym.register_envs(shimmy)
    except ImportError:
        pass
    rl_zoo3.ALGOS.update(ALGOS)
    hyperparams_opt.register()


def constructor_parameters(algo_class: type) -> set[str]:
    """Keyword arguments accepted by ``algo_class(...)``, following ``**kwargs`` up the class hierarchy."""
    return set(keyword_parameters(algo_class)) - {"env", "_init_setup_model"}


def check_hyperparameters(algo_class: type, hyperparams: dict[str, Any], where: str) -> None:
    """
    Reject keys that would reach ``algo_class(...)`` but are not among its arguments.

    :param algo_class: The algorithm class.
    :param hyperparams: The YAML block after rl_zoo3 removed its own keys.
    :param where: Description of the source (file and block) for the message.
    :raises ZooConfigError: Naming the offending keys, close matches and the valid keys.
    """
    valid = constructor_parameters(algo_class) - set(CLI_KEYS)
    if "action_noise" in valid:
        valid.update(NOISE_KEYS)
    problems = []
    for key in sorted(set(hyperparams) - valid):
        if key in CLI_KEYS:
            problems.append(f"'{key}' is set by rl_zoo3 from the command line ({CLI_KEYS[key]})")
        elif key in NOISE_KEYS:
            problems.append(f"'{key}' is not supported by {algo_class.__name__} (use exploration_noise)")
        else:
            problems.append(unknown_key(key, [*valid, *ZOO_KEYS]))
    if problems:
        raise ZooConfigError(
            f"Invalid hyperparameters for {algo_class.__name__} in {where}: {'; '.join(problems)}.\n"
            f"Valid keys: rl_zoo3's {', '.join(ZOO_KEYS)}, and the constructor arguments {', '.join(sorted(valid))}."
        )


def _check_keys(given: dict[str, Any], valid: set[str], what: str) -> None:
    """:raises ZooConfigError: Naming ``what``, each key of ``given`` not in ``valid`` with a close match, and ``valid``."""
    unknown = sorted(set(given) - valid)
    if unknown:
        problems = "; ".join(unknown_key(key, sorted(valid)) for key in unknown)
        raise ZooConfigError(f"Invalid {what}: {problems}.\nValid keys: {', '.join(sorted(valid))}.")


def check_policy_kwargs(algo_class: type[BaseAlgorithm], policy: Any, policy_kwargs: Any, where: str) -> None:
    """
    Reject ``policy_kwargs`` keys that the policy's constructor does not take.

    :param algo_class: The algorithm class (its ``policy_aliases`` resolve a policy name).
    :param policy: The YAML's ``policy``: a name such as ``"CnnPolicy"`` or a class.
    :param policy_kwargs: The ``policy_kwargs`` after rl_zoo3 evaluated them (a dict).
    :param where: Description of the source (file and block) for the message.
    :raises ZooConfigError: Naming the offending keys, close matches and the valid keys.
    """
    policy_class = algo_class.policy_aliases.get(policy, policy) if isinstance(policy, str) else policy
    if not isinstance(policy_kwargs, dict) or not isinstance(policy_class, type):
        return
    valid = constructor_parameters(policy_class) - POLICY_ARGUMENTS
    _check_keys(policy_kwargs, valid, f"policy_kwargs for {policy_class.__name__} in {where}")


def check_callback_kwargs(callback: Any, where: str) -> None:
    """
    Reject keyword arguments of the YAML's ``callback`` entries that the callback classes do not take.

    :param callback: The YAML's ``callback``: a class name, or a list of names and ``{name: {kwargs}}`` entries.
    :param where: Description of the source (file and block) for the message.
    :raises ZooConfigError: Naming the callback, the offending keys, close matches and the valid keys.
    """
    from rl_zoo3.utils import get_class_by_name

    for entry in callback if isinstance(callback, list) else [callback]:
        if not (isinstance(entry, dict) and len(entry) == 1):
            continue
        ((name, kwargs),) = entry.items()
        try:
            callback_class = get_class_by_name(name)
        except (ImportError, AttributeError, ValueError):
            continue  # rl_zoo3 reports it
        if isinstance(kwargs, dict):
            _check_keys(kwargs, constructor_parameters(callback_class), f"arguments of the callback {name} in {where}")


def storage_with_timeout(url: str, timeout: int | None = None) -> str:
    """
    ``url`` with ``connect_timeout=<timeout>`` in its query, for a PostgreSQL or MySQL server that does not set one.

    :param url: An Optuna ``--storage``: a SQLAlchemy URL or a journal file (``.log``).
    :param timeout: Seconds (libpq and PyMySQL take whole seconds; libpq counts at least 2); default
        :data:`STORAGE_CONNECT_TIMEOUT`.
    :return: The URL to connect with; other storages (SQLite, a journal file, what is no URL) are returned unchanged.
    """
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        parsed = make_url(url)
    except ArgumentError:
        return url  # Optuna says what is wrong with it
    if parsed.get_backend_name() not in ("postgresql", "mysql", "mariadb") or "connect_timeout" in parsed.query:
        return url
    timeout = STORAGE_CONNECT_TIMEOUT if timeout is None else timeout
    return parsed.update_query_dict({"connect_timeout": str(timeout)}).render_as_string(hide_password=False)


@functools.cache
def storage_no_answer() -> type[Exception]:
    """The error of a PostgreSQL round trip that got no answer in time: a psycopg2 ``OperationalError``, so that
    SQLAlchemy and Optuna handle it as a lost connection."""
    import psycopg2

    return type("StorageNoAnswer", (psycopg2.OperationalError,), {"__doc__": storage_no_answer.__doc__})


def bound_storage_round_trips(url: str) -> None:
    """
    Bound every round trip of this process to a PostgreSQL storage (psycopg2's wait callback, which runs libpq
    asynchronously): each step of connecting waits at most the URL's ``connect_timeout``, each query at most
    :data:`STORAGE_ANSWER_TIMEOUT` for the server's answer. libpq alone bounds only the connect. Other storages are
    left as they are.

    :param url: An Optuna ``--storage``.
    """
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        parsed = make_url(url)
    except ArgumentError:
        return
    if parsed.get_backend_name() != "postgresql" or parsed.get_driver_name() != "psycopg2":
        return
    import psycopg2.extensions

    waits = functools.partial(
        _wait_for_server,
        connect_timeout=float(parsed.query.get("connect_timeout", STORAGE_CONNECT_TIMEOUT)),
        answer_timeout=float(STORAGE_ANSWER_TIMEOUT),
        server=parsed.render_as_string(hide_password=True),
    )
    psycopg2.extensions.set_wait_callback(waits)


def _wait_for_server(connection: Any, *, connect_timeout: float, answer_timeout: float, server: str) -> None:
    """psycopg2's wait callback: poll ``connection`` until its round trip is done, each wait bounded."""
    import psycopg2
    import psycopg2.extensions as extensions

    connecting = connection.status == extensions.STATUS_SETUP
    timeout = connect_timeout if connecting else answer_timeout
    while True:
        state = connection.poll()
        if state == extensions.POLL_OK:
            return
        descriptor = connection.fileno()
        if state == extensions.POLL_READ:
            ready = select.select([descriptor], [], [], timeout)[0]
        else:
            ready = select.select([], [descriptor], [], timeout)[1]
        if ready:
            continue
        if connecting:
            raise psycopg2.OperationalError("timeout expired")  # libpq's words for a connect that takes too long
        raise storage_no_answer()(
            f"the database server at {server} accepted the connection but did not answer within {timeout:g} s: check "
            "that it runs normally (not stalled, overloaded or waiting on a lock); the wait is "
            "sb3_dbd.zoo.STORAGE_ANSWER_TIMEOUT"
        )


def no_storage_answer_in(error: BaseException) -> Exception | None:
    """The :func:`storage_no_answer` error that caused ``error`` (through SQLAlchemy's and Optuna's), if any."""
    try:
        expected = storage_no_answer()
    except ImportError:
        return None
    seen: set[int] = set()
    stack: list[BaseException | None] = [error]
    while stack:
        current = stack.pop()
        if current is None or id(current) in seen:
            continue
        seen.add(id(current))
        if isinstance(current, expected):
            return current
        stack += [current.__cause__, current.__context__, getattr(current, "orig", None)]
    return None


def check_storage_connection(url: str) -> None:
    """
    Open one connection to the database of an Optuna storage URL, and close it.

    :param url: SQLAlchemy URL, with its ``connect_timeout`` (:func:`storage_with_timeout`).
    :raises StorageError: Naming the URL with its password hidden, the connect timeout and the driver's reason.
    """
    import sqlalchemy
    from sqlalchemy.exc import ArgumentError, SQLAlchemyError

    try:
        parsed = sqlalchemy.engine.make_url(url)
    except ArgumentError as error:
        raise StorageError(
            "--storage is neither a journal file (.log) nor a database URL such as "
            f"postgresql+psycopg2://user:password@host:5432/db ({error})"
        ) from error
    engine = sqlalchemy.create_engine(parsed)
    try:
        with engine.connect():
            pass
    except SQLAlchemyError as error:
        no_answer = no_storage_answer_in(error)
        if no_answer is not None:
            raise StorageError(f"--storage {parsed.render_as_string(hide_password=True)}: {no_answer}") from error
        reason = str(getattr(error, "orig", None) or error).strip().splitlines()[0]
        timeout = parsed.query.get("connect_timeout")
        waited = f" (waiting at most connect_timeout={timeout} s)" if timeout is not None else ""
        raise StorageError(
            f"--storage {parsed.render_as_string(hide_password=True)}: could not connect to the database{waited}: "
            f"{reason}. Check that the database server runs and answers at that host and port, and the user and "
            "database names; a longer wait is ?connect_timeout=<seconds> in the URL."
        ) from error
    finally:
        engine.dispose()


def init_rdb_storage(url: str, attempts: int = 5) -> None:
    """
    Create Optuna's tables in a database before use. Workers started together on an empty database otherwise race
    to create them, and all but one fail (``UniqueViolation`` on PostgreSQL); here a failed attempt is retried.
    A server that cannot be reached fails at once (:func:`check_storage_connection`), not after the retries.

    :param url: SQLAlchemy URL, e.g. ``postgresql+psycopg2://user:password@host:5432/db``.
    :param attempts: Number of attempts.
    :raises StorageError: If the server cannot be reached.
    """
    import optuna
    from sqlalchemy.exc import SQLAlchemyError

    check_storage_connection(url)
    for attempt in range(attempts):
        try:
            optuna.storages.RDBStorage(url)
            return
        except SQLAlchemyError:
            if attempt == attempts - 1:
                raise
            time.sleep(0.5 + random.random())


def _with_base_policy_kwargs(sampler: Callable[..., dict[str, Any]], base: dict[str, Any]) -> Callable[..., dict[str, Any]]:
    def sample(trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
        sampled = sampler(trial, n_actions, n_envs, additional_args)
        if isinstance(sampled.get("policy_kwargs"), dict):
            sampled["policy_kwargs"] = {**base, **sampled["policy_kwargs"]}
        return sampled

    return sample


@dataclass
class _RunFolders:
    """The run folders the managers of one command claimed, and whether its training started."""

    claimed: list[str] = field(default_factory=list)
    learning: bool = False

    def remove_unused(self) -> None:
        """Remove the claimed folders of a command that failed before training: they hold only its settings."""
        if not self.learning:
            for path in self.claimed:
                shutil.rmtree(path, ignore_errors=True)


_RUNS = _RunFolders()


class _FirstTrial(int):
    """Trial id 0 that counts as given where rl_zoo3 tests ``if self.trial_id`` (see ``read_hyperparameters``)."""

    def __new__(cls) -> _FirstTrial:
        return super().__new__(cls, 0)

    def __bool__(self) -> bool:
        return True


class ExperimentManager(zoo_exp_manager.ExperimentManager):
    """
    rl_zoo3's ``ExperimentManager`` with the additions listed in the module docstring (hyperparameter check,
    ``progress.csv``, ``run.json``, held-out evaluation folder, ``policy_kwargs`` merging for Optuna trials).
    """

    _trial_policy_kwargs: dict[str, Any] | None = None
    _save_path_claimed = False
    _interrupted = False  # by Ctrl-C

    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        if self.trial_id == 0:
            # rl_zoo3 loads a trial only when its id is truthy (the check of rl-baselines3-zoo issue #498): trial 0,
            # Optuna's first, would train the YAML's values.
            self.trial_id = _FirstTrial()
        return super().read_hyperparameters()

    def load_trial(self, storage: str, study_name: str, trial_id: int | None = None, convert: bool = True) -> dict[str, Any]:
        if not storage.endswith(".log"):
            storage = storage_with_timeout(storage)
            bound_storage_round_trips(storage)
            check_storage_connection(storage)
        params = super().load_trial(storage, study_name, trial_id, convert)
        if convert and isinstance(params.get("policy_kwargs"), dict):
            # The YAML's policy_kwargs are still a string here: merge after rl_zoo3 evaluated them.
            self._trial_policy_kwargs = params.pop("policy_kwargs")
        return params

    def _preprocess_hyperparams(self, hyperparams: dict[str, Any]):
        hyperparams = yaml_numbers(hyperparams)  # YAML 1.1 reads 1e-3 as a string
        block_sets_env_kwargs = "env_kwargs" in hyperparams
        check_callback_kwargs(hyperparams.get("callback"), self._where())
        hyperparams, env_wrapper, callbacks, vec_env_wrapper = super()._preprocess_hyperparams(hyperparams)
        if block_sets_env_kwargs and self._eval_env_kwargs_args is None:
            # rl_zoo3 passes a block's env_kwargs on to its evaluation env only when --env-kwargs is given too:
            # evaluate on the env that is trained on (e.g. at the block's action repeat).
            self.eval_env_kwargs = dict(self.env_kwargs)
        if self._trial_policy_kwargs is not None:
            hyperparams["policy_kwargs"] = {**(hyperparams.get("policy_kwargs") or {}), **self._trial_policy_kwargs}
        algo_class = rl_zoo3.ALGOS[self.algo]
        check_hyperparameters(algo_class, {k: v for k, v in hyperparams.items() if k != "policy"}, self._where())
        check_policy_kwargs(algo_class, hyperparams.get("policy"), hyperparams.get("policy_kwargs"), self._where())
        if not self._save_path_claimed:  # once: Optuna trials come through here again
            self._claim_save_path()  # after the check, so that a rejected config leaves no folder behind
        for callback in callbacks:
            if isinstance(callback, HeldOutEvalCallback) and callback.log_path is None:
                callback.log_path = self.save_path
        return hyperparams, env_wrapper, callbacks, vec_env_wrapper

    def _claim_save_path(self) -> None:
        """
        Create the run folder now, taking the next free number if another run has it.

        rl_zoo3 numbers run folders ``<env>_<N>`` by the highest ``N`` present plus one, when the manager is built:
        two runs started together with the same ``-f`` folder got the same ``N`` and wrote over each other's model
        and ``progress.csv``. ``os.mkdir`` is atomic, so each run gets its own folder.
        """
        head, _, run_id = self.save_path.rpartition("_")
        if not run_id.isdigit():  # --uuid names the folder uniquely
            return
        number = int(run_id)
        os.makedirs(os.path.dirname(head) or ".", exist_ok=True)
        while True:
            try:
                os.mkdir(f"{head}_{number}")
                break
            except FileExistsError:
                number += 1
        self.save_path = f"{head}_{number}"
        self.params_path = f"{self.save_path}/{self.env_name}"
        self._save_path_claimed = True
        _RUNS.claimed.append(self.save_path)

    def _where(self) -> str:
        return f"{self.config} (block '{self.env_name.gym_id}' or 'default', plus -params)"

    def create_log_folder(self) -> None:
        super().create_log_folder()
        if not self.optimize_hyperparameters:
            self._write_run_json()

    def _write_run_json(self) -> None:
        info: dict[str, Any] = {"algo": self.algo, "env_id": self.env_name.gym_id, "seed": self.seed}
        action_repeat = env_action_repeat(self.env_name.gym_id, self.env_kwargs)
        if action_repeat is not None:
            info["action_repeat"] = action_repeat
        # The -i model a resumed run continues from (its n_timesteps are then the steps added to that model's).
        trained_agent = self.trained_agent if self.continue_training else None
        info.update(n_timesteps=self.n_timesteps, conf_file=self.config, trained_agent=trained_agent)
        scale = config_scale(self.config)
        if scale is not None:
            info["scale"] = scale
        extra = os.environ.get(RUN_INFO_ENV)
        if extra:
            try:
                info.update(json.loads(extra))
            except (json.JSONDecodeError, TypeError, ValueError) as error:
                raise ZooConfigError(f"{RUN_INFO_ENV} must hold a JSON object, got {extra!r} ({error})") from error
        with open(os.path.join(self.save_path, "run.json"), "w") as file:
            json.dump(info, file, indent=2)

    def learn(self, model: BaseAlgorithm) -> None:
        """
        rl_zoo3's ``learn``, except that

        - a Ctrl-C first says what happens next (the end-of-training callbacks, then saving);
        - with ``-i`` the step count goes on from the loaded model's (``reset_num_timesteps=False``): ``-n`` steps
          more, no second warm-up of ``learning_starts`` random steps, checkpoints named by the total count;
        - the progress bars close after a Ctrl-C too (rl_zoo3 ends only its first callback, which is the bar only
          when the YAML lists no callback).
        """
        _RUNS.learning = True
        kwargs: dict[str, Any] = {"reset_num_timesteps": not self.continue_training}
        if self.log_interval > -1:
            kwargs["log_interval"] = self.log_interval
        elif self.log_interval < -1:  # rl_zoo3: no automatic logging
            kwargs["log_interval"] = None
        if self.callbacks:
            kwargs["callback"] = self.callbacks
        if self.algo == "ars" and self.n_envs > 1:
            kwargs["async_eval"] = zoo_exp_manager.AsyncEval(
                [lambda: self.create_envs(n_envs=1, no_log=True) for _ in range(self.n_envs)], model.policy
            )
        with _interrupt_notice(lambda: self._interrupt_message(model)):
            try:
                model.learn(self.n_timesteps, **kwargs)
            except KeyboardInterrupt:
                pass  # the model is saved after all
            finally:
                for callback in self.callbacks:
                    if isinstance(callback, ProgressBarCallback):
                        callback.on_training_end()
                if self.callbacks:
                    self.callbacks[0].on_training_end()  # as rl_zoo3 does, e.g. the last held-out evaluation
                with contextlib.suppress(EOFError):
                    assert model.env is not None
                    model.env.close()

    def _interrupt_message(self, model: BaseAlgorithm) -> str:
        self._interrupted = True
        total = getattr(model, "_total_timesteps", self.n_timesteps)  # set when learn() starts, -i's steps included
        return (
            f"\nInterrupted at {model.num_timesteps:,} of {total:,} agent steps: finishing the callbacks "
            f"(e.g. a last held-out evaluation), then saving the model to {self._model_path()}. "
            "Press Ctrl-C again to stop at once without saving."
        )

    def _model_path(self) -> str:
        return f"{self.save_path}/{self.env_name}.zip"

    def save_trained_model(self, model: BaseAlgorithm) -> None:
        super().save_trained_model(model)
        if self._interrupted:
            print(f"Saved the model at {model.num_timesteps:,} agent steps to {self._model_path()}", flush=True)

    def create_callbacks(self) -> None:
        super().create_callbacks()
        # --progress: the project's bars (the env-step bar with the time left at the average rate, and one over each
        # update phase) in place of SB3's.
        self.callbacks = [ProgressBarCallback() if type(c) is SB3ProgressBarCallback else c for c in self.callbacks]
        if self.save_replay_buffer:
            self.callbacks = [_with_buffer(callback) for callback in self.callbacks]
        if not self.optimize_hyperparameters:
            self.callbacks.append(ProgressCSVCallback(self.save_path))

    def _load_pretrained_agent(self, hyperparams: dict[str, Any], env: VecEnv) -> BaseAlgorithm:
        # A save killed in that run (e.g. with the run itself) left its temporary file there.
        _remove_stale_temporaries(os.path.dirname(self.trained_agent) or ".")
        try:
            # rl_zoo3 loads <folder>/replay_buffer.pkl, saved at the end of a run; a checkpoint has its own.
            model = super()._load_pretrained_agent(hyperparams, env)
            buffer_path = checkpoint_buffer_path(self.trained_agent)
            if buffer_path is not None and buffer_path.exists():
                print(f"Loading the checkpoint's replay buffer {buffer_path}")
                model.load_replay_buffer(buffer_path)  # type: ignore[attr-defined]
        except ValueError as error:  # our load's and the buffer's checks: one line, not a traceback
            raise ZooConfigError(f"-i {self.trained_agent}: {error}") from error
        return model

    def hyperparameters_optimization(self) -> None:
        _RUNS.learning = True  # trials train: what the folder holds from here on is kept
        if self.storage is not None and not self.storage.endswith(".log"):
            self.storage = storage_with_timeout(self.storage)  # also for rl_zoo3's own connections
            bound_storage_round_trips(self.storage)
            init_rdb_storage(self.storage)
        sampler = zoo_hyperparams_opt.HYPERPARAMS_SAMPLER[self.algo]
        base = self._hyperparams.get("policy_kwargs")
        if base:
            zoo_hyperparams_opt.HYPERPARAMS_SAMPLER[self.algo] = _with_base_policy_kwargs(sampler, base)
        try:
            super().hyperparameters_optimization()
        finally:
            zoo_hyperparams_opt.HYPERPARAMS_SAMPLER[self.algo] = sampler


def _remove_stale_temporaries(folder: str) -> None:
    """Remove the temporary files of killed saves in ``folder`` (:func:`~sb3_dbd.persistence.remove_stale_temporaries_in`)."""
    removed = remove_stale_temporaries_in(folder)
    if removed:
        names = ", ".join(path.name for path in removed)
        print(f"Removed {len(removed)} temporary file{'s' * (len(removed) != 1)} of killed saves in {folder}: {names}")


def _with_buffer(callback: Any) -> Any:
    """rl_zoo3's ``--save-freq`` checkpoint callback replaced by one that saves the replay buffer with the model."""
    if type(callback) is not CheckpointCallback:
        return callback
    return CheckpointWithBufferCallback(
        callback.save_freq, callback.save_path, callback.name_prefix, callback.save_vecnormalize, verbose=callback.verbose
    )


def config_scale(conf_file: str | None) -> str | None:
    """
    Scale of a zoo config, from its name: ``zoo_configs/dbd_cpu.yml`` -> ``"cpu"``; an algorithm's own file
    (``dbd.yml``, ``dreamer.yml``, ``hybrid.yml``) -> ``"full"`` (Dreamer-v1 sizes); ``None`` for other names.
    """
    if not conf_file:
        return None
    stem = os.path.splitext(os.path.basename(conf_file))[0]
    algo, _, suffix = stem.partition("_")
    if algo not in ALGOS:
        return None
    return suffix or "full"


@contextlib.contextmanager
def _interrupt_notice(message: Callable[[], str]) -> Iterator[None]:
    """
    On the first Ctrl-C (SIGINT), print ``message()`` to stderr and raise ``KeyboardInterrupt`` as usual; a second
    Ctrl-C then gets Python's default handling. Only in the main thread (elsewhere signals cannot be handled).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGINT)

    def notify(signum, frame) -> None:
        signal.signal(signal.SIGINT, previous)
        print(message(), file=sys.stderr, flush=True)
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, notify)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def _patched_zoo(argv: list[str]) -> Iterator[None]:
    """
    Our ExperimentManager, ``argv`` and, for ``enjoy`` and ``record``, envs made as their run was trained
    (:func:`_as_trained`), for the duration of one rl_zoo3 command.
    """
    original_manager, original_argv = zoo_exp_manager.ExperimentManager, sys.argv
    original_create = rl_zoo3.utils.create_test_env
    zoo_exp_manager.ExperimentManager = ExperimentManager  # type: ignore[misc]
    sys.argv = argv
    # enjoy imports it from rl_zoo3, record_video from rl_zoo3.utils (train does not use it).
    rl_zoo3.create_test_env = rl_zoo3.utils.create_test_env = _as_trained(original_create, _explicit_env_kwargs(argv[1:]))
    try:
        yield
    finally:
        zoo_exp_manager.ExperimentManager = original_manager  # type: ignore[misc]
        sys.argv = original_argv
        rl_zoo3.create_test_env = rl_zoo3.utils.create_test_env = original_create


def _explicit_env_kwargs(args: list[str]) -> dict[str, Any]:
    """The ``--env-kwargs`` of a command line, read as rl_zoo3 reads them (``{}`` if none)."""
    from rl_zoo3.utils import StoreDict

    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)  # --env is not --env-kwargs
    parser.add_argument("--env-kwargs", type=str, nargs="+", action=StoreDict)
    try:
        known, _ = parser.parse_known_args(args)
    except (SyntaxError, NameError, TypeError, ValueError, SystemExit):
        return {}  # values rl_zoo3 cannot read either: its own parser says what is wrong
    return known.env_kwargs or {}


def _as_trained(create_test_env: Callable[..., VecEnv], explicit_kwargs: dict[str, Any]) -> Callable[..., VecEnv]:
    """
    rl_zoo3's ``create_test_env`` (used by ``enjoy`` and ``record``) that makes the env with the ``gym.make``
    arguments its run was trained with (:func:`~sb3_dbd.trained_env.read_trained_env`; rl_zoo3's ``record`` drops
    the YAML block's ``env_kwargs``), says at which action repeat, and refuses an explicit other one.

    :param create_test_env: rl_zoo3's function.
    :param explicit_kwargs: The command line's ``--env-kwargs``.
    """
    signature = inspect.signature(create_test_env)

    def create(*args: Any, **kwargs: Any) -> VecEnv:
        bound = signature.bind(*args, **kwargs)
        bound.apply_defaults()
        stats_path = bound.arguments["stats_path"]  # <run>/<EnvName>, rl_zoo3's folder of config.yml and args.yml
        trained = read_trained_env(os.path.dirname(stats_path)) if stats_path else TrainedEnv()
        check_action_repeat(explicit_kwargs, trained)
        env_kwargs = {**trained.env_kwargs, **(bound.arguments["env_kwargs"] or {})}
        bound.arguments["env_kwargs"] = env_kwargs
        line = action_repeat_line(bound.arguments["env_id"], env_kwargs, trained)
        if line is not None:
            print(line)
        return create_test_env(*bound.args, **bound.kwargs)

    return create


def _print_once(prefix: str) -> Callable[..., None]:
    """``print`` that skips a line starting with ``prefix`` it printed before (rl_zoo3's record says "Loading" twice)."""
    printed: set[str] = set()

    def print_once(*values: object, **kwargs: Any) -> None:
        line = " ".join(map(str, values))
        if line.startswith(prefix):
            if line in printed:
                return
            printed.add(line)
        print(*values, **kwargs)

    return print_once


def _fail(prog: str, message: str) -> None:
    print(f"{prog}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def _check_train_args(args: list[str], prog: str) -> list[str]:
    """
    Fail early (exit status 2) on what rl_zoo3 would turn into a confusing error.

    :return: ``args`` with a packaged config's name (``--conf-file dbd_cpu``) replaced by its path.
    """
    if "-h" in args or "--help" in args:
        return args
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("-conf", "--conf-file", default=None)
    parser.add_argument("--algo", default="ppo")
    known, _ = parser.parse_known_args(args)
    if known.conf_file is None:
        example = f"{known.algo}_cpu" if known.algo in ALGOS else "<file>.yml"
        _fail(
            prog,
            f"--conf-file is required (e.g. --conf-file {example}, a packaged config, or a path); without it rl_zoo3 "
            f"looks for hyperparams/{known.algo}.yml inside its own package",
        )
    if known.conf_file.endswith(".py"):
        if not os.path.isfile(known.conf_file):
            _fail(prog, f"--conf-file {known.conf_file!r} does not exist (working directory: {os.getcwd()})")
        return args
    try:
        path = resolve_conf_file(known.conf_file)
    except ValueError as error:
        _fail(prog, f"{error} (working directory: {os.getcwd()})")
    index = next(i for i, arg in enumerate(args) if arg in ("-conf", "--conf-file") or arg.startswith("--conf-file="))
    if args[index].startswith("--conf-file="):
        return [*args[:index], f"--conf-file={path}", *args[index + 1 :]]
    return [*args[: index + 1], path, *args[index + 2 :]]


def _check_enjoy_args(args: list[str], prog: str) -> None:
    """Fail early (exit status 2) on a ``-f`` folder without runs of ``--algo``, which rl_zoo3 reports by a traceback."""
    if "-h" in args or "--help" in args:
        return
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("-f", "--folder", default=None)
    parser.add_argument("--algo", default="ppo")
    known, _ = parser.parse_known_args(args)
    if known.folder is not None and not os.path.isdir(os.path.join(known.folder, known.algo)):
        where = "does not exist" if not os.path.isdir(known.folder) else f"has no {known.algo}/ folder of runs"
        _fail(
            prog,
            f"-f {known.folder!r} {where} (working directory: {os.getcwd()}): give the -f folder that "
            f"`python -m sb3_dbd.zoo train --algo {known.algo} ... -f <folder>` trained into (default: logs)",
        )


def _run(module: str, args: Sequence[str] | None, prog: str) -> None:
    args = list(sys.argv[1:] if args is None else args)
    if module == "rl_zoo3.train":
        args = _check_train_args(args, prog)
    else:
        _check_enjoy_args(args, prog)
    register()
    _RUNS.claimed.clear()
    _RUNS.learning = False
    with _patched_zoo([prog, *args]):
        try:
            # sys.argv[0] stays ``prog``, so that rl_zoo3's usage and errors name the command that was typed.
            runpy.run_module(module, {"print": _print_once("Loading ")}, run_name="__main__", alter_sys=False)
        except BaseException as error:
            _RUNS.remove_unused()  # a run that failed before training leaves no empty numbered folder
            if isinstance(error, ZooConfigError | ActionRepeatMismatch):
                _fail(prog, str(error))
            if isinstance(error, ValueError) and "not found in gym registry" in str(error):
                _fail(prog, f"--env {error}")  # rl_zoo3's hint on an env id typo
            no_answer = no_storage_answer_in(error)
            if no_answer is not None:  # a storage that stalled mid-run, through Optuna's and SQLAlchemy's errors
                _fail(prog, f"--storage: {no_answer}")
            raise


def train(args: Sequence[str] | None = None) -> None:
    """rl_zoo3's ``train`` (including ``-optimize``) with DBD registered; ``args`` default to ``sys.argv[1:]``."""
    _run("rl_zoo3.train", args, "dbd-train")


def enjoy(args: Sequence[str] | None = None) -> None:
    """rl_zoo3's ``enjoy`` with DBD registered; ``args`` default to ``sys.argv[1:]``."""
    _run("rl_zoo3.enjoy", args, "dbd-enjoy")


def record(args: Sequence[str] | None = None) -> None:
    """rl_zoo3's ``record_video`` with DBD registered; ``args`` default to ``sys.argv[1:]``."""
    _run("rl_zoo3.record_video", args, "dbd-record")


COMMANDS: dict[str, Callable[[Sequence[str] | None], None]] = {"train": train, "enjoy": enjoy, "record": record}

USAGE = """usage: python -m sb3_dbd.zoo {train,enjoy,record} [rl_zoo3 arguments]

  train   rl_zoo3 train (and -optimize); --conf-file is required: a packaged config (dbd, dbd_cpu, dreamer,
          dreamer_cpu, hybrid, hybrid_cpu) or a path
  enjoy   rl_zoo3 enjoy
  record  rl_zoo3 record_video

Algorithms: dbd, dreamer, hybrid. `python -m sb3_dbd.zoo <command> -h` lists rl_zoo3's flags."""


def main(args: Sequence[str] | None = None) -> None:
    """``python -m sb3_dbd.zoo {train,enjoy,record} ...``; without a command, arguments go to ``train``."""
    args = list(sys.argv[1:] if args is None else args)
    if not args or args[0] in ("-h", "--help"):
        print(USAGE)
        return
    if args[0] in COMMANDS:
        COMMANDS[args[0]](args[1:])
    elif args[0].startswith("-"):
        train(args)
    else:
        _fail("python -m sb3_dbd.zoo", f"unknown command {args[0]!r}; expected one of {', '.join(COMMANDS)}")


if __name__ == "__main__":  # required: SubprocVecEnv workers re-import the main module
    main()
