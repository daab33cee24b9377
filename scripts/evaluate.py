"""Evaluate a saved DBD / Dreamer model: mean ± std of the discounted and undiscounted returns.

Usage::

    python scripts/evaluate.py MODEL.zip [--env ENV_ID] [--env-kwargs "{'action_repeat': 8}"] [-n 100] [--seed 0]
        [--out results.json]

The env defaults to the held-out (``-video-test-``) counterpart of the env the model was trained on, read from
``run.json`` (written by ``python -m sb3_dbd.zoo train``) or rl_zoo3's ``args.yml`` next to the model. Actions are
deterministic (posterior mean and actor mode) unless ``--stochastic``. Frames are stacked as the model was
trained on them (rl_zoo3's ``frame_stack``, ``scripts/benchmark_learning.py --frame-stack``), found from its image
channels. The discounted return uses the model's
``gamma`` unless ``--gamma`` is given; it is the evaluation metric of the DBD paper (100 episodes).

The JSON (default: ``evaluation_<env>.json`` next to the model) holds the settings, ``discounted_return`` and
``return`` as ``{"mean", "std"}`` (std with ``ddof=0``), ``ep_length``, ``frame_stack``, and the per-episode values.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import yaml

try:
    import sb3_dbd
except ImportError:  # running from a checkout without the package installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import sb3_dbd  # noqa: F401
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv, VecFrameStack, VecNormalize

from sb3_dbd import DBD, Dreamer
from sb3_dbd.evaluation import evaluate_returns, heldout_env_id, stack_frames_as_trained

ALGOS = {"dbd": DBD, "dreamer": Dreamer, "hybrid": Dreamer}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model", type=Path, help="path of the saved model (.zip)")
    parser.add_argument("--env", default=None, help="env id (default: held-out counterpart of the training env)")
    parser.add_argument(
        "--env-kwargs", type=ast.literal_eval, default={}, help="gym.make arguments, a dict literal (e.g. action_repeat)"
    )
    parser.add_argument("--algo", default=None, choices=sorted(ALGOS), help="algorithm (default: from run.json, else dbd)")
    parser.add_argument("-n", "--n-episodes", type=int, default=100, help="number of episodes (default 100)")
    parser.add_argument("--n-envs", type=int, default=1, help="parallel evaluation envs")
    parser.add_argument("--seed", type=int, default=0, help="seed of the evaluation env")
    parser.add_argument("--gamma", type=float, default=None, help="discount (default: the model's gamma)")
    parser.add_argument("--stochastic", action="store_true", help="sample actions instead of the actor's mode")
    parser.add_argument("--device", default="auto", help="torch device")
    parser.add_argument("--out", type=Path, default=None, help="JSON output (default: next to the model)")
    return parser.parse_args(argv)


def training_info(model_path: Path) -> dict:
    """``run.json`` of the run the model belongs to, else the ``env`` / ``algo`` of rl_zoo3's ``args.yml``."""
    for folder in (model_path.parent, model_path.parent.parent):
        run_json = folder / "run.json"
        if run_json.is_file():
            return json.loads(run_json.read_text())
    for args_yml in sorted(model_path.parent.glob("*/args.yml")):
        with open(args_yml) as file:
            args = yaml.load(file, Loader=yaml.UnsafeLoader)  # rl_zoo3 writes it with python tags
        if isinstance(args, dict) and "env" in args:
            return {"env_id": str(args["env"]), "algo": args.get("algo")}
    return {}


def make_env(
    env_id: str, n_envs: int, seed: int, model_path: Path, model_space: gym.Space, env_kwargs: dict | None = None
) -> VecEnv:
    """The evaluation env: normalised with the run's saved statistics if any, then frames stacked as the model takes them."""
    env = make_vec_env(env_id, n_envs=n_envs, seed=seed, env_kwargs=env_kwargs)
    for stats in sorted(model_path.parent.glob("*/vecnormalize.pkl")):  # rl_zoo3 saves it for normalize: true
        env = VecNormalize.load(str(stats), env)
        env.training, env.norm_reward = False, False
        break
    return stack_frames_as_trained(env, model_space)


def summary(values: np.ndarray) -> dict[str, float]:
    return {"mean": float(np.mean(values)), "std": float(np.std(values))}


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    if not args.model.is_file():
        raise SystemExit(f"evaluate.py: error: no model file {args.model}")
    info = training_info(args.model)
    env_id = args.env
    if env_id is None:
        if "env_id" not in info:
            raise SystemExit("evaluate.py: error: cannot tell which env the model was trained on; pass --env")
        env_id = heldout_env_id(info["env_id"])
    algo = args.algo or (info.get("algo") if info.get("algo") in ALGOS else "dbd")
    model = ALGOS[algo].load(args.model, device=args.device)
    env = make_env(env_id, args.n_envs, args.seed, args.model, model.observation_space, args.env_kwargs)
    frame_stack = env.stacked_obs.n_stack if isinstance(env, VecFrameStack) else 1
    gamma = float(model.gamma if args.gamma is None else args.gamma)
    results = evaluate_returns(model, env, args.n_episodes, gamma=gamma, deterministic=not args.stochastic)
    env.close()
    report = {
        "model": str(args.model),
        "algo": algo,
        "train_env_id": info.get("env_id"),
        "env_id": env_id,
        "env_kwargs": args.env_kwargs,
        "frame_stack": frame_stack,
        "n_episodes": len(results.returns),
        "deterministic": not args.stochastic,
        "seed": args.seed,
        "gamma": gamma,
        "discounted_return": summary(results.discounted_returns),
        "return": summary(results.returns),
        "ep_length": summary(results.lengths),
        "discounted_returns": results.discounted_returns.tolist(),
        "returns": results.returns.tolist(),
        "ep_lengths": results.lengths.tolist(),
    }
    out = args.out or args.model.parent / f"evaluation_{env_id.replace('/', '-')}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    disc, ret = report["discounted_return"], report["return"]
    print(f"{env_id}, {report['n_episodes']} episodes, gamma={gamma}:")
    print(f"  discounted return: {disc['mean']:.2f} ± {disc['std']:.2f}")
    print(f"  return:            {ret['mean']:.2f} ± {ret['std']:.2f}")
    print(f"Saved to {out}")
    return report


if __name__ == "__main__":
    main()
