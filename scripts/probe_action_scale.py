"""Is a policy's loss in its pushes' size or in their direction? Returns with the actions shrunk toward the centre.

Runs a saved DBD / Dreamer model's deterministic policy with every action shrunk toward the centre of the action
space by a factor (``--scales``; 1 is the policy as it is, 0 the policy that never pushes), and, in the same run, a
uniformly random policy shrunk by the same factors as the baseline. The model's latent is given the action that was
taken, so its filter stays consistent with what the env saw.

Compare each row with the random policy's row of the same push size (the ``push`` columns). A policy that pushes
the right way beats random pushes of its size, and one that only pushes too hard gains when shrunk beyond what the
random policy gains. A policy no better than random pushes of its size has not learned which way to push. On
cartpole-balance the zero action keeps the pole up longer than random pushes do, so this tells which of the two a
policy below the zero action's return suffers from.

Usage::

    python scripts/probe_action_scale.py runs/os/cartpole-balance/RUN/model.zip \\
        --env sb3_dbd/cartpole-balance-video-test-v0 --env-kwargs "{'action_repeat': 8}"

Frames are stacked as the model was trained on them (``benchmark_learning.py --frame-stack``), found from its image
channels.
"""

import argparse
import ast
import pathlib
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

import sb3_dbd  # noqa: F401  (registers the pixel env ids)
from sb3_dbd import DBD, Dreamer
from sb3_dbd.evaluation import stack_frames_as_trained


@dataclass
class ScaledReturns:
    """Returns of the episodes and the mean size of the actions taken, ``|a − centre| / half-range``."""

    returns: np.ndarray
    mean_push: float


def shrink(actions: np.ndarray, space: gym.spaces.Box, scale: float) -> np.ndarray:
    """``actions`` moved toward the centre of ``space`` by ``scale`` (1: unchanged, 0: the centre)."""
    if not 0.0 <= scale <= 1.0:
        raise ValueError(f"scale must be in [0, 1], got {scale}")
    centre = (space.high + space.low) / 2
    return (centre + scale * (np.asarray(actions) - centre)).astype(space.dtype)


def run_episodes(
    env: VecEnv, scale: float, n_episodes: int, model: BaseAlgorithm | None = None, seed: int = 0
) -> ScaledReturns:
    """
    :param env: A single env (``n_envs == 1``) with a ``Box`` action space.
    :param scale: Factor by which every action is shrunk toward the centre before it is taken.
    :param model: The model whose deterministic policy acts; ``None`` for uniformly random actions.
    :return: Undiscounted returns of ``n_episodes`` episodes and the mean push of the actions taken.
    """
    if env.num_envs != 1:
        raise ValueError(f"run_episodes takes a single env, got {env.num_envs}")
    space = env.action_space
    centre, half_range = (space.high + space.low) / 2, (space.high - space.low) / 2
    rng = np.random.default_rng(seed)
    returns, pushes = [], []
    for _ in range(n_episodes):
        observation, state, episode_start, done, total = env.reset(), None, np.ones(1, dtype=bool), False, 0.0
        while not done:
            if model is None:
                action = rng.uniform(space.low, space.high, (1, *space.shape))
            else:
                action, state = model.predict(observation, state=state, episode_start=episode_start, deterministic=True)
            action = shrink(action, space, scale)
            if model is not None:  # the latent carries the action taken
                state = (*state[:2], model.policy.scale_action(action).astype(np.float32))
            pushes.append(float(np.mean(np.abs(action - centre) / half_range)))
            observation, reward, dones, _ = env.step(action)
            total += float(reward[0])
            episode_start, done = dones, bool(dones[0])
        returns.append(total)
    return ScaledReturns(np.array(returns), float(np.mean(pushes)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", type=pathlib.Path, help="saved model (.zip)")
    parser.add_argument("--env", required=True, help="gymnasium id of the env to act in")
    parser.add_argument("--env-kwargs", type=ast.literal_eval, default={}, help="gym.make arguments, a dict literal")
    parser.add_argument(
        "--frame-stack",
        type=int,
        help="frames the model takes (VecFrameStack); found from the model's image channels, an error where it differs",
    )
    parser.add_argument("--algo", choices=["dbd", "dreamer"], default="dbd")
    parser.add_argument("--scales", type=float, nargs="+", default=[1.0, 0.5, 0.25, 0.0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=123)
    args = parser.parse_args()

    th.manual_seed(args.seed)
    model = {"dbd": DBD, "dreamer": Dreamer}[args.algo].load(args.model, device="cpu")
    env: VecEnv = DummyVecEnv([lambda: gym.make(args.env, **args.env_kwargs)])
    try:
        env = stack_frames_as_trained(env, model.observation_space, args.frame_stack)
    except ValueError as error:
        parser.error(str(error))
    print(f"{args.model} on {args.env}, {args.episodes} episodes per row (deterministic policy; uniform random baseline)")
    print(f"{'scale':>6} {'policy return':>16} {'push':>6} {'random return':>16} {'push':>6}")
    for scale in args.scales:
        rows = []
        for acting in (model, None):
            env.seed(args.seed)
            rows.append(run_episodes(env, scale, args.episodes, model=acting, seed=args.seed))
        cells = [f"{r.returns.mean():>8.1f} ± {r.returns.std():>5.1f} {r.mean_push:>6.2f}" for r in rows]
        print(f"{scale:>6.2f} {cells[0]} {cells[1]}", flush=True)


if __name__ == "__main__":
    main()
