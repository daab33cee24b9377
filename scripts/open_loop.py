"""Open-loop error of a saved model, step by step over the imagination horizon.

Loads a DBD / Dreamer model, fills its (empty) replay buffer with episodes of its own sampling policy on ``--env``
(with ``--random-actions``: of uniformly random actions, the same kind of data for every model), and prints
:func:`sb3_dbd.open_loop.open_loop_error` at every step ``k = 1 … H`` after the last filtered observation: the reward
error of the prior rolled forward under the recorded actions (what imagination sees), that of the posterior, the
reward spread (the error of predicting the average reward everywhere) and the prior's distance from the posterior
relative to random pairs of states. Where the open-loop error reaches the spread, imagination knows no more about the
reward than a constant does. The second line gives the posterior's latent signal-to-noise ratio
(:func:`sb3_dbd.open_loop.latent_signal_to_noise`). ``--prior-mean`` rolls forward the prior's means instead of its
samples, which separates the error of the prior's mean prediction from the noise of its samples. Frames are stacked as
the model was trained on them (``VecFrameStack``, ``benchmark_learning.py --frame-stack``), found from its image
channels; ``--frame-stack N`` checks that number against the model.

Usage::

    RUN=logs/dbd/sb3_dbd-cartpole-balance-video-train-v0_1
    python scripts/open_loop.py $RUN/sb3_dbd-cartpole-balance-video-train-v0.zip \\
        --env sb3_dbd/cartpole-balance-video-train-v0 --steps 2000
    # a model of scripts/benchmark_learning.py's cartpole-balance-state task (the id is registered by that script)
    python scripts/open_loop.py runs/learning/cartpole-balance-state/dbd/model.zip \\
        --env benchmark/cartpole-balance-state-v0 --gym-packages benchmark_learning
"""

import argparse
import ast
import importlib
import pathlib

import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv

import sb3_dbd  # noqa: F401  (registers the pixel env ids)
from sb3_dbd import DBD, Dreamer
from sb3_dbd.evaluation import stack_frames_as_trained
from sb3_dbd.open_loop import open_loop_error


def fill_replay_buffer(model: DBD, env: VecEnv, steps: int, random_actions: bool = False) -> None:
    """
    Store ``steps`` transitions of the model's sampling policy (the recurrent latent carried across steps), or of
    uniformly random actions, which visit the same kind of states whatever the model.
    """
    obs = env.reset()
    state, episode_start = None, np.ones(env.num_envs, dtype=bool)
    for _ in range(steps):
        if random_actions:
            action = np.stack([env.action_space.sample() for _ in range(env.num_envs)])
        else:
            action, state = model.predict(obs, state=state, episode_start=episode_start, deterministic=False)
        next_obs, rewards, dones, infos = env.step(action)
        model.replay_buffer.add(obs, next_obs, model.policy.scale_action(action), rewards, dones, infos)
        obs, episode_start = next_obs, dones


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", type=pathlib.Path, help="saved model (.zip)")
    parser.add_argument("--env", required=True, help="gymnasium id to collect on (the training env)")
    parser.add_argument(
        "--gym-packages",
        nargs="+",
        default=[],
        help="modules to import before making the env, to register its id (as rl_zoo3's --gym-packages)",
    )
    parser.add_argument("--env-kwargs", type=ast.literal_eval, default={}, help="gym.make arguments, a dict literal")
    parser.add_argument("--algo", choices=["dbd", "dreamer"], default="dbd")
    parser.add_argument("--steps", type=int, default=2000, help="agent steps to collect")
    parser.add_argument(
        "--random-actions",
        action="store_true",
        help="collect with uniformly random actions instead of the model's policy (the same data for every model)",
    )
    parser.add_argument("--windows", type=int, default=256, help="replayed windows to average over")
    parser.add_argument("--context", type=int, default=5, help="observations filtered before the open-loop rollout")
    parser.add_argument("--horizon", type=int, help="open-loop steps (default: the model's imagination_horizon)")
    parser.add_argument(
        "--frame-stack",
        type=int,
        help="frames the model takes (VecFrameStack); found from the model's image channels, an error where it differs",
    )
    parser.add_argument(
        "--prior-mean",
        action="store_true",
        help="roll forward the prior's means instead of its samples (the mean prediction, without the sampling noise)",
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    for package in args.gym_packages:
        importlib.import_module(package)
    th.manual_seed(args.seed)
    np.random.seed(args.seed)
    model = {"dbd": DBD, "dreamer": Dreamer}[args.algo].load(args.model, device="cpu")
    env = make_vec_env(args.env, n_envs=1, seed=args.seed, env_kwargs=args.env_kwargs)
    try:
        env = stack_frames_as_trained(env, model.observation_space, args.frame_stack)
    except ValueError as error:
        parser.error(str(error))
    model.set_env(env)  # wraps env as training did (image transposition)
    collecting_env = model.get_env()
    assert collecting_env is not None
    collecting_env.action_space.seed(args.seed)
    fill_replay_buffer(model, collecting_env, args.steps, random_actions=args.random_actions)
    errors = open_loop_error(
        model, n_windows=args.windows, context=args.context, horizon=args.horizon, sample=not args.prior_mean
    )
    policy = "random actions" if args.random_actions else "its policy"
    rollout = "prior means" if args.prior_mean else "prior samples"
    print(
        f"{args.model}: {args.steps} steps of {policy} on {args.env} {args.env_kwargs or ''}, "
        f"{errors.n_windows} windows, open loop on {rollout}"
    )
    print(f"latent signal-to-noise {errors.latent_signal_to_noise:.3f} (posterior means of random pairs / sample noise)")
    print(f"{'k':>3} {'open-loop reward error':>23} {'posterior reward error':>23} {'reward spread':>14} {'latent error':>13}")
    for k in range(len(errors.open_loop_reward)):
        print(
            f"{k + 1:>3} {errors.open_loop_reward[k]:>23.3f} {errors.filtered_reward[k]:>23.3f} "
            f"{errors.reward_spread[k]:>14.3f} {errors.latent[k]:>13.3f}"
        )


if __name__ == "__main__":
    main()
