"""The env a saved model was trained on, read from its run folder, so that it is scored, watched and recorded at the
action repeat (and with the other ``gym.make`` arguments) it was trained with.

A run folder of ``python -m sb3_dbd.zoo train`` holds ``run.json`` (``env_id``, ``algo``, ``action_repeat``, ...)
and rl_zoo3's ``<EnvName>/config.yml`` (the YAML block as trained, its ``env_kwargs`` included) and
``<EnvName>/args.yml`` (the command line: ``--env-kwargs``, which replaces the block's ``env_kwargs``). A model at
another action repeat than it was trained at scores as another agent, so an explicit other one is refused
(:func:`check_action_repeat`).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import os
import pathlib
from typing import Any

import gymnasium as gym
import yaml
from gymnasium.envs.registration import load_env_creator

__all__ = [
    "NOT_INHERITED",
    "ActionRepeatMismatch",
    "TrainedEnv",
    "action_repeat_line",
    "check_action_repeat",
    "env_action_repeat",
    "inherited_env_kwargs",
    "read_trained_env",
]

#: ``gym.make`` arguments that choose the scene or the episode stream rather than how the env is built: an evaluation
#: env on other distractors never inherits them from the training env.
NOT_INHERITED = ("domain", "task", "distractor", "split", "seed", "render_mode")


class ActionRepeatMismatch(ValueError):
    """An action repeat asked for explicitly that is not the one the model was trained at."""


@dataclasses.dataclass(frozen=True)
class TrainedEnv:
    """
    What a run folder records about the env of its model.

    :param env_id: Gymnasium id of the training env (``None`` if nothing says).
    :param algo: ``--algo`` of the run (``None`` if nothing says).
    :param env_kwargs: The ``gym.make`` arguments it was trained with beyond the registration (``{}``: none or unknown).
    :param action_repeat: The action repeat it was trained at (``None`` if unknown, or the env has none).
    :param sources: The files these were read from (empty: nothing found).
    """

    env_id: str | None = None
    algo: str | None = None
    env_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    action_repeat: int | None = None
    sources: tuple[pathlib.Path, ...] = ()

    def where(self) -> str:
        """
        The files read, for messages: ``"logs/dbd/<EnvName>_1 (run.json, <EnvName>/config.yml)"``, or
        ``"no run.json or rl_zoo3 config.yml/args.yml"`` if none.
        """
        if not self.sources:
            return "no run.json or rl_zoo3 config.yml/args.yml"
        folder = pathlib.Path(os.path.commonpath(self.sources)) if len(self.sources) > 1 else self.sources[0].parent
        return f"{folder} ({', '.join(str(path.relative_to(folder)) for path in self.sources)})"


def env_action_repeat(env_id: str, env_kwargs: dict[str, Any] | None = None) -> int | None:
    """
    Action repeat of a registered env: ``action_repeat`` from the kwargs, else the default of its entry point.

    :return: The action repeat, or ``None`` if the env has no ``action_repeat`` argument.
    """
    spec = gym.spec(env_id)
    kwargs = {**spec.kwargs, **(env_kwargs or {})}
    if "action_repeat" in kwargs:
        return int(kwargs["action_repeat"])
    try:
        creator = load_env_creator(spec.entry_point) if isinstance(spec.entry_point, str) else spec.entry_point
        parameter = inspect.signature(creator).parameters.get("action_repeat")  # type: ignore[arg-type]
    except (ImportError, AttributeError, TypeError, ValueError):
        return None
    if parameter is None or parameter.default is inspect.Parameter.empty:
        return None
    return int(parameter.default)


def inherited_env_kwargs(env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """The training env's ``gym.make`` arguments that an evaluation env is made with: all but :data:`NOT_INHERITED`."""
    return {key: value for key, value in env_kwargs.items() if key not in NOT_INHERITED}


def _load_yaml(path: pathlib.Path) -> dict[str, Any]:
    with open(path) as file:
        loaded = yaml.load(file, Loader=yaml.UnsafeLoader)  # rl_zoo3 writes OrderedDicts with python tags
    return dict(loaded) if isinstance(loaded, dict) else {}


def read_trained_env(path: str | pathlib.Path) -> TrainedEnv:
    """
    Read what a run folder records about its env.

    :param path: The run folder, or a model file in it (``<run>/<EnvName>.zip``, ``<run>/best_model.zip``,
        ``<run>/rl_model_<N>_steps.zip``); a model's folder and the folder above it are searched.
    :return: The training env as recorded; ``TrainedEnv()`` if the folder records nothing.
    """
    path = pathlib.Path(path)
    folders = [path] if path.is_dir() else [path.parent, path.parent.parent]
    for folder in folders:
        run_json = folder / "run.json"
        configs = sorted(folder.glob("*/config.yml"))
        args_files = sorted(folder.glob("*/args.yml"))
        if run_json.is_file() or configs or args_files:
            return _read_run_folder(run_json, configs[:1], args_files[:1])
    return TrainedEnv()


def _read_run_folder(run_json: pathlib.Path, configs: list[pathlib.Path], args_files: list[pathlib.Path]) -> TrainedEnv:
    info = json.loads(run_json.read_text()) if run_json.is_file() else {}
    config = _load_yaml(configs[0]) if configs else {}
    args = _load_yaml(args_files[0]) if args_files else {}
    env_id = info.get("env_id") or (str(args["env"]) if args.get("env") is not None else None)
    # rl_zoo3: --env-kwargs replace the block's env_kwargs, and config.yml then holds them already.
    env_kwargs = dict(config.get("env_kwargs") or args.get("env_kwargs") or {})
    action_repeat = info.get("action_repeat")
    if action_repeat is None and env_id is not None and env_id in gym.registry:
        action_repeat = env_action_repeat(env_id, env_kwargs)
    sources = tuple(p for p in (run_json, *configs, *args_files) if p.is_file())
    algo = info.get("algo") or args.get("algo")
    return TrainedEnv(env_id, algo, env_kwargs, None if action_repeat is None else int(action_repeat), sources)


def check_action_repeat(explicit_kwargs: dict[str, Any] | None, trained: TrainedEnv, option: str = "--env-kwargs") -> None:
    """
    Refuse an explicit ``action_repeat`` other than the one the model was trained at.

    :param explicit_kwargs: The ``gym.make`` arguments given on the command line.
    :param trained: The training env (:func:`read_trained_env`).
    :param option: The option that gave them, for the message.
    :raises ActionRepeatMismatch: Naming both action repeats, where the trained one was read, and what to do.
    """
    if not explicit_kwargs or "action_repeat" not in explicit_kwargs or trained.action_repeat is None:
        return
    asked = int(explicit_kwargs["action_repeat"])
    if asked != trained.action_repeat:
        raise ActionRepeatMismatch(
            f"{option} sets action_repeat={asked}, but the model was trained at action repeat {trained.action_repeat} "
            f"({trained.where()}): at another action repeat it acts at another rate and its scores are not those of "
            f"the trained agent. Leave action_repeat out (it is taken from the run) or set it to {trained.action_repeat}."
        )


def action_repeat_line(env_id: str, env_kwargs: dict[str, Any], trained: TrainedEnv) -> str | None:
    """
    One line saying at which action repeat an env is made and why, e.g. ``"sb3_dbd/cartpole-balance-video-test-v0
    at action repeat 8 (as trained: logs/dbd/... (run.json, ...))"``, with the episode limit if
    ``max_episode_steps`` sets one.

    :param env_id: The env's id.
    :param env_kwargs: The ``gym.make`` arguments it is made with.
    :param trained: The training env (:func:`read_trained_env`).
    :return: The line, or ``None`` if the env has no action repeat (or is not registered).
    """
    action_repeat = env_action_repeat(env_id, env_kwargs) if env_id in gym.registry else None
    if action_repeat is None:
        return None
    if trained.action_repeat is not None:
        origin = f"as trained: {trained.where()}"
    else:
        origin = f"the env's default: {trained.where()} next to the model records the training env"
    limit = env_kwargs.get("max_episode_steps")
    episodes = f"; episodes of at most {limit} agent steps (max_episode_steps)" if limit is not None else ""
    return f"{env_id} at action repeat {action_repeat} ({origin}){episodes}"
