"""Learning checks on 2 CPU cores, reported as curves with honest numbers (not CI tests).

- ``pendulum``: ``MlpPolicy`` on ``Pendulum-v1`` for 10k steps, evaluated on 10 episodes every 2k steps, next to
  SB3's SAC with default settings measured in the same run (the model-free reference).
- ``cartpole-balance``: a small pixel config on ``sb3_dbd/cartpole-balance-video-train-v0``, evaluated on the
  held-out ``-video-test-`` distractors, next to a uniformly random policy measured in the same run.
- ``cartpole-balance-clean``: the same on the clean scene (``sb3_dbd/cartpole-balance-v0``, no distractors).
- ``cartpole-balance-state``: the same task and agent sizes on dm_control's state vector (cart position, pole angle
  cosine and sine, velocities: shimmy's ``dm_control/cartpole-balance-v0``, flattened) with ``MlpPolicy``, at the
  action repeat of ``--env-kwargs`` (default 8): whether the agent learns the control problem without pixels.

Each run writes ``curve.csv`` under ``--out/<task>/<algo><tag>/`` and prints a summary line. Columns: steps,
wall-clock seconds (not counting the evaluation of the sampling policy), mean and std of the return of the
deterministic policy, the fraction of its actions at a bound of the action space, and mean and std of the return of
the sampling policy (the one the actor is trained as), and for DBD/Dreamer on vector observations ``probe_r2``: the
held-out R² of a linear map from the model state ``[h, s]`` to the observation, over the deterministic evaluation.
For DBD/Dreamer also the world model's open-loop error on 256 replayed windows (``sb3_dbd.open_loop``), averaged
over the imagination horizon: ``open_loop_reward_error`` (prior rolled forward under the recorded actions),
``filtered_reward_error`` (posterior), ``reward_spread`` (error of predicting the average reward), and
``open_loop_latent_error`` (distance of the prior from the posterior after the last step, relative to random pairs),
and the unweighted world-model losses on 8 fresh batches of the replay buffer (``reward_loss``, ``kl_loss``,
``bisim_loss``).

Usage::

    python scripts/benchmark_learning.py pendulum --algos dbd sac
    python scripts/benchmark_learning.py cartpole-balance --algos dbd random --steps 30000
    python scripts/benchmark_learning.py cartpole-balance-state --algos dbd random
"""

import argparse
import ast
import csv
import pathlib
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

import sb3_dbd  # noqa: F401  (registers the pixel env ids)
from sb3_dbd import DBD, Dreamer
from sb3_dbd.metrics import linear_probe_r2
from sb3_dbd.open_loop import open_loop_error, preserved_random_state

# The keys of OpenLoopError.summary().
OPEN_LOOP_COLUMNS = ("open_loop_reward_error", "filtered_reward_error", "reward_spread", "open_loop_latent_error")
LOSS_COLUMNS = ("reward_loss", "kl_loss", "bisim_loss")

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
TASKS = {
    "pendulum": dict(
        train_env="Pendulum-v1", eval_env="Pendulum-v1", policy="MlpPolicy", steps=10_000, kwargs=PENDULUM_KWARGS
    ),
    "cartpole-balance": dict(
        CARTPOLE_PIXELS,
        train_env="sb3_dbd/cartpole-balance-video-train-v0",
        eval_env="sb3_dbd/cartpole-balance-video-test-v0",
    ),
    "cartpole-balance-clean": dict(
        CARTPOLE_PIXELS, train_env="sb3_dbd/cartpole-balance-v0", eval_env="sb3_dbd/cartpole-balance-v0"
    ),
    "cartpole-balance-state": dict(
        train_env=STATE_ENV_ID, eval_env=STATE_ENV_ID, policy="MlpPolicy", steps=25_000, kwargs=CARTPOLE_KWARGS
    ),
}


def fraction_at_bound(scaled_actions: np.ndarray) -> float:
    """:return: Fraction of the entries of actions scaled to ``[-1, 1]`` that lie at a bound (``|a| > 0.99``)."""
    return float(np.mean(np.abs(scaled_actions) > 0.99))


class CurveCallback(BaseCallback):
    """
    Evaluate every ``eval_freq`` steps and append a row to ``rows``, with the fraction of evaluation actions at the
    bounds of the action space (``saturated``): a policy that collapsed onto one extreme action shows 1.0.
    """

    def __init__(self, eval_env, eval_freq: int, n_eval_episodes: int, rows: list[dict]):
        super().__init__()
        self.eval_env, self.eval_freq, self.n_eval_episodes, self.rows = eval_env, eval_freq, n_eval_episodes, rows
        self.start = time.perf_counter()
        self.probe_latents = False

    def _init_callback(self) -> None:
        # Probe the model state of DBD/Dreamer on vector observations only (for images there is no state to probe).
        self.probe_latents = isinstance(self.model, DBD) and len(self.eval_env.observation_space.shape) == 1

    def _on_step(self) -> bool:
        if self.num_timesteps % self.eval_freq == 0:
            at_bound: list[float] = []
            latents: list[np.ndarray] = []
            observations: list[np.ndarray] = []

            def record_actions(locals_: dict, _globals: dict) -> None:
                at_bound.append(fraction_at_bound(self.model.policy.scale_action(np.asarray(locals_["actions"]))))
                if self.probe_latents and locals_["i"] == 0:  # once per step: the posterior after obs
                    latents.append(np.concatenate([locals_["states"][0][0], locals_["states"][1][0]]))
                    observations.append(np.asarray(locals_["observations"][0], dtype=np.float64).ravel())

            mean, std = evaluate_policy(
                self.model, self.eval_env, self.n_eval_episodes, deterministic=True, callback=record_actions
            )
            now = time.perf_counter()
            seconds = now - self.start
            saturated = float(np.mean(at_bound))
            # How linearly the model state [h, s] encodes a vector observation (the true state of Pendulum).
            probe = linear_probe_r2(np.stack(latents), np.stack(observations)) if self.probe_latents else np.nan
            # The sampling policy too (the one the actor is trained as).
            stochastic_mean, stochastic_std = evaluate_policy(self.model, self.eval_env, self.n_eval_episodes)
            model_errors = {**self._open_loop_errors(), **self._model_losses()}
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
                    **model_errors,
                )
            )
            print(
                f"  {self.num_timesteps:>7} steps  {seconds:>7.0f} s  return {mean:8.1f} ± {std:.1f}"
                f"  actions at a bound {saturated:.0%}  stochastic {stochastic_mean:8.1f} ± {stochastic_std:.1f}"
                f"  probe R² {probe:.3f}  open-loop reward error {model_errors['open_loop_reward_error']:.2f}"
                f" (posterior {model_errors['filtered_reward_error']:.2f}, spread {model_errors['reward_spread']:.2f})",
                flush=True,
            )
        return True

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
            return dict.fromkeys(OPEN_LOOP_COLUMNS, np.nan)
        return open_loop_error(self.model, n_windows=256).summary()


def random_policy_rows(eval_env, n_eval_episodes: int) -> list[dict]:
    returns, at_bound = [], []
    low, high = eval_env.action_space.low, eval_env.action_space.high
    for episode in range(n_eval_episodes):
        eval_env.reset(seed=episode)
        done, total = False, 0.0
        while not done:
            action = eval_env.action_space.sample()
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
            **dict.fromkeys(OPEN_LOOP_COLUMNS + LOSS_COLUMNS, np.nan),
        )
    ]


def run(
    task: dict,
    algo: str,
    steps: int,
    eval_freq: int,
    n_eval_episodes: int,
    seed: int,
    hyperparams: dict,
    env_kwargs: dict,
) -> list[dict]:
    rows: list[dict] = []
    if algo == "random":
        return random_policy_rows(gym.make(task["eval_env"], **env_kwargs), n_eval_episodes)
    eval_env = make_vec_env(task["eval_env"], n_envs=1, seed=seed + 1000, env_kwargs=env_kwargs)
    train_env = gym.make(task["train_env"], render_mode="rgb_array", **env_kwargs)  # as SB3 makes an env from its id
    callback = CurveCallback(eval_env, eval_freq, n_eval_episodes, rows)
    if algo == "sac":
        model = SAC(task["policy"], train_env, seed=seed)
    else:
        algo_class = {"dbd": DBD, "dreamer": Dreamer}[algo]
        model = algo_class(task["policy"], train_env, seed=seed, **{**task["kwargs"], **hyperparams})
    model.learn(steps, callback=callback)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("task", choices=list(TASKS))
    parser.add_argument("--algos", nargs="+", default=["dbd", "sac"], choices=["dbd", "dreamer", "sac", "random"])
    parser.add_argument("--steps", type=int, help="agent steps (default: 10k for pendulum, 30k for cartpole-balance)")
    parser.add_argument("--eval-freq", type=int, default=2000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/learning"))
    parser.add_argument(
        "--hyperparams",
        type=ast.literal_eval,
        default={},
        help="overrides of the task's DBD/Dreamer keyword arguments, as a Python dict literal",
    )
    parser.add_argument(
        "--env-kwargs",
        type=ast.literal_eval,
        default={},
        help="keyword arguments of gym.make for the training and evaluation envs, e.g. \"{'action_repeat': 8}\"",
    )
    parser.add_argument("--tag", default="", help="suffix of the output folder (<out>/<task>/<algo><tag>/)")
    parser.add_argument("--threads", type=int, help="torch intra-op threads (use 1 when other processes share the cores)")
    args = parser.parse_args()
    if args.threads:
        th.set_num_threads(args.threads)
    task = TASKS[args.task]
    for algo in args.algos:
        print(f"{args.task} / {algo}", flush=True)
        steps = args.steps or task["steps"]
        rows = run(task, algo, steps, args.eval_freq, args.eval_episodes, args.seed, args.hyperparams, args.env_kwargs)
        folder = args.out / args.task / f"{algo}{args.tag}"
        folder.mkdir(parents=True, exist_ok=True)
        with open(folder / "curve.csv", "w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        last = rows[-1]
        summary = f"{last['mean']:.1f} ± {last['std']:.1f} after {last['steps']} steps ({last['seconds']:.0f} s)"
        print(f"{args.task} {algo}: {summary}")


if __name__ == "__main__":
    main()
