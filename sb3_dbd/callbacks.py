"""Training callbacks: evaluation on held-out distractors, the world model's open-loop error, a CSV copy of the
training log, and checkpoints that keep the model and its replay buffer together.

All can be listed under ``callback:`` in an rl_zoo3 YAML file::

    callback:
      - sb3_dbd.callbacks.HeldOutEvalCallback:
          eval_freq: 10000
          n_eval_episodes: 10
      - sb3_dbd.callbacks.OpenLoopErrorCallback:
          eval_freq: 10000
"""

from __future__ import annotations

import os
import pathlib
import re
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EventCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import CSVOutputFormat
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.vec_env import (
    VecEnv,
    VecEnvWrapper,
    VecFrameStack,
    VecNormalize,
    VecTransposeImage,
    sync_envs_normalization,
)

from sb3_dbd.evaluation import (
    LATENT_FEATURES,
    EvaluationResults,
    evaluate,
    heldout_env_id,
    no_heldout_counterpart,
    representation_metrics,
)
from sb3_dbd.open_loop import open_loop_error
from sb3_dbd.persistence import remove_stale_temporaries_in
from sb3_dbd.trained_env import NOT_INHERITED as _NOT_INHERITED

__all__ = [
    "CheckpointWithBufferCallback",
    "HeldOutEvalCallback",
    "OpenLoopErrorCallback",
    "ProgressCSVCallback",
    "checkpoint_buffer_path",
    "latest_checkpoint",
    "training_env_id",
    "training_env_kwargs",
]


def _first_env_spec(env: VecEnv) -> gym.envs.registration.EnvSpec | None:
    """The ``EnvSpec`` of the first env inside a VecEnv, ``None`` if it was not made from an id."""
    try:
        return env.get_attr("spec", indices=[0])[0]
    except (AttributeError, IndexError):
        return None


def training_env_id(env: VecEnv) -> str | None:
    """Gymnasium id of the (first) env inside a VecEnv, or ``None`` if it was not made from an id."""
    spec = _first_env_spec(env)
    return None if spec is None else spec.id


def training_env_kwargs(env: VecEnv) -> dict[str, Any]:
    """
    The ``gym.make`` keyword arguments the (first) env inside a VecEnv was made with beyond those of its
    registration, e.g. ``{"action_repeat": 8}``, so that an evaluation env can be built the same way. Arguments that
    choose the distractors (``distractor``, ``split``), the task, the seed and the render mode are left out.

    :param env: The training env.
    :return: The keyword arguments (empty if the env was not made from a registered id).
    """
    spec = _first_env_spec(env)
    if spec is None or spec.id not in gym.registry:
        return {}
    registered = gym.spec(spec.id)
    kwargs = {
        key: value
        for key, value in spec.kwargs.items()
        if key not in _NOT_INHERITED and (key not in registered.kwargs or not _equal(registered.kwargs[key], value))
    }
    if spec.max_episode_steps != registered.max_episode_steps:
        kwargs["max_episode_steps"] = spec.max_episode_steps
    return kwargs


def _equal(a: Any, b: Any) -> bool:
    try:
        return bool(a == b)
    except (TypeError, ValueError):  # e.g. arrays
        return False


def _mirror_wrappers(training_env: VecEnv, eval_env: VecEnv) -> VecEnv:
    """Wrap ``eval_env`` like ``training_env`` (frame stacking, normalisation, image transposition)."""
    chain = []
    env: VecEnv = training_env
    while isinstance(env, VecEnvWrapper):
        chain.append(env)
        env = env.venv
    for wrapper in reversed(chain):  # innermost first
        if isinstance(wrapper, VecNormalize):
            eval_env = VecNormalize(eval_env, training=False, norm_obs=wrapper.norm_obs, norm_reward=False)
        elif isinstance(wrapper, VecFrameStack):
            eval_env = VecFrameStack(eval_env, wrapper.stacked_obs.n_stack)
        elif isinstance(wrapper, VecTransposeImage):
            eval_env = VecTransposeImage(eval_env)
    space = eval_env.observation_space
    if (
        not any(isinstance(wrapper, VecTransposeImage) for wrapper in chain)
        and is_image_space(space)
        and not is_image_space_channels_first(space)  # type: ignore[arg-type]
    ):
        eval_env = VecTransposeImage(eval_env)
    return eval_env


class HeldOutEvalCallback(EventCallback):
    """
    Evaluate the agent every ``eval_freq`` agent steps on the held-out distractors of its task, i.e. on the
    ``-video-test-`` counterpart of the training env id (or on ``eval_env_id``), with the recurrent ``predict``.

    It logs under ``eval/heldout/``: ``mean_reward``, ``std_reward``, ``mean_discounted_reward`` and
    ``std_discounted_reward`` (discounted with the model's ``gamma``, the paper's metric), ``mean_ep_length``, and,
    if ``representation_metrics``, ``rank_correlation``, ``order_distance`` and ``linear_probe_r2`` of the latents
    visited during those episodes against ``info["state"]`` (on a random subsample of ``max_metric_samples``
    observations, so that values stay comparable). With a ``log_path`` it writes ``heldout_evaluations.npz`` (SB3
    ``EvalCallback`` format: ``timesteps``, ``results``, ``ep_lengths``, plus ``discounted_results``) and, at the end
    of training, ``latents.npz`` (``latents`` (N, D), ``states`` (N, S)) from the last evaluation.

    It runs beside rl_zoo3's ``EvalCallback`` on the training distractors. When trained through
    ``python -m sb3_dbd.zoo train``, ``log_path`` defaults to the run folder.

    :param eval_env_id: Gymnasium id to evaluate on; ``None`` derives it from the training env id
        (:func:`~sb3_dbd.evaluation.heldout_env_id`). A training id without a held-out counterpart (a state id) is evaluated on
        nothing: the callback warns once and logs and writes nothing.
    :param eval_freq: Evaluate every ``eval_freq`` agent steps (summed over the training envs); <= 0 disables.
    :param n_eval_episodes: Episodes per evaluation.
    :param deterministic: Deterministic actions.
    :param representation_metrics: Compute the representation metrics (needs ``info["state"]``).
    :param latent_feature: ``"stoch"`` (posterior ``s_t``) or ``"full"`` (``[s_t, h_t]``) for the metrics.
    :param max_metric_samples: Size of the random subsample of observations used for the metrics.
    :param log_path: Folder of ``heldout_evaluations.npz`` and ``latents.npz``; ``None`` writes no file.
    :param save_latents: Write ``latents.npz`` at the end of training (requires ``log_path``).
    :param eval_at_end: Evaluate once more at the end of training if the last evaluation was earlier.
    :param n_eval_envs: Number of evaluation envs.
    :param eval_env_kwargs: Keyword arguments of ``gym.make`` for the evaluation env; ``None`` uses those the training
        env was made with beyond its registration (:func:`training_env_kwargs`, e.g. its ``action_repeat``), as
        rl_zoo3's evaluation env uses ``--env-kwargs`` when no ``--eval-env-kwargs`` are given.
    :param seed: Seed of the evaluation env; ``None`` uses the model's seed (+ 10 000).
    :param callback_after_eval: Callback triggered after every evaluation.
    :param verbose: 1 prints a line per evaluation.
    """

    def __init__(
        self,
        eval_env_id: str | None = None,
        eval_freq: int = 10_000,
        n_eval_episodes: int = 10,
        deterministic: bool = True,
        representation_metrics: bool = True,
        latent_feature: str = "stoch",
        max_metric_samples: int = 1000,
        log_path: str | None = None,
        save_latents: bool = True,
        eval_at_end: bool = True,
        n_eval_envs: int = 1,
        eval_env_kwargs: dict[str, Any] | None = None,
        seed: int | None = None,
        callback_after_eval: BaseCallback | None = None,
        verbose: int = 1,
    ):
        super().__init__(callback_after_eval, verbose=verbose)
        if latent_feature not in LATENT_FEATURES:
            raise ValueError(f"latent_feature must be one of {LATENT_FEATURES}, got {latent_feature!r}")
        if n_eval_episodes < 1:
            raise ValueError(f"n_eval_episodes must be >= 1, got {n_eval_episodes}")
        self.eval_env_id = eval_env_id
        self.eval_freq = eval_freq
        self.n_eval_episodes = n_eval_episodes
        self.deterministic = deterministic
        self.representation_metrics = representation_metrics
        self.latent_feature = latent_feature
        self.max_metric_samples = max_metric_samples
        self.log_path = log_path
        self.save_latents = save_latents
        self.eval_at_end = eval_at_end
        self.n_eval_envs = n_eval_envs
        self.eval_env_kwargs = eval_env_kwargs
        self.seed = seed
        self.eval_env: VecEnv | None = None
        self.last_results: EvaluationResults | None = None
        self.last_metrics: dict[str, float] = {}
        self._last_eval_timestep = -1
        self.evaluations_timesteps: list[int] = []
        self.evaluations_results: list[np.ndarray] = []
        self.evaluations_discounted: list[np.ndarray] = []
        self.evaluations_length: list[np.ndarray] = []

    @property
    def _collect(self) -> bool:
        return self.representation_metrics or (self.save_latents and self.log_path is not None)

    def _init_callback(self) -> None:
        super()._init_callback()
        if self.eval_env_id is None:
            self.eval_env_id = self._heldout_env_id()
        if self.eval_env_id is None:  # nothing held out: no evaluation, no files
            self._eval_every = 0
            return
        gym.spec(self.eval_env_id)  # fail early on unknown ids
        if self.seed is None and self.model.seed is not None:
            self.seed = int(self.model.seed) + 10_000
        if self.eval_env_kwargs is None:
            self.eval_env_kwargs = training_env_kwargs(self.training_env)
        eval_env = make_vec_env(self.eval_env_id, n_envs=self.n_eval_envs, seed=self.seed, env_kwargs=self.eval_env_kwargs)
        self.eval_env = _mirror_wrappers(self.training_env, eval_env)
        # Count agent steps, like rl_zoo3 does for its EvalCallback.
        self._eval_every = max(self.eval_freq // self.training_env.num_envs, 1) if self.eval_freq > 0 else 0
        if self.log_path is not None:
            os.makedirs(self.log_path, exist_ok=True)
        if self.verbose >= 1:
            print(f"Held-out evaluation on {self.eval_env_id}")

    def _heldout_env_id(self) -> str | None:
        """The held-out counterpart of the training env id; ``None``, with a warning, if it has none."""
        train_id = training_env_id(self.training_env)
        if train_id is None:
            raise ValueError("HeldOutEvalCallback: the training env has no gymnasium id; pass eval_env_id explicitly")
        heldout = heldout_env_id(train_id)
        if heldout is None:
            warnings.warn(
                f"HeldOutEvalCallback: {no_heldout_counterpart(train_id)}, so no held-out evaluation is run; pass "
                "eval_env_id to evaluate on another id",
                stacklevel=2,
            )
        return heldout

    def _on_step(self) -> bool:
        if self._eval_every > 0 and self.n_calls % self._eval_every == 0:
            return self.run_evaluation()
        return True

    def _on_training_end(self) -> None:
        # rl_zoo3 calls on_training_end() of its first callback a second time: do the work once.
        if self.eval_env is None:
            return
        if self.eval_at_end and self._last_eval_timestep != self.num_timesteps:
            self.run_evaluation()
        if self.save_latents and self.log_path is not None and self.last_results is not None:
            assert self.last_results.latents is not None and self.last_results.states is not None
            np.savez(
                os.path.join(self.log_path, "latents.npz"),
                latents=self.last_results.latents,
                states=self.last_results.states,
                timestep=self._last_eval_timestep,
                feature=self.latent_feature,
            )
        self.eval_env.close()
        self.eval_env = None

    def run_evaluation(self) -> bool:
        """Evaluate now, log and save the results; returns the ``callback_after_eval`` verdict."""
        assert self.eval_env is not None, "run_evaluation() needs the callback to be initialised"
        if self.model.get_vec_normalize_env() is not None:
            sync_envs_normalization(self.training_env, self.eval_env)
        results = evaluate(
            self.model,
            self.eval_env,
            self.n_eval_episodes,
            gamma=self.model.gamma,  # type: ignore[attr-defined]
            deterministic=self.deterministic,
            collect_latents=self._collect,
            feature=self.latent_feature,
        )
        self.last_results = results
        self._last_eval_timestep = self.num_timesteps
        self._log(results)
        self._save_npz(results)
        if self.callback is not None:
            return self.callback.on_step()
        return True

    def _metrics(self, results: EvaluationResults) -> dict[str, float]:
        if not self.representation_metrics:
            return {}
        assert results.latents is not None and results.states is not None
        try:
            return representation_metrics(results.latents, results.states, self.max_metric_samples)
        except ValueError as error:  # e.g. non-finite latents of a diverged model
            warnings.warn(f"Representation metrics skipped: {error}", stacklevel=2)
            return {"rank_correlation": float("nan"), "order_distance": float("nan"), "linear_probe_r2": float("nan")}

    def _log(self, results: EvaluationResults) -> None:
        prefix = "eval/heldout"
        values = {
            "mean_reward": float(np.mean(results.returns)),
            "std_reward": float(np.std(results.returns)),
            "mean_discounted_reward": float(np.mean(results.discounted_returns)),
            "std_discounted_reward": float(np.std(results.discounted_returns)),
            "mean_ep_length": float(np.mean(results.lengths)),
        }
        self.last_metrics = self._metrics(results)
        values.update(self.last_metrics)
        for name, value in values.items():
            self.logger.record(f"{prefix}/{name}", value)
        if self.verbose >= 1:
            extra = "".join(f", {name}={value:.3f}" for name, value in self.last_metrics.items())
            print(
                f"Held-out eval num_timesteps={self.num_timesteps}, episode_reward={values['mean_reward']:.2f} "
                f"+/- {values['std_reward']:.2f}, discounted={values['mean_discounted_reward']:.2f}{extra}"
            )
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(self.num_timesteps)

    def _save_npz(self, results: EvaluationResults) -> None:
        self.evaluations_timesteps.append(self.num_timesteps)
        self.evaluations_results.append(results.returns)
        self.evaluations_discounted.append(results.discounted_returns)
        self.evaluations_length.append(results.lengths)
        if self.log_path is None:
            return
        np.savez(
            os.path.join(self.log_path, "heldout_evaluations.npz"),
            timesteps=np.asarray(self.evaluations_timesteps),
            results=np.asarray(self.evaluations_results),
            discounted_results=np.asarray(self.evaluations_discounted),
            ep_lengths=np.asarray(self.evaluations_length),
        )


class OpenLoopErrorCallback(BaseCallback):
    """
    Every ``eval_freq`` steps (once learning has started), log the world model's open-loop prediction error on
    windows of the replay buffer (:func:`~sb3_dbd.open_loop.open_loop_error`), averaged over the horizon:

    - ``model/open_loop_reward_error``: mean ``|r̂ − r|`` of the prior rolled forward under the recorded actions,
    - ``model/filtered_reward_error``: the same for the posterior (every observation seen),
    - ``model/reward_spread``: mean ``|r − median(r)|``, the error of the best constant prediction (the median reward),
    - ``model/open_loop_latent_error``: distance of the prior mean from the posterior mean at the last step,
      relative to the distance between random states (about 1 or more: imagination has lost track of the state).

    :param eval_freq: Agent steps (calls of the callback) between two measurements.
    :param n_windows: Sequences drawn from the replay buffer per measurement.
    :param context: Observations filtered before each open-loop rollout.
    :param horizon: Open-loop steps (default: the model's ``imagination_horizon``).

    The measurement leaves the global random state as it was, so training goes on exactly as without the callback.
    """

    def __init__(
        self, eval_freq: int = 10_000, n_windows: int = 64, context: int = 5, horizon: int | None = None, verbose: int = 0
    ):
        super().__init__(verbose)
        if eval_freq < 1:
            raise ValueError(f"eval_freq must be at least 1, got {eval_freq}")
        self.eval_freq = eval_freq
        self.n_windows = n_windows
        self.context = context
        self.horizon = horizon

    def _init_callback(self) -> None:
        if not hasattr(self.model, "world_model"):
            raise TypeError(f"OpenLoopErrorCallback needs a DBD or Dreamer model, got {type(self.model).__name__}")

    def _on_step(self) -> bool:
        if self.n_calls % self.eval_freq == 0 and self.num_timesteps > self.model.learning_starts:
            errors = open_loop_error(self.model, self.n_windows, self.context, self.horizon)
            for name, value in errors.summary().items():
                self.logger.record(f"model/{name}", value)
        return True


class ProgressCSVCallback(BaseCallback):
    """
    Add a CSV output (``progress.csv``, SB3's CSV logger format) to the model's logger for the duration of
    training, whatever the logger was configured with (rl_zoo3 configures stdout and TensorBoard only).

    :param log_dir: Folder of ``progress.csv``.
    :param filename: File name.
    """

    def __init__(self, log_dir: str, filename: str = "progress.csv", verbose: int = 0):
        super().__init__(verbose)
        self.log_dir = log_dir
        self.filename = filename
        self._output: CSVOutputFormat | None = None

    def _init_callback(self) -> None:
        path = os.path.abspath(os.path.join(self.log_dir, self.filename))
        for output in self.model.logger.output_formats:
            if isinstance(output, CSVOutputFormat) and os.path.abspath(output.file.name) == path:
                return  # the logger already writes this file
        os.makedirs(self.log_dir, exist_ok=True)
        self._output = CSVOutputFormat(path)
        self.model.logger.output_formats.append(self._output)

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        if self._output is not None:
            self.model.logger.output_formats.remove(self._output)
            self._output.close()
            self._output = None


_MODEL_CHECKPOINT = re.compile(r"^(?P<prefix>.+)_(?P<steps>\d+)_steps\.zip$")


def checkpoint_buffer_path(model_path: str | os.PathLike) -> pathlib.Path | None:
    """
    The replay-buffer file of a model checkpoint named as SB3's ``CheckpointCallback`` names them:
    ``<prefix>_replay_buffer_<N>_steps.pkl`` for ``<prefix>_<N>_steps.zip``.

    :param model_path: The model checkpoint.
    :return: The buffer's path (which may not exist), or ``None`` if ``model_path`` is not named like a checkpoint.
    """
    path = pathlib.Path(model_path)
    match = _MODEL_CHECKPOINT.match(path.name)
    if match is None or match["prefix"].endswith(("_replay_buffer", "_vecnormalize")):
        return None
    return path.with_name(f"{match['prefix']}_replay_buffer_{match['steps']}_steps.pkl")


def _checkpoints(folder: str | os.PathLike, name_prefix: str) -> list[tuple[int, pathlib.Path]]:
    """``(steps, model path)`` of the model checkpoints ``<name_prefix>_<N>_steps.zip`` in ``folder``, oldest first."""
    pattern = re.compile(rf"^{re.escape(name_prefix)}_(\d+)_steps\.zip$")
    found = []
    for path in pathlib.Path(folder).glob(f"{name_prefix}_*_steps.zip"):
        match = pattern.match(path.name)
        if match is not None:
            found.append((int(match[1]), path))
    return sorted(found)


def latest_checkpoint(folder: str | os.PathLike, name_prefix: str = "rl_model") -> tuple[pathlib.Path, pathlib.Path] | None:
    """
    The pair to resume from: the newest model checkpoint in ``folder`` whose replay buffer is there too.

    With :class:`CheckpointWithBufferCallback` that is the newest model file: its buffer was written before it.

    :param folder: The checkpoint folder.
    :param name_prefix: The checkpoints' ``name_prefix``.
    :return: ``(model path, buffer path)``, or ``None`` if no complete pair is there.
    """
    for _, model_path in reversed(_checkpoints(folder, name_prefix)):
        buffer_path = checkpoint_buffer_path(model_path)
        if buffer_path is not None and buffer_path.exists():
            return model_path, buffer_path
    return None


class CheckpointWithBufferCallback(CheckpointCallback):
    """
    SB3's :class:`~stable_baselines3.common.callbacks.CheckpointCallback` that saves the replay buffer with every
    model checkpoint, under the same names, in an order that a kill cannot break: the buffer (and the
    ``VecNormalize`` statistics) first, the model last. Each file is written atomically, so every model file has a
    complete buffer of the same step beside it; a kill during a save loses at most that checkpoint, and the newest
    model file is the pair to resume from (:func:`latest_checkpoint`). SB3's own callback saves the model first, and a
    kill before its buffer is written leaves the newest model without one. When training starts, the temporary files
    that killed saves of its files left in ``save_path`` are removed (only those whose process is gone).

    rl_zoo3 uses it for ``--save-freq N --save-replay-buffer`` (:mod:`sb3_dbd.zoo`).

    :param save_freq: Save every ``save_freq`` calls of the callback (``env.step()`` calls: ``n_envs`` steps each).
    :param save_path: The checkpoint folder.
    :param name_prefix: Prefix of the file names.
    :param save_vecnormalize: Save the ``VecNormalize`` statistics too.
    :param keep_last: Keep only the newest ``keep_last`` checkpoints (each pair is removed after a newer one is
        complete); ``None`` keeps all. A buffer checkpoint is as large as the data stored, so this bounds the disk used.
    :param verbose: 2 prints each file saved.
    """

    def __init__(
        self,
        save_freq: int,
        save_path: str,
        name_prefix: str = "rl_model",
        save_vecnormalize: bool = False,
        keep_last: int | None = None,
        verbose: int = 0,
    ):
        if keep_last is not None and keep_last < 1:
            raise ValueError(f"keep_last must be >= 1 or None (keep all), got {keep_last}")
        super().__init__(save_freq, save_path, name_prefix, True, save_vecnormalize, verbose)
        self.keep_last = keep_last

    def _init_callback(self) -> None:
        super()._init_callback()
        # Saves killed in an earlier run left temporaries that no later save reaches (each checkpoint has a new name).
        removed = remove_stale_temporaries_in(self.save_path, prefix=f"{self.name_prefix}_")
        if removed and self.verbose >= 1:
            print(f"Removed the temporary files of killed checkpoint saves: {', '.join(path.name for path in removed)}")

    def _on_step(self) -> bool:
        if self.n_calls % self.save_freq == 0:
            self.save_checkpoint()
        return True

    def save_checkpoint(self) -> pathlib.Path:
        """
        Write the buffer, the ``VecNormalize`` statistics and then the model for the current step.

        :return: The model's path.
        """
        files = []
        if getattr(self.model, "replay_buffer", None) is not None:
            files.append(self._checkpoint_path("replay_buffer_", extension="pkl"))
            self.model.save_replay_buffer(files[-1])  # type: ignore[attr-defined]
        vec_normalize = self.model.get_vec_normalize_env()
        if self.save_vecnormalize and vec_normalize is not None:
            files.append(self._checkpoint_path("vecnormalize_", extension="pkl"))
            vec_normalize.save(files[-1])
        model_path = pathlib.Path(self._checkpoint_path(extension="zip"))
        self.model.save(model_path)
        if self.verbose >= 2:
            print(f"Saved checkpoint {model_path} with {', '.join(files) or 'no replay buffer'}")
        if self.keep_last is not None:
            self._remove_old_checkpoints()
        return model_path

    def _remove_old_checkpoints(self) -> None:
        old = _checkpoints(self.save_path, self.name_prefix)[: -self.keep_last]
        for steps, model_path in old:
            model_path.unlink(missing_ok=True)  # the model first: a kill here leaves no model without its buffer
            for kind in ("replay_buffer_", "vecnormalize_"):
                pathlib.Path(self.save_path, f"{self.name_prefix}_{kind}{steps}_steps.pkl").unlink(missing_ok=True)
