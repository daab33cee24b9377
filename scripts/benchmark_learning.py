"""Learning checks on 2 CPU cores, reported as curves with honest numbers (not CI tests).

- ``pendulum``: ``MlpPolicy`` on ``Pendulum-v1`` for 10k steps, evaluated on 10 episodes every 2k steps, next to
  SB3's SAC with default settings measured in the same run (the model-free reference).
- ``cartpole-balance``: a small pixel config on ``sb3_dbd/cartpole-balance-video-train-v0``, evaluated on the
  held-out ``-video-test-`` distractors, next to a uniformly random policy measured in the same run (``--algos
  random``; ``--algos zero`` is the policy that always takes the centre action: on cartpole-balance the pole starts
  upright, and a cart that does not move keeps it up longer than random pushes do).
- ``cartpole-swingup``: the paper's task, ``sb3_dbd/cartpole-swingup-video-train-v0``, evaluated on the held-out
  ``-video-test-`` distractors (run it with a ``--zoo-config`` block and ``--env-kwargs "{'action_repeat': 8}"``).
- ``cartpole-balance-clean``: the same on the clean scene (``sb3_dbd/cartpole-balance-v0``, no distractors).
- ``cartpole-balance-state``: the same task and agent sizes on dm_control's state vector (cart position, pole angle
  cosine and sine, velocities: shimmy's ``dm_control/cartpole-balance-v0``, flattened) with ``MlpPolicy``, at the
  action repeat of ``--env-kwargs`` (default 8): whether the agent learns the control problem without pixels.
- ``cartpole-swingup-state``: ``sb3_dbd/cartpole-swingup-state-v0`` (the task's observation vector, ``MlpPolicy``)
  for 100k frames at the action repeat of the blocks (8: 12,500 agent steps), evaluated on 10 episodes of a separately
  seeded env every 10k frames (1,250 agent steps). DBD and ``reward-only`` take their keyword arguments from the id's
  block of ``zoo_configs/dbd_cpu.yml``, Dreamer from ``zoo_configs/dreamer_cpu.yml``; ``sac`` is SB3's SAC at its
  defaults, the model-free peer measured in the same run.
- ``cartpole-swingup_sparse-state`` and ``cartpole-swingup_sparse-state-noise32``: the same protocol on the sparse
  swing-up (reward 1 only with the pole within about 6° of upright and the cart within 0.25 of the centre, else 0),
  without and with 32 dimensions of Gaussian noise appended to the observation
  (``sb3_dbd/cartpole-swingup_sparse-state-noise32-v0``), each with its blocks and its
  ``docs/results/<task>/summary.json``.
- ``cartpole-swingup-ar8``: the paper's task from pixels, ``sb3_dbd/cartpole-swingup-video-train-v0`` at action repeat
  8 for 100k frames (12,500 agent steps), evaluated on the held-out ``-video-test-`` videos every 10k frames, with the
  pixel blocks of ``zoo_configs/dbd_cpu.yml`` and ``dreamer_cpu.yml`` on the state blocks' schedule (:data:`AR8_SCHEDULE`:
  Dreamer v1's 100 updates per 1,000 frames); its summary goes to ``docs/results/cartpole-swingup-ar8/summary.json``.
- ``cartpole-swingup-pixels``: clean pixels, ``sb3_dbd/cartpole-swingup-v0`` at action repeat 8 for 100k frames,
  evaluated every 10k frames, on the CPU pixel blocks as they are; ``sac`` is SB3's ``SAC("CnnPolicy", ...)``.
- ``cartpole-swingup-video-300k``: ``-video-train-v0`` at action repeat 8 for 300k frames, scored on
  ``-video-test-v0`` every 50k frames, on the CPU pixel blocks with a buffer of every transition of the run.
- ``cartpole-balance-pixels``: the README's main job, ``sb3_dbd/cartpole-balance-video-train-v0`` on its CPU pixel
  blocks (100k frames at action repeat 8), scored on ``-video-test-v0`` every 10k frames (``--algos zero`` is the cart
  that never moves, ``random`` the uniform policy).

Algos: ``dbd``, ``reward-only`` (DBD with ``bisim_coef=0``, everything else as DBD's), ``dreamer``, ``sac`` (SB3's
SAC at its defaults, with its replay buffer sized to the run: every transition, not SB3's default million, which would
not fit in memory for pixels), and the policies that do not learn, ``random`` and ``zero`` (evaluated once, at step 0).

Each run (an algo and a seed) writes ``curve.csv`` under ``--out/<task>/<algo><tag>/seed<N>/`` and prints a summary
line. Columns: steps, wall-clock seconds (not counting the evaluation of the sampling policy), mean and std of the
return of the deterministic policy, the fraction of its actions at a bound of the action space, and mean and std of
the return of the sampling policy (the one the actor is trained as), and for DBD/Dreamer ``probe_r2``: the held-out R²
of a linear map from the model state ``[h, s]`` to the true state over the deterministic evaluation (the observation
itself for vector observations; for the pixel tasks the physical state ``[qpos, qvel]`` the env reports in
``info["state"]``), with ``probe_r2_per_dim``, the R² of each state dimension (``;``-separated; for the pixel cartpole
tasks: cart position, pole angle, cart velocity, pole angular velocity).
For DBD/Dreamer also the world model's open-loop error on 256 replayed windows (``sb3_dbd.open_loop``), averaged over
the imagination horizon: ``open_loop_reward_error`` (prior rolled forward under the recorded actions),
``filtered_reward_error`` (posterior), ``reward_spread`` (error of the best constant prediction, the median reward),
and ``open_loop_latent_error`` (distance of the prior from the posterior after the last step, relative to random
pairs), ``latent_signal_to_noise`` (distance between the posterior means of random pairs over the noise of a sample),
the unweighted world-model losses on 8 fresh batches of the replay buffer (``reward_loss``, ``kl_loss``,
``bisim_loss``, ``self_prediction_loss``), and whether the prior trains, as ``DBD.train`` logged them, averaged over
the ``train()`` calls since the previous evaluation (empty before the first): ``kl_below_floor`` (the fraction of
updates whose KL sat under ``kl_free_nats``, so that the prior got no gradient) and ``prior_grad_norm`` (the gradient
norm of the prior network); ``open_loop_reward_error_5`` and ``_15`` (the open-loop reward error over steps 1…k
divided by the reward spread: 1 or more is chance, NaN where no replayed reward differs from the median); and the
critic on the deterministic evaluation's real states, ``critic_value`` against ``return_that_followed`` (the
discounted return to the episode's end, over the first half of each episode) with their ``value_return_correlation``.
The trained DBD/Dreamer model is saved next to the curve (``model.zip``).

``--seeds S [S ...]`` runs every algo with each seed (``--seed S`` is the same option). ``--jobs N`` runs N of the
(algo, seed) runs at a time, each as a process of this script with one torch thread, niced by 10 (``--nice``), its
output in ``log.txt`` beside its curve (two runs side by side on a 2-core machine); ``--jobs 1`` runs them one after
the other in this process. Runs go seed by seed (every algo with the first seed, then with the next), so a grid
stopped part-way has the same seeds for every algo; the same command with ``--resume`` keeps the runs whose curve holds
every evaluation, makes the others and writes the summary of them all.

When every run has finished, the command writes a summary (``--summary PATH``; default
``docs/results/<task>/summary.json`` for the cartpole-swingup state tasks and ``cartpole-swingup-ar8``,
``--out/<task>/summary.json`` for the others) and the figure of its curves, ``curves.png`` beside it
(``scripts/plot_learning.py --summary`` draws it again). The summary holds ``task``, ``env_id``, ``eval_env_id``,
``policy``, ``frames`` (agent steps × action repeat of one run), ``action_repeat``, ``steps``, ``eval_freq`` (agent
steps), ``eval_episodes``, ``seeds``, ``env_kwargs``, ``hyperparams`` (``--hyperparams``), and per algo (keyed
``<algo><tag>``): ``class``, ``zoo_config`` (the YAML file of its keyword arguments; null for the task's built-in
ones, SAC and the policies that do not learn), ``overrides`` (what was set over them: the task's schedule,
``--hyperparams``, the algo's own), ``returns`` (per seed, in the order of ``seeds``: the mean return of the
deterministic policy at the seed's last evaluation), ``seconds`` (per seed: the training wall-clock at that
evaluation) and ``curve``: ``frames`` and ``steps`` of the evaluations every seed made, ``returns`` (per seed, the
mean return at each of them) and ``mean`` (their mean over the seeds at each), ``return_mean`` and ``return_std``
(over seeds, the sample standard deviation) and, with rliable installed (the ``report`` extra), ``iqm`` and
``iqm_ci95`` (the interquartile mean of the seeds' returns and its stratified-bootstrap 95% interval,
:mod:`rliable_scores`); then ``command``, ``commit``
(``+changes`` when the work tree differed from it), ``machine`` (CPU, runs at a time, torch threads, load average at
the start), ``started`` and ``finished`` (UTC). A run that fails leaves its log and stops the command before the
summary (exit status 1).

Usage::

    python scripts/benchmark_learning.py pendulum --algos dbd sac
    python scripts/benchmark_learning.py cartpole-balance --algos dbd random --steps 30000
    python scripts/benchmark_learning.py cartpole-balance-state --algos dbd random
    python scripts/benchmark_learning.py pendulum --algos dbd --zoo-config zoo_configs/dbd_cpu.yml  # a YAML block
    python scripts/benchmark_learning.py cartpole-swingup-state --algos dbd reward-only dreamer sac --seeds 0 1 2 --jobs 2

``--zoo-config FILE`` takes the DBD/Dreamer keyword arguments (and ``policy``, ``frame_stack``, ``n_timesteps``,
``env_kwargs``) from the block of the task's training env id in an rl-zoo YAML file, in place of the task's built-in
ones (for ``cartpole-swingup-state``, in place of both CPU configs); ``--hyperparams``, ``--frame-stack``, ``--steps``
and ``--env-kwargs`` still override them. The env, its keyword arguments, the policy and the number of steps are those
of the DBD block (or of ``--zoo-config``'s) for every algo of a command, SAC and the baseline policies included; a
block of another algo that differs from it in them is an error.
"""

from __future__ import annotations

import argparse
import ast
import csv
import datetime
import inspect
import json
import os
import pathlib
import shlex
import shutil
import subprocess
import sys
import time
from collections import defaultdict
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th
from gymnasium.envs.registration import load_env_creator
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack
from torch import nn

import sb3_dbd  # noqa: F401  (registers the pixel env ids)
from sb3_dbd import DBD, Dreamer
from sb3_dbd.metrics import linear_probe_r2
from sb3_dbd.zoo_keys import ZOO_KEYS
from sb3_dbd.losses import symexp
from sb3_dbd.open_loop import open_loop_error, preserved_random_state

# Modules beside this script (scripts/ is on the path when it runs)
import rliable_scores
from benchmark_timing import cpu_description, git_commit, load_average
from plot_learning import CURVE_FILE, plot_summary, read_curve

# The keys of OpenLoopError.summary().
OPEN_LOOP_COLUMNS = (
    "open_loop_reward_error",
    "filtered_reward_error",
    "reward_spread",
    "open_loop_latent_error",
    "latent_signal_to_noise",
)
BASELINE_POLICIES = ("random", "zero")
LOSS_COLUMNS = (
    "reward_loss",
    "kl_loss",
    "bisim_loss",
    "self_prediction_loss",
)
# What DBD.train() logs of the prior (train/<name>), averaged over the train() calls between two evaluations.
TRAIN_COLUMNS = ("kl_below_floor", "prior_grad_norm")
# The open-loop reward error over steps 1…k relative to the reward spread (OpenLoopError.relative_reward_error).
RELATIVE_OPEN_LOOP_STEPS = (5, 15)
RELATIVE_OPEN_LOOP_COLUMNS = tuple(f"open_loop_reward_error_{k}" for k in RELATIVE_OPEN_LOOP_STEPS)
# The critic at the evaluation's real states against the discounted return that followed (value_calibration).
VALUE_COLUMNS = ("critic_value", "return_that_followed", "value_return_correlation")
# Model-based algos: the class, and the keyword arguments that make the algo what it is (set over every other).
ALGORITHMS = {"dbd": (DBD, {}), "reward-only": (DBD, {"bisim_coef": 0.0}), "dreamer": (Dreamer, {})}
ALGOS = (*ALGORITHMS, "sac", *BASELINE_POLICIES)
# The keys of a zoo block that every algo of one command shares.
SHARED_KEYS = ("n_timesteps", "policy", "frame_stack", "env_kwargs")
DEFAULT_EVAL_FREQ = 2000  # agent steps, for the tasks that set no evaluation frequency in frames
RUN_NICENESS = 10  # added to the niceness of each run of --jobs N > 1, unless --nice says otherwise
RUN_LOG = "log.txt"
CHECKPOINT_FOLDER = "checkpoint"
DEFAULT_CHECKPOINT_EVERY = 2  # evaluations between a run's checkpoints
ROOT = pathlib.Path(__file__).resolve().parents[1]
DBD_CPU_CONFIG = ROOT / "zoo_configs" / "dbd_cpu.yml"
DREAMER_CPU_CONFIG = ROOT / "zoo_configs" / "dreamer_cpu.yml"

PENDULUM_KWARGS = dict(
    learning_starts=1000,
    batch_size=32,
    sequence_length=32,
    train_freq=200,
    gradient_steps=100,
    imagination_horizon=15,
    buffer_size=100_000,
    policy_kwargs=dict(deter_size=128, stoch_size=16, rssm_hidden_size=128, hidden_size=128),
)
CARTPOLE_KWARGS = dict(
    learning_starts=2500,
    batch_size=16,
    sequence_length=32,
    train_freq=500,
    gradient_steps=50,
    imagination_horizon=10,
    buffer_size=100_000,
    policy_kwargs=dict(deter_size=64, stoch_size=16, rssm_hidden_size=64, hidden_size=64, cnn_depth=8),
)
STATE_ENV_ID = "benchmark/cartpole-balance-state-v0"


def zoo_block(path: pathlib.Path, env_id: str) -> tuple[dict, dict]:
    """
    ``env_id``'s block of an rl-zoo YAML file, split into the algorithm's keyword arguments (``policy_kwargs``
    evaluated as rl_zoo3 does, with ``nn`` in scope) and the keys rl_zoo3 consumes itself
    (:data:`sb3_dbd.zoo_keys.ZOO_KEYS`, e.g. ``n_timesteps``, ``policy``, ``frame_stack``).

    :raises ValueError: If the file cannot be read as YAML or has no block for ``env_id``.
    """
    import yaml  # the zoo extra's PyYAML; only this option needs it

    try:
        blocks = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise ValueError(f"{path}: not a readable YAML file ({error})") from error
    if not isinstance(blocks, dict) or not isinstance(blocks.get(env_id), dict):
        known = ", ".join(sorted(map(str, blocks))) if isinstance(blocks, dict) else "none"
        raise ValueError(f"{path}: no block for {env_id!r} (blocks: {known})")
    kwargs = {key: value for key, value in blocks[env_id].items() if key not in ZOO_KEYS}
    experiment = {key: value for key, value in blocks[env_id].items() if key in ZOO_KEYS}
    if isinstance(kwargs.get("policy_kwargs"), str):
        kwargs["policy_kwargs"] = eval(kwargs["policy_kwargs"], {"__builtins__": {"dict": dict}, "nn": nn})
    return kwargs, experiment


class ActionRepeat(gym.Wrapper):
    """Apply each action ``action_repeat`` times, summing the rewards; stops early when the episode ends."""

    def __init__(self, env: gym.Env, action_repeat: int):
        super().__init__(env)
        self.action_repeat = action_repeat

    def step(self, action):
        total = 0.0
        for _ in range(self.action_repeat):
            observation, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            if terminated or truncated:
                break
        return observation, total, terminated, truncated, info


def make_state_cartpole(action_repeat: int = 8, render_mode: str | None = None) -> gym.Env:
    """dm_control cartpole-balance on its flattened state observation, with action repeat."""
    import shimmy  # noqa: F401  (registers dm_control/... ids; imported after sb3_dbd has chosen MUJOCO_GL)

    env = gym.make("dm_control/cartpole-balance-v0", render_mode=render_mode)
    return ActionRepeat(gym.wrappers.FlattenObservation(env), action_repeat)


gym.register(STATE_ENV_ID, entry_point=make_state_cartpole)

CARTPOLE_PIXELS = dict(policy="CnnPolicy", steps=30_000, kwargs=CARTPOLE_KWARGS)
#: The pixel blocks' schedule moved to action repeat 8, as the state blocks have it: every transition of 100k frames
#: kept, 5,000 frames of random actions, then 100 updates every 1,000 frames (Dreamer v1's ratio).
AR8_SCHEDULE = dict(buffer_size=12_500, learning_starts=625, train_freq=125, gradient_steps=100)


def frames_task(name: str, train_env: str, eval_env: str, policy: str, **extra) -> dict:
    """
    :return: A task of 100k frames evaluated every 10k frames, each model-based algo on its CPU block (DBD's for
        ``reward-only``), its summary in ``docs/results/<name>/summary.json``; ``extra`` (e.g. ``env_kwargs``,
        ``schedule``) added.
    """
    return dict(
        train_env=train_env,
        eval_env=eval_env,
        policy=policy,
        frames=100_000,
        eval_frames=10_000,
        zoo_configs={"dbd": DBD_CPU_CONFIG, "reward-only": DBD_CPU_CONFIG, "dreamer": DREAMER_CPU_CONFIG},
        summary=ROOT / "docs" / "results" / name / "summary.json",
        **extra,
    )


TASKS = {
    "pendulum": dict(
        train_env="Pendulum-v1", eval_env="Pendulum-v1", policy="MlpPolicy", steps=10_000, kwargs=PENDULUM_KWARGS
    ),
    "cartpole-balance": dict(
        CARTPOLE_PIXELS,
        train_env="sb3_dbd/cartpole-balance-video-train-v0",
        eval_env="sb3_dbd/cartpole-balance-video-test-v0",
    ),
    "cartpole-swingup": dict(
        CARTPOLE_PIXELS,
        train_env="sb3_dbd/cartpole-swingup-video-train-v0",
        eval_env="sb3_dbd/cartpole-swingup-video-test-v0",
    ),
    "cartpole-balance-clean": dict(
        CARTPOLE_PIXELS, train_env="sb3_dbd/cartpole-balance-v0", eval_env="sb3_dbd/cartpole-balance-v0"
    ),
    "cartpole-balance-state": dict(
        train_env=STATE_ENV_ID, eval_env=STATE_ENV_ID, policy="MlpPolicy", steps=25_000, kwargs=CARTPOLE_KWARGS
    ),
    # A budget in frames (agent steps at the action repeat of the DBD block's env_kwargs), each algo's own block.
    **{
        task: frames_task(task, f"sb3_dbd/{task}-v0", f"sb3_dbd/{task}-v0", "MlpPolicy")
        for task in ("cartpole-swingup-state", "cartpole-swingup_sparse-state", "cartpole-swingup_sparse-state-noise32")
    },
    # Clean pixels at action repeat 8, on the CPU pixel blocks as they are (the pixel world-model study's setting).
    "cartpole-swingup-pixels": frames_task(
        "cartpole-swingup-pixels", "sb3_dbd/cartpole-swingup-v0", "sb3_dbd/cartpole-swingup-v0", "CnnPolicy"
    ),
    # The paper's task for 300k frames behind held-out videos, evaluated every 50k frames.
    "cartpole-swingup-video-300k": dict(
        frames_task(
            "cartpole-swingup-video-300k",
            "sb3_dbd/cartpole-swingup-video-train-v0",
            "sb3_dbd/cartpole-swingup-video-test-v0",
            "CnnPolicy",
            schedule={"buffer_size": 37_500},
        ),
        frames=300_000,
        eval_frames=50_000,
    ),
    # The README's main job: distracted cartpole-balance on its CPU pixel blocks (100k frames), scored on held-out videos.
    "cartpole-balance-pixels": frames_task(
        "cartpole-balance-pixels",
        "sb3_dbd/cartpole-balance-video-train-v0",
        "sb3_dbd/cartpole-balance-video-test-v0",
        "CnnPolicy",
    ),
    # The paper's task at action repeat 8: each algo's pixel block on the schedule above.
    "cartpole-swingup-ar8": frames_task(
        "cartpole-swingup-ar8",
        "sb3_dbd/cartpole-swingup-video-train-v0",
        "sb3_dbd/cartpole-swingup-video-test-v0",
        "CnnPolicy",
        env_kwargs={"action_repeat": 8},
        schedule=AR8_SCHEDULE,
    ),
}


def fraction_at_bound(scaled_actions: np.ndarray) -> float:
    """:return: Fraction of the entries of actions scaled to ``[-1, 1]`` that lie at a bound (``|a| > 0.99``)."""
    return float(np.mean(np.abs(scaled_actions) > 0.99))


def value_calibration(values: list[float], rewards: list[float], dones: list[bool], gamma: float) -> dict[str, float]:
    """
    The critic's values at the states of evaluation episodes against the discounted return that followed each,
    ``G_t = Σ_k γ^k r_{t+k}`` to the episode's end, over the first half of every episode (where the truncation at its end
    weighs at most ``γ^(T/2)``).

    :param values: the critic's value of the model state after each observation, one per step
    :param rewards: the reward of each step's action
    :param dones: whether the episode ended with that step
    :param gamma: the discount
    :return: ``critic_value`` and ``return_that_followed`` (their means) and ``value_return_correlation`` (Pearson's r;
        NaN without two distinct values), all NaN without a finished episode
    """
    if not (len(values) == len(rewards) == len(dones)):
        raise ValueError(f"one value, reward and done per step: got {len(values)}, {len(rewards)} and {len(dones)}")
    kept_values, kept_returns, start = [], [], 0
    for end in np.flatnonzero(dones):
        following, returns = 0.0, []
        for reward in reversed(rewards[start : end + 1]):
            following = reward + gamma * following
            returns.append(following)
        half = (end + 1 - start) // 2
        kept_values += values[start : start + half]
        kept_returns += returns[::-1][:half]
        start = end + 1
    if not kept_values:
        return dict.fromkeys(VALUE_COLUMNS, np.nan)
    value_array, return_array = np.asarray(kept_values), np.asarray(kept_returns)
    distinct = value_array.std() > 0 and return_array.std() > 0
    return dict(
        critic_value=float(value_array.mean()),
        return_that_followed=float(return_array.mean()),
        value_return_correlation=float(np.corrcoef(value_array, return_array)[0, 1]) if distinct else np.nan,
    )


def probe_scores(latents: list[np.ndarray], states: list[np.ndarray]) -> tuple[float, list[float]]:
    """:return: the linear probe's held-out R² over all state dimensions and for each one (NaN without samples)."""
    if len(latents) < 3:
        return np.nan, []
    latent_array, state_array = np.stack(latents), np.stack(states)
    per_dim = [linear_probe_r2(latent_array, state_array[:, [d]]) for d in range(state_array.shape[1])]
    return linear_probe_r2(latent_array, state_array), per_dim


class RunCheckpoint:
    """
    A run's checkpoint in ``folder``: the model, its replay buffer, the curve so far and the seconds so far, saved every
    ``every`` evaluations, so that a stopped run goes on from its last checkpoint instead of starting over.

    The files of a checkpoint carry its step in their names and ``checkpoint.json``, written last and atomically, names
    the step of the last complete one: a run killed while saving leaves the previous checkpoint whole.
    """

    MARKER = "checkpoint.json"

    def __init__(self, folder: pathlib.Path, every: int):
        self.folder, self.every = folder, every
        self.saved_rows = len(self.read()["rows"]) if self.exists() else 0

    def exists(self) -> bool:
        return (self.folder / self.MARKER).is_file()

    def due(self, n_rows: int) -> bool:
        """Whether ``every`` evaluations were made since the last save."""
        return n_rows - self.saved_rows >= self.every

    def paths(self, steps: int) -> dict[str, pathlib.Path]:
        return {
            name: self.folder / f"{name}_{steps}{suffix}" for name, suffix in (("model", ".zip"), ("replay_buffer", ".pkl"))
        }

    def save(self, model, rows: list[dict], seconds: float) -> None:
        """Save ``model`` with its buffer, ``rows`` and ``seconds`` as the checkpoint at ``model.num_timesteps``."""
        self.folder.mkdir(parents=True, exist_ok=True)
        steps = model.num_timesteps
        paths = self.paths(steps)
        model.save(paths["model"])
        model.save_replay_buffer(paths["replay_buffer"])
        marker = {"steps": steps, "seconds": seconds, "n_updates": getattr(model, "_n_updates", None), "rows": rows}
        temporary = self.folder / f".{self.MARKER}.{os.getpid()}.tmp"
        temporary.write_text(json.dumps(marker, indent=1, default=float) + "\n")
        os.replace(temporary, self.folder / self.MARKER)
        for old in self.folder.glob("*_*.*"):
            if old not in paths.values() and old.name.split("_")[-1].split(".")[0].isdigit():
                old.unlink()  # the previous checkpoint's files
        self.saved_rows = len(rows)

    def read(self) -> dict:
        """:return: ``steps``, ``seconds``, ``n_updates`` and ``rows`` of the last complete checkpoint."""
        return json.loads((self.folder / self.MARKER).read_text())

    def load(self, model_class, env, **kwargs):
        """:return: The checkpoint's model, with ``env`` and its replay buffer, and the checkpoint's :meth:`read`."""
        state = self.read()
        paths = self.paths(state["steps"])
        model = model_class.load(paths["model"], env=env, **kwargs)
        model.load_replay_buffer(paths["replay_buffer"])
        return model, state

    def remove(self) -> None:
        """Remove the checkpoint (the run finished)."""
        shutil.rmtree(self.folder, ignore_errors=True)


class CurveCallback(BaseCallback):
    """
    Evaluate every ``eval_freq`` steps and append a row to ``rows``, with the fraction of evaluation actions at the
    bounds of the action space (``saturated``): a policy that collapsed onto one extreme action shows 1.0, and for
    DBD/Dreamer the means of :data:`TRAIN_COLUMNS` over the ``train()`` calls since the previous evaluation.
    """

    def __init__(
        self,
        eval_env,
        eval_freq: int,
        n_eval_episodes: int,
        rows: list[dict],
        checkpoint: RunCheckpoint | None = None,
        seconds: float = 0.0,
    ):
        super().__init__()
        self.eval_env, self.eval_freq, self.n_eval_episodes, self.rows = eval_env, eval_freq, n_eval_episodes, rows
        self.checkpoint = checkpoint
        self.start = time.perf_counter() - seconds  # a resumed run's clock goes on from its checkpoint's
        self.probe_latents = False
        self.probe_observations = False
        self.train_values: dict[str, list[float]] = defaultdict(list)
        self.seen_updates = 0

    def _init_callback(self) -> None:
        # Probe the model state of DBD/Dreamer: against the observation where it is a vector, else against the
        # physical state the pixel envs report in info["state"].
        self.probe_latents = isinstance(self.model, DBD)
        self.probe_observations = len(self.eval_env.observation_space.shape) == 1
        self.seen_updates = getattr(self.model, "_n_updates", 0)

    def _on_rollout_start(self) -> None:
        # After the train() that follows an evaluation's rollout: a checkpoint here resumes with the same updates.
        if self.checkpoint is not None and self.checkpoint.due(len(self.rows)):
            now = time.perf_counter()
            self.checkpoint.save(self.model, self.rows, now - self.start)
            self.start += time.perf_counter() - now  # saving is kept out of the wall-clock, as evaluating is
        # A rollout starts right after train(): its means are still in the logger (it dumps during rollouts).
        if not self.probe_latents or self.model._n_updates == self.seen_updates:
            return
        self.seen_updates = self.model._n_updates
        logged = self.model.logger.name_to_value
        for name in TRAIN_COLUMNS:
            if f"train/{name}" in logged:
                self.train_values[name].append(float(logged[f"train/{name}"]))

    def _train_means(self) -> dict[str, float]:
        """:return: The mean of each of :data:`TRAIN_COLUMNS` since the last call (NaN without a train() call)."""
        means = {
            name: float(np.mean(self.train_values[name])) if self.train_values[name] else np.nan for name in TRAIN_COLUMNS
        }
        self.train_values.clear()
        return means

    def _on_step(self) -> bool:
        if self.num_timesteps % self.eval_freq == 0:
            at_bound: list[float] = []
            latents: list[np.ndarray] = []
            values: list[float] = []
            rewards: list[float] = []
            dones: list[bool] = []
            states: list[np.ndarray] = []
            # info["state"] belongs to the observation after the step; the posterior in `states` to the one before.
            state_before: np.ndarray | None = None

            def record_actions(locals_: dict, _globals: dict) -> None:
                nonlocal state_before
                at_bound.append(fraction_at_bound(self.model.policy.scale_action(np.asarray(locals_["actions"]))))
                if not (self.probe_latents and locals_["i"] == 0):  # once per step: the posterior after obs
                    return
                latent = np.concatenate([locals_["states"][0][0], locals_["states"][1][0]])
                values.append(self._critic_value(locals_["states"]))
                rewards.append(float(locals_["rewards"][0]))
                dones.append(bool(locals_["dones"][0]))
                if self.probe_observations:
                    latents.append(latent)
                    states.append(np.asarray(locals_["observations"][0], dtype=np.float64).ravel())
                    return
                if state_before is not None:
                    latents.append(latent)
                    states.append(state_before)
                info = locals_["infos"][0]
                # After a reset the new observation's state is not reported: skip that step.
                state_before = None if locals_["dones"][0] or "state" not in info else np.asarray(info["state"])

            mean, std = evaluate_policy(
                self.model, self.eval_env, self.n_eval_episodes, deterministic=True, callback=record_actions
            )
            now = time.perf_counter()
            seconds = now - self.start
            saturated = float(np.mean(at_bound))
            # How linearly the model state [h, s] encodes the true state, overall and per state dimension.
            probe, per_dim = probe_scores(latents, states)
            # The sampling policy too (the one the actor is trained as).
            stochastic_mean, stochastic_std = evaluate_policy(self.model, self.eval_env, self.n_eval_episodes)
            model_errors = {**self._open_loop_errors(), **self._model_losses(), **self._train_means()}
            model_errors.update(value_calibration(values, rewards, dones, self.model.gamma))
            self.start += time.perf_counter() - now  # the probe and this evaluation are kept out of the wall-clock
            self.rows.append(
                dict(
                    steps=self.num_timesteps,
                    seconds=seconds,
                    mean=mean,
                    std=std,
                    saturated=saturated,
                    stochastic_mean=stochastic_mean,
                    stochastic_std=stochastic_std,
                    probe_r2=probe,
                    probe_r2_per_dim=";".join(f"{r2:.3f}" for r2 in per_dim),
                    **model_errors,
                )
            )
            print(
                f"  {self.num_timesteps:>7} steps  {seconds:>7.0f} s  return {mean:8.1f} ± {std:.1f}"
                f"  actions at a bound {saturated:.0%}  stochastic {stochastic_mean:8.1f} ± {stochastic_std:.1f}"
                f"  probe R² {probe:.3f} ({' '.join(f'{r2:.2f}' for r2 in per_dim)})"
                f"  open-loop reward error {model_errors['open_loop_reward_error']:.2f}"
                f" (posterior {model_errors['filtered_reward_error']:.2f}, spread {model_errors['reward_spread']:.2f})"
                f"  latent signal/noise {model_errors['latent_signal_to_noise']:.2f}"
                f"  KL below its floor {model_errors['kl_below_floor']:.0%}"
                f" (prior grad norm {model_errors['prior_grad_norm']:.3g})",
                flush=True,
            )
        return True

    @th.no_grad()
    def _critic_value(self, state) -> float:
        """The critic's value of the first env's model state ``(h, s, a_prev)`` as ``predict`` returns it."""
        deter, stoch = (th.as_tensor(part[:1], device=self.model.device) for part in state[:2])
        output = self.model.critic(th.cat([stoch, deter], dim=-1)).squeeze(-1).float()
        return float(symexp(output) if self.model.symlog_values else output)

    def _model_losses(self, n_batches: int = 8) -> dict[str, float]:
        if not isinstance(self.model, DBD) or self.num_timesteps <= self.model.learning_starts:
            return dict.fromkeys(LOSS_COLUMNS, np.nan)
        totals = dict.fromkeys(LOSS_COLUMNS, 0.0)
        with preserved_random_state(self.model.device), th.no_grad():
            for _ in range(n_batches):
                losses, _ = self.model._world_model_losses(self.model.replay_buffer.sample(self.model.batch_size))
                for name in LOSS_COLUMNS:
                    totals[name] += float(losses[name]) / n_batches if name in losses else np.nan
        return totals

    def _open_loop_errors(self) -> dict[str, float]:
        if not isinstance(self.model, DBD) or self.num_timesteps <= self.model.learning_starts:
            return dict.fromkeys(OPEN_LOOP_COLUMNS + RELATIVE_OPEN_LOOP_COLUMNS, np.nan)
        errors = open_loop_error(self.model, n_windows=256)
        longest = max(RELATIVE_OPEN_LOOP_STEPS)
        # The same windows and samples (open_loop_error restores the random state): roll out again only if the
        # imagination horizon is not the longest of RELATIVE_OPEN_LOOP_STEPS.
        horizon = errors if len(errors.open_loop_reward) == longest else open_loop_error(self.model, 256, horizon=longest)
        relative = {f"open_loop_reward_error_{k}": horizon.relative_reward_error(k) for k in RELATIVE_OPEN_LOOP_STEPS}
        return {**errors.summary(), **relative}


def baseline_policy_rows(eval_env, n_eval_episodes: int, policy: str, seed: int = 0) -> list[dict]:
    """
    Returns of a policy that does not learn: ``"random"`` (uniform actions) or ``"zero"`` (the centre of the action
    space at every step: on cartpole-balance, a cart that does not push the pole). Seed ``seed`` plays the episodes
    seeded ``seed * n_eval_episodes`` on, its actions sampled with ``seed``.
    """
    returns, at_bound = [], []
    low, high = eval_env.action_space.low, eval_env.action_space.high
    centre = ((low + high) / 2).astype(low.dtype)
    eval_env.action_space.seed(seed)
    for episode in range(n_eval_episodes):
        eval_env.reset(seed=seed * n_eval_episodes + episode)
        done, total = False, 0.0
        while not done:
            action = eval_env.action_space.sample() if policy == "random" else centre
            at_bound.append(fraction_at_bound(2.0 * (action - low) / (high - low) - 1.0))
            _, reward, terminated, truncated, _ = eval_env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    mean, std = float(np.mean(returns)), float(np.std(returns))
    saturated = float(np.mean(at_bound))
    return [
        dict(
            steps=0,
            seconds=0.0,
            mean=mean,
            std=std,
            saturated=saturated,
            stochastic_mean=mean,
            stochastic_std=std,
            probe_r2=np.nan,
            probe_r2_per_dim="",
            **dict.fromkeys(
                OPEN_LOOP_COLUMNS + RELATIVE_OPEN_LOOP_COLUMNS + LOSS_COLUMNS + TRAIN_COLUMNS + VALUE_COLUMNS, np.nan
            ),
        )
    ]


def algorithm(algo: str, kwargs: dict, hyperparams: dict) -> tuple[type[DBD], dict]:
    """
    :return: The class of a model-based ``algo`` (:data:`ALGORITHMS`) and its keyword arguments: ``kwargs`` (a block's
        or the task's), then ``hyperparams`` over them, then what makes the algo (``reward-only``: ``bisim_coef=0``).
    """
    algo_class, own = ALGORITHMS[algo]
    return algo_class, {**kwargs, **hyperparams, **own}


def run(
    task: dict,
    algo: str,
    steps: int,
    eval_freq: int,
    n_eval_episodes: int,
    seed: int,
    hyperparams: dict,
    env_kwargs: dict,
    save_path: pathlib.Path | None = None,
    frame_stack: int = 1,
    checkpoint: RunCheckpoint | None = None,
) -> list[dict]:
    """
    Train ``algo`` on ``task`` (its ``kwargs`` are the algo's) for ``steps`` agent steps; :return: the curve's rows.
    With ``checkpoint``, a run goes on from the checkpoint there (its steps, updates, buffer, curve and seconds), saves
    one every ``checkpoint.every`` evaluations, and removes it once finished.
    """
    rows: list[dict] = []
    if algo in BASELINE_POLICIES:
        return baseline_policy_rows(gym.make(task["eval_env"], **env_kwargs), n_eval_episodes, algo, seed)
    eval_env = make_vec_env(task["eval_env"], n_envs=1, seed=seed + 1000, env_kwargs=env_kwargs)
    train_env = gym.make(task["train_env"], render_mode="rgb_array", **env_kwargs)  # as SB3 makes an env from its id
    if frame_stack > 1:  # the last frames stacked on the channel axis, as rl_zoo3's frame_stack does
        eval_env = VecFrameStack(eval_env, frame_stack)
        monitored = Monitor(train_env)
        train_env = VecFrameStack(DummyVecEnv([lambda: monitored]), frame_stack)
    # SAC at SB3's defaults, but for a buffer of the run's transitions (a million pixel frames would not fit).
    algo_class, kwargs = (SAC, {"buffer_size": steps}) if algo == "sac" else algorithm(algo, task["kwargs"], hyperparams)
    seconds = 0.0
    if checkpoint is not None and checkpoint.exists():
        model, state = checkpoint.load(algo_class, train_env)
        rows.extend(state["rows"])
        seconds = state["seconds"]
        print(f"  resumed at {model.num_timesteps} steps from {checkpoint.folder} ({seconds:.0f} s so far)", flush=True)
    else:
        model = algo_class(task["policy"], train_env, seed=seed, **kwargs)
    callback = CurveCallback(eval_env, eval_freq, n_eval_episodes, rows, checkpoint, seconds)
    model.learn(steps - model.num_timesteps, callback=callback, reset_num_timesteps=model.num_timesteps == 0)
    if save_path is not None and algo != "sac":
        model.save(save_path)
    if checkpoint is not None:
        checkpoint.remove()
    return rows


def action_repeat(env_id: str, env_kwargs: dict) -> int:
    """
    :return: Frames per agent step of ``env_id`` made with ``env_kwargs``: their ``action_repeat``, else the one it is
        registered with, else its factory's default; 1 for an env that takes no ``action_repeat``.
    """
    spec = gym.spec(env_id)
    if "action_repeat" in {**spec.kwargs, **env_kwargs}:
        return int({**spec.kwargs, **env_kwargs}["action_repeat"])
    creator = load_env_creator(spec.entry_point) if isinstance(spec.entry_point, str) else spec.entry_point
    parameter = inspect.signature(creator).parameters.get("action_repeat")
    return 1 if parameter is None or parameter.default is inspect.Parameter.empty else int(parameter.default)


@dataclass
class Plan:
    """What the runs of one command take: shared by every algo, but for each model-based algo's keyword arguments."""

    task: dict
    steps: int
    eval_freq: int
    frame_stack: int
    env_kwargs: dict
    action_repeat: int
    algo_kwargs: dict[str, dict]
    zoo_configs: dict[str, pathlib.Path | None]

    def task_of(self, algo: str) -> dict:
        """:return: The task with ``algo``'s keyword arguments as its ``kwargs`` (for :func:`run`)."""
        return {**self.task, "kwargs": self.algo_kwargs.get(algo, {})}


def plan_runs(args: argparse.Namespace) -> Plan:
    """
    Resolve the settings of ``args``: ``--zoo-config``'s block or the task's own blocks, then the command line.

    :raises ValueError: If a block cannot be read, two algos' blocks disagree on :data:`SHARED_KEYS`, or the run
        would make no evaluation.
    """
    task = TASKS[args.task]
    own_configs = task.get("zoo_configs", {})
    reference = args.zoo_config or own_configs.get("dbd")
    experiment = zoo_block(reference, task["train_env"])[1] if reference is not None else {}
    algo_kwargs: dict[str, dict] = {}
    zoo_configs: dict[str, pathlib.Path | None] = {}
    for algo in args.algos:
        path = (args.zoo_config or own_configs.get(algo)) if algo in ALGORITHMS else None
        zoo_configs[algo] = path
        if algo not in ALGORITHMS:
            continue
        if path is None:
            algo_kwargs[algo] = task["kwargs"]
            continue
        block, own = zoo_block(path, task["train_env"])
        algo_kwargs[algo] = {**block, **task.get("schedule", {})}
        differing = [key for key in SHARED_KEYS if own.get(key) != experiment.get(key)]
        if differing:
            raise ValueError(
                f"{path}'s block for {task['train_env']!r} differs from {reference}'s in {differing}: "
                "the algos of one command run alike (pass --zoo-config FILE for all of them, or run them apart)"
            )
    env_kwargs = (
        args.env_kwargs if args.env_kwargs is not None else dict(experiment.get("env_kwargs") or task.get("env_kwargs") or {})
    )
    repeat = action_repeat(task["train_env"], env_kwargs)
    if args.steps is not None:
        steps = args.steps
    elif "frames" in task:
        steps = task["frames"] // repeat
    else:
        steps = int(experiment.get("n_timesteps", task["steps"]))
    eval_freq = args.eval_freq or (max(1, task["eval_frames"] // repeat) if "eval_frames" in task else DEFAULT_EVAL_FREQ)
    if eval_freq > steps:
        raise ValueError(f"--eval-freq {eval_freq} is more than the {steps} agent steps of a run: no evaluation")
    return Plan(
        task={**task, "policy": experiment.get("policy", task["policy"])},
        steps=steps,
        eval_freq=eval_freq,
        frame_stack=args.frame_stack if args.frame_stack is not None else int(experiment.get("frame_stack", 1)),
        env_kwargs=env_kwargs,
        action_repeat=repeat,
        algo_kwargs=algo_kwargs,
        zoo_configs=zoo_configs,
    )


def run_folder(args: argparse.Namespace, algo: str, seed: int) -> pathlib.Path:
    """:return: ``--out/<task>/<algo><tag>/seed<seed>/``, where a run writes its curve, model and log."""
    return args.out / args.task / f"{algo}{args.tag}" / f"seed{seed}"


def write_curve(path: pathlib.Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def curve_line(folder: pathlib.Path) -> str:
    """:return: E.g. ``123.4 ± 5.6 after 12500 steps (600 s)``, from the last evaluation of ``folder``'s curve."""
    last = read_curve(folder).iloc[-1]
    return f"{last['mean']:.1f} ± {last['std']:.1f} after {int(last['steps'])} steps ({last['seconds']:.0f} s)"


def run_here(args: argparse.Namespace, plan: Plan, algo: str, seed: int) -> None:
    """One run in this process; writes its curve (and model) to :func:`run_folder`."""
    print(f"{args.task} / {algo} / seed {seed}", flush=True)
    folder = run_folder(args, algo, seed)
    folder.mkdir(parents=True, exist_ok=True)
    rows = run(
        plan.task_of(algo),
        algo,
        plan.steps,
        plan.eval_freq,
        args.eval_episodes,
        seed,
        args.hyperparams,
        plan.env_kwargs,
        save_path=folder / "model.zip",
        frame_stack=plan.frame_stack,
        checkpoint=RunCheckpoint(folder / CHECKPOINT_FOLDER, args.checkpoint_every) if args.checkpoint_every else None,
    )
    write_curve(folder / CURVE_FILE, rows)
    print(f"{args.task} {algo} seed {seed}: {curve_line(folder)}", flush=True)


def evaluation_steps(plan: Plan, algo: str) -> list[int]:
    """
    :return: The agent steps at which a run of ``algo`` in ``plan`` evaluates: every ``eval_freq`` up to ``steps``, or
        once at step 0 for the policies that do not learn (:data:`BASELINE_POLICIES`).
    """
    return [0] if algo in BASELINE_POLICIES else list(range(plan.eval_freq, plan.steps + 1, plan.eval_freq))


def runs_to_make(args: argparse.Namespace, plan: Plan, runs: list[tuple[str, int]]) -> list[tuple[str, int]]:
    """
    The ``runs`` that ``--resume`` still has to make: those without a finished curve in their :func:`run_folder`.

    A finished curve is kept (and printed as ``[kept]``) when it evaluated at exactly the steps of ``plan``; a run
    without one is made again, from its last checkpoint where it has one (:class:`RunCheckpoint`).

    :raises ValueError: If a curve was evaluated at other steps than ``plan``'s (another ``--steps`` or ``--eval-freq``).
    """
    left = []
    for algo, seed in runs:
        expected = evaluation_steps(plan, algo)
        path = run_folder(args, algo, seed) / CURVE_FILE
        if not path.is_file():
            left.append((algo, seed))
            continue
        steps = read_curve(path)["steps"].astype(int).tolist()
        if steps != expected[: len(steps)]:
            raise ValueError(
                f"{path} was evaluated at steps {steps}, not "
                + ("once at step 0" if algo in BASELINE_POLICIES else f"every {plan.eval_freq} up to {plan.steps}")
                + ": "
                "it was made with other settings (give it another --out or --tag, or remove it)"
            )
        if len(steps) < len(expected):
            left.append((algo, seed))
            continue
        print(f"[kept]   {algo} seed {seed}: {curve_line(path.parent)}", flush=True)
    return left


def run_command(args: argparse.Namespace, plan: Plan, algo: str, seed: int) -> list[str]:
    """:return: The command line of this script that makes one run of ``args`` alone, with one torch thread, niced."""
    niceness = RUN_NICENESS if args.nice is None else args.nice
    command = [sys.executable, str(pathlib.Path(__file__).resolve()), args.task, "--algos", algo, f"--seeds={seed}"]
    command += ["--jobs=1", "--threads=1", f"--nice={niceness}", "--no-summary", f"--out={args.out}"]
    command += [f"--steps={plan.steps}", f"--eval-freq={plan.eval_freq}", f"--eval-episodes={args.eval_episodes}"]
    command += [f"--hyperparams={args.hyperparams!r}", f"--env-kwargs={plan.env_kwargs!r}", f"--tag={args.tag}"]
    command += [f"--frame-stack={plan.frame_stack}", f"--checkpoint-every={args.checkpoint_every}"]
    command += [f"--zoo-config={args.zoo_config}"] if args.zoo_config else []
    return command


def run_apart(args: argparse.Namespace, plan: Plan, runs: list[tuple[str, int]]) -> list[str]:
    """
    The ``runs`` as processes of :func:`run_command`, ``--jobs`` at a time, each writing its output to ``log.txt`` in
    its folder.

    :return: The runs that failed, e.g. ``["dbd seed 1 (exit status 1, see .../log.txt)"]``.
    """
    pending, active, failed = list(runs), {}, []
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    try:
        while pending or active:
            while pending and len(active) < args.jobs:
                algo, seed = pending.pop(0)
                folder = run_folder(args, algo, seed)
                folder.mkdir(parents=True, exist_ok=True)
                with open(folder / RUN_LOG, "w") as log:
                    process = subprocess.Popen(
                        run_command(args, plan, algo, seed), stdout=log, stderr=subprocess.STDOUT, env=env
                    )
                active[process] = (algo, seed, folder, time.perf_counter())
                print(f"[start]  {algo} seed {seed} (log: {folder / RUN_LOG})", flush=True)
            time.sleep(0.2)
            for process, (algo, seed, folder, started) in list(active.items()):
                if process.poll() is None:
                    continue
                del active[process]
                seconds = time.perf_counter() - started
                if process.returncode == 0:
                    print(f"[done]   {algo} seed {seed} in {seconds:.0f} s: {curve_line(folder)}", flush=True)
                    continue
                failed.append(f"{algo} seed {seed} (exit status {process.returncode}, see {folder / RUN_LOG})")
                tail = (folder / RUN_LOG).read_text(errors="replace").splitlines()[-10:]
                print(f"[failed] {failed[-1]}:", *(f"    {line}" for line in tail), sep="\n", flush=True)
    except KeyboardInterrupt:
        for process, (algo, seed, _, _) in active.items():
            process.terminate()
            print(f"[stopped] {algo} seed {seed}", flush=True)
        raise
    return failed


def algo_summary(curves: list[pd.DataFrame], action_repeat: int) -> dict:
    """
    :param curves: One ``curve.csv`` per seed (:func:`plot_learning.read_curve`), in the order of the seeds.
    :return: ``returns`` and ``seconds`` at each seed's last evaluation, and the ``curve`` on the evaluations every
        seed made: their ``frames`` and ``steps``, the ``returns`` of each seed there and their ``mean`` over seeds.
    """
    shared = sorted(set.intersection(*({int(step) for step in curve["steps"]} for curve in curves)))
    per_seed = [[float(curve.set_index("steps").loc[step, "mean"]) for step in shared] for curve in curves]
    return dict(
        returns=[float(curve["mean"].iloc[-1]) for curve in curves],
        seconds=[float(curve["seconds"].iloc[-1]) for curve in curves],
        curve=dict(
            frames=[step * action_repeat for step in shared],
            steps=shared,
            returns=per_seed,
            mean=[float(mean) for mean in np.mean(per_seed, axis=0)] if shared else [],
        ),
    )


def relative_path(path: pathlib.Path | None) -> str | None:
    """:return: ``path`` relative to the repository where it lies inside it."""
    if path is None:
        return None
    path = path.resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def return_statistics(algos: dict[str, dict]) -> dict[str, dict]:
    """
    Per algo of a summary's ``algos``, the final returns' ``return_mean`` and ``return_std`` over seeds (the sample
    standard deviation, as the README's tables give it), and where
    rliable is installed their interquartile mean ``iqm`` with its stratified-bootstrap ``iqm_ci95``
    (:mod:`rliable_scores`); without rliable a line says how to get them.
    """
    statistics = {
        name: {
            "return_mean": float(np.mean(entry["returns"])),
            "return_std": float(np.std(entry["returns"], ddof=1)) if len(entry["returns"]) > 1 else 0.0,
        }
        for name, entry in algos.items()
    }
    if not rliable_scores.available():
        print(f"benchmark_learning.py: {rliable_scores.INSTALL_HINT}", flush=True)
        return statistics
    intervals = rliable_scores.iqm_intervals({name: [entry["returns"]] for name, entry in algos.items()})
    return {name: {**statistics[name], **intervals[name]} for name in algos}


def build_summary(args: argparse.Namespace, plan: Plan, provenance: dict) -> dict:
    """:return: The summary of the module's docstring, from the curves of the runs of ``args`` on disk."""
    algos = {}
    for algo in args.algos:
        curves = [read_curve(run_folder(args, algo, seed)) for seed in args.seeds]
        algo_class = ALGORITHMS[algo][0].__name__ if algo in ALGORITHMS else "SAC" if algo == "sac" else f"{algo} policy"
        schedule = plan.task.get("schedule", {}) if plan.zoo_configs.get(algo) else {}
        overrides = {**schedule, **args.hyperparams, **ALGORITHMS[algo][1]} if algo in ALGORITHMS else {}
        algos[f"{algo}{args.tag}"] = dict(
            {"class": algo_class, "zoo_config": relative_path(plan.zoo_configs.get(algo)), "overrides": overrides},
            **algo_summary(curves, plan.action_repeat),
        )
    for name, statistics in return_statistics(algos).items():
        algos[name].update(statistics)
    return dict(
        task=args.task,
        env_id=plan.task["train_env"],
        eval_env_id=plan.task["eval_env"],
        policy=plan.task["policy"],
        frames=plan.steps * plan.action_repeat,
        action_repeat=plan.action_repeat,
        steps=plan.steps,
        eval_freq=plan.eval_freq,
        eval_episodes=args.eval_episodes,
        seeds=list(args.seeds),
        env_kwargs=plan.env_kwargs,
        hyperparams=args.hyperparams,
        algos=algos,
        **provenance,
        finished=utc_now(),
    )


def shell_line(words: list[str]) -> str:
    """:return: ``words`` as a shell command line, a dict literal in double quotes (``--hyperparams "{'a': 1}"``)."""
    return " ".join(
        f'"{word}"' if shlex.quote(word) != word and not set(word) & set('"$`\\!') else shlex.quote(word) for word in words
    )


def utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")


def write_summary(path: pathlib.Path, summary: dict) -> pathlib.Path:
    """Write ``summary`` to ``path`` and its figure to ``curves.png`` beside it; :return: the figure's path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=2, default=repr) + "\n")
    figure = path.with_name("curves.png")
    plot_summary(summary).savefig(figure)
    return figure


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def dict_literal(text: str) -> dict:
    """A Python dict literal, e.g. ``"{'action_repeat': 8}"``."""
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError) as error:
        raise argparse.ArgumentTypeError(f"not a Python literal: {text!r} ({error})") from error
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a dict literal such as \"{{'batch_size': 8}}\", got {text!r}")
    return value


def parse_args(argv: list[str] | None = None) -> tuple[argparse.Namespace, argparse.ArgumentParser]:
    parser = argparse.ArgumentParser(
        prog="benchmark_learning.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("task", choices=list(TASKS))
    parser.add_argument("--algos", nargs="+", default=["dbd", "sac"], choices=ALGOS)
    parser.add_argument(
        "--steps",
        type=positive_int,
        help="agent steps of each run (default: the task's: 10k for pendulum, 30k for the pixel cartpole tasks, "
        "100k frames at the action repeat for the cartpole-swingup state tasks and cartpole-swingup-ar8, or a "
        "--zoo-config block's n_timesteps)",
    )
    parser.add_argument(
        "--eval-freq",
        type=positive_int,
        help="agent steps between evaluations (default: 10k frames at the action repeat for the cartpole-swingup state "
        f"tasks and cartpole-swingup-ar8, else {DEFAULT_EVAL_FREQ})",
    )
    parser.add_argument("--eval-episodes", type=positive_int, default=10)
    parser.add_argument("--seeds", "--seed", type=int, nargs="+", default=[0], help="one run of every algo per seed")
    parser.add_argument(
        "--jobs",
        type=positive_int,
        default=1,
        help="runs at a time, each a process with one torch thread (default 1: in here)",
    )
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/learning"))
    parser.add_argument(
        "--hyperparams",
        type=dict_literal,
        default={},
        help="overrides of the task's DBD/Dreamer keyword arguments, as a Python dict literal",
    )
    parser.add_argument(
        "--env-kwargs",
        type=dict_literal,
        help="keyword arguments of gym.make for the training and evaluation envs, e.g. \"{'action_repeat': 8}\" "
        "(replaces the env_kwargs of a --zoo-config block, as rl_zoo3's --env-kwargs does)",
    )
    parser.add_argument(
        "--frame-stack",
        type=positive_int,
        help="stack the last N observations on the channel axis (SB3's VecFrameStack; default 1)",
    )
    parser.add_argument(
        "--zoo-config",
        type=pathlib.Path,
        help="rl-zoo YAML file whose block for the task's training env id replaces the task's built-in keyword arguments",
    )
    parser.add_argument("--tag", default="", help="suffix of the algo's output folder (<out>/<task>/<algo><tag>/seed<N>/)")
    parser.add_argument(
        "--threads", type=positive_int, help="torch intra-op threads (use 1 when other processes share the cores)"
    )
    parser.add_argument(
        "--nice",
        type=int,
        help=f"add this to the niceness of each run (default: {RUN_NICENESS} for the processes of --jobs N > 1, else 0)",
    )
    summary = parser.add_mutually_exclusive_group()
    summary.add_argument(
        "--summary",
        type=pathlib.Path,
        help="the summary JSON to write, curves.png beside it (default: docs/results/<task>/summary.json for the "
        "cartpole-swingup state tasks and cartpole-swingup-ar8, <out>/<task>/summary.json for the others)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="keep the runs whose curve.csv in --out already holds every evaluation, and make only the others "
        "(a grid finished over several sessions; the summary covers them all)",
    )
    summary.add_argument("--no-summary", action="store_true", help="write no summary (the runs of --jobs do not)")
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=DEFAULT_CHECKPOINT_EVERY,
        help=f"save each run's model, replay buffer, curve and seconds every N evaluations (default "
        f"{DEFAULT_CHECKPOINT_EVERY}; 0: never) in <run>/{CHECKPOINT_FOLDER}/; a stopped run goes on from there, "
        "with --resume or not, and the checkpoint is removed when the run finishes",
    )
    args = parser.parse_args(argv)
    if args.checkpoint_every < 0:
        parser.error(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    if len(set(args.seeds)) < len(args.seeds):
        parser.error(f"--seeds {' '.join(map(str, args.seeds))}: each seed once")
    if len(set(args.algos)) < len(args.algos):
        parser.error(f"--algos {' '.join(args.algos)}: each algo once")
    return args, parser


def main(argv: list[str] | None = None) -> None:
    args, parser = parse_args(argv)
    if args.nice and args.jobs == 1:  # with --jobs N > 1, each run's process does
        os.nice(args.nice)
    if args.threads:
        th.set_num_threads(args.threads)
    try:
        plan = plan_runs(args)
    except ValueError as error:
        parser.error(str(error))
    threads = 1 if args.jobs > 1 else th.get_num_threads()
    provenance = dict(
        command=shell_line(["python", "scripts/benchmark_learning.py", *(sys.argv[1:] if argv is None else argv)]),
        commit=git_commit(),
        machine=f"{cpu_description()}, {args.jobs} run(s) at a time, {threads} torch thread(s) each, "
        f"{load_average()} at the start",
        started=utc_now(),
    )
    # Seed by seed, so that a grid stopped part-way leaves every algo with the same seeds done.
    runs = [(algo, seed) for seed in args.seeds for algo in args.algos]
    if args.resume:
        try:
            runs = runs_to_make(args, plan, runs)
        except ValueError as error:
            parser.error(str(error))
    if args.jobs == 1:
        for algo, seed in runs:
            run_here(args, plan, algo, seed)
    else:
        failed = run_apart(args, plan, runs)
        if failed:
            raise SystemExit(f"benchmark_learning.py: {len(failed)} run(s) failed, no summary written: {'; '.join(failed)}")
    if not args.no_summary:
        path = args.summary or TASKS[args.task].get("summary") or args.out / args.task / "summary.json"
        figure = write_summary(path, build_summary(args, plan, provenance))
        print(f"wrote {path} and {figure}", flush=True)


if __name__ == "__main__":
    main()
