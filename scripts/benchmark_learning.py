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

Each run writes ``curve.csv`` under ``--out/<task>/<algo><tag>/`` and prints a summary line. Columns: steps,
wall-clock seconds (not counting the evaluation of the sampling policy), mean and std of the return of the
deterministic policy, the fraction of its actions at a bound of the action space, and mean and std of the return of
the sampling policy (the one the actor is trained as), and for DBD/Dreamer ``probe_r2``: the held-out R² of a linear
map from the model state ``[h, s]`` to the true state over the deterministic evaluation (the observation itself for
vector observations; for the pixel tasks the physical state ``[qpos, qvel]`` the env reports in ``info["state"]``),
with ``probe_r2_per_dim``, the R² of each state dimension (``;``-separated; for the pixel cartpole tasks: cart
position, pole angle, cart velocity, pole angular velocity).
For DBD/Dreamer also the world model's open-loop error on 256 replayed windows (``sb3_dbd.open_loop``), averaged
over the imagination horizon: ``open_loop_reward_error`` (prior rolled forward under the recorded actions),
``filtered_reward_error`` (posterior), ``reward_spread`` (error of the best constant prediction, the median reward), and
``open_loop_latent_error`` (distance of the prior from the posterior after the last step, relative to random pairs),
``latent_signal_to_noise`` (distance between the posterior means of random pairs over the noise of a sample),
and the unweighted world-model losses on 8 fresh batches of the replay buffer (``reward_loss``, ``kl_loss``,
``bisim_loss``, ``self_prediction_loss``). The trained DBD/Dreamer model is saved next to the curve (``model.zip``).

Usage::

    python scripts/benchmark_learning.py pendulum --algos dbd sac
    python scripts/benchmark_learning.py cartpole-balance --algos dbd random --steps 30000
    python scripts/benchmark_learning.py cartpole-balance-state --algos dbd random
    python scripts/benchmark_learning.py pendulum --algos dbd --zoo-config zoo_configs/dbd_cpu.yml  # a YAML block

``--zoo-config FILE`` takes the DBD/Dreamer keyword arguments (and ``policy``, ``frame_stack``, ``n_timesteps``,
``env_kwargs``) from the block of the task's training env id in an rl-zoo YAML file, in place of the task's built-in
ones; ``--hyperparams``, ``--frame-stack``, ``--steps`` and ``--env-kwargs`` still override them.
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
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack
from torch import nn

import sb3_dbd  # noqa: F401  (registers the pixel env ids)
from sb3_dbd import DBD, Dreamer
from sb3_dbd.metrics import linear_probe_r2
from sb3_dbd.zoo_keys import ZOO_KEYS
from sb3_dbd.open_loop import open_loop_error, preserved_random_state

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
}


def fraction_at_bound(scaled_actions: np.ndarray) -> float:
    """:return: Fraction of the entries of actions scaled to ``[-1, 1]`` that lie at a bound (``|a| > 0.99``)."""
    return float(np.mean(np.abs(scaled_actions) > 0.99))


def probe_scores(latents: list[np.ndarray], states: list[np.ndarray]) -> tuple[float, list[float]]:
    """:return: the linear probe's held-out R² over all state dimensions and for each one (NaN without samples)."""
    if len(latents) < 3:
        return np.nan, []
    latent_array, state_array = np.stack(latents), np.stack(states)
    per_dim = [linear_probe_r2(latent_array, state_array[:, [d]]) for d in range(state_array.shape[1])]
    return linear_probe_r2(latent_array, state_array), per_dim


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
        self.probe_observations = False

    def _init_callback(self) -> None:
        # Probe the model state of DBD/Dreamer: against the observation where it is a vector, else against the
        # physical state the pixel envs report in info["state"].
        self.probe_latents = isinstance(self.model, DBD)
        self.probe_observations = len(self.eval_env.observation_space.shape) == 1

    def _on_step(self) -> bool:
        if self.num_timesteps % self.eval_freq == 0:
            at_bound: list[float] = []
            latents: list[np.ndarray] = []
            states: list[np.ndarray] = []
            # info["state"] belongs to the observation after the step; the posterior in `states` to the one before.
            state_before: np.ndarray | None = None

            def record_actions(locals_: dict, _globals: dict) -> None:
                nonlocal state_before
                at_bound.append(fraction_at_bound(self.model.policy.scale_action(np.asarray(locals_["actions"]))))
                if not (self.probe_latents and locals_["i"] == 0):  # once per step: the posterior after obs
                    return
                latent = np.concatenate([locals_["states"][0][0], locals_["states"][1][0]])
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
                f"  latent signal/noise {model_errors['latent_signal_to_noise']:.2f}",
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


def baseline_policy_rows(eval_env, n_eval_episodes: int, policy: str) -> list[dict]:
    """
    Returns of a policy that does not learn: ``"random"`` (uniform actions) or ``"zero"`` (the centre of the action
    space at every step: on cartpole-balance, a cart that does not push the pole).
    """
    returns, at_bound = [], []
    low, high = eval_env.action_space.low, eval_env.action_space.high
    centre = ((low + high) / 2).astype(low.dtype)
    eval_env.action_space.seed(0)
    for episode in range(n_eval_episodes):
        eval_env.reset(seed=episode)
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
    save_path: pathlib.Path | None = None,
    frame_stack: int = 1,
) -> list[dict]:
    rows: list[dict] = []
    if algo in BASELINE_POLICIES:
        return baseline_policy_rows(gym.make(task["eval_env"], **env_kwargs), n_eval_episodes, algo)
    eval_env = make_vec_env(task["eval_env"], n_envs=1, seed=seed + 1000, env_kwargs=env_kwargs)
    train_env = gym.make(task["train_env"], render_mode="rgb_array", **env_kwargs)  # as SB3 makes an env from its id
    if frame_stack > 1:  # the last frames stacked on the channel axis, as rl_zoo3's frame_stack does
        eval_env = VecFrameStack(eval_env, frame_stack)
        monitored = Monitor(train_env)
        train_env = VecFrameStack(DummyVecEnv([lambda: monitored]), frame_stack)
    callback = CurveCallback(eval_env, eval_freq, n_eval_episodes, rows)
    if algo == "sac":
        model = SAC(task["policy"], train_env, seed=seed)
    else:
        algo_class = {"dbd": DBD, "dreamer": Dreamer}[algo]
        model = algo_class(task["policy"], train_env, seed=seed, **{**task["kwargs"], **hyperparams})
    model.learn(steps, callback=callback)
    if save_path is not None and algo != "sac":
        model.save(save_path)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("task", choices=list(TASKS))
    parser.add_argument("--algos", nargs="+", default=["dbd", "sac"], choices=["dbd", "dreamer", "sac", *BASELINE_POLICIES])
    parser.add_argument("--steps", type=int, help="agent steps (default: 10k for pendulum, 30k for the cartpole tasks)")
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
        help="keyword arguments of gym.make for the training and evaluation envs, e.g. \"{'action_repeat': 8}\" "
        "(replaces the env_kwargs of a --zoo-config block, as rl_zoo3's --env-kwargs does)",
    )
    parser.add_argument(
        "--frame-stack", type=int, help="stack the last N observations on the channel axis (SB3's VecFrameStack; default 1)"
    )
    parser.add_argument(
        "--zoo-config",
        type=pathlib.Path,
        help="rl-zoo YAML file whose block for the task's training env id replaces the task's built-in keyword arguments",
    )
    parser.add_argument("--tag", default="", help="suffix of the output folder (<out>/<task>/<algo><tag>/)")
    parser.add_argument("--threads", type=int, help="torch intra-op threads (use 1 when other processes share the cores)")
    args = parser.parse_args()
    if args.threads:
        th.set_num_threads(args.threads)
    task = TASKS[args.task]
    experiment: dict = {}
    if args.zoo_config is not None:
        try:
            kwargs, experiment = zoo_block(args.zoo_config, task["train_env"])
        except ValueError as error:
            parser.error(str(error))
        task = {**task, "kwargs": kwargs, "policy": experiment.get("policy", task["policy"])}
    steps = args.steps or int(experiment.get("n_timesteps", task["steps"]))
    frame_stack = args.frame_stack if args.frame_stack is not None else int(experiment.get("frame_stack", 1))
    env_kwargs = args.env_kwargs if args.env_kwargs is not None else dict(experiment.get("env_kwargs") or {})
    for algo in args.algos:
        print(f"{args.task} / {algo}", flush=True)
        folder = args.out / args.task / f"{algo}{args.tag}"
        folder.mkdir(parents=True, exist_ok=True)
        rows = run(
            task,
            algo,
            steps,
            args.eval_freq,
            args.eval_episodes,
            args.seed,
            args.hyperparams,
            env_kwargs,
            save_path=folder / "model.zip",
            frame_stack=frame_stack,
        )
        with open(folder / "curve.csv", "w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        last = rows[-1]
        summary = f"{last['mean']:.1f} ± {last['std']:.1f} after {last['steps']} steps ({last['seconds']:.0f} s)"
        print(f"{args.task} {algo}: {summary}")


if __name__ == "__main__":
    main()
