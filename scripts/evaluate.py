"""Evaluate a saved DBD / Dreamer model: mean ± std of the discounted and undiscounted returns.

Usage::

    python scripts/evaluate.py MODEL.zip [--env ENV_ID] [--env-kwargs "{'action_repeat': 8}"] [-n 100] [--seed 0]
        [--out results.json]

The env defaults to the held-out (``-video-test-``) counterpart of the env the model was trained on, read from
``run.json`` (written by ``python -m sb3_dbd.zoo train``) or rl_zoo3's ``args.yml`` next to the model; a state id,
which has none, is evaluated on itself, and the script says so. It is made
with the ``gym.make`` arguments of the training env (rl_zoo3's ``config.yml`` / ``args.yml``: e.g. the YAML block's
``action_repeat``), the distractor choice aside, so the model acts at the action repeat it was trained at
(``run.json``'s ``action_repeat``); ``--env-kwargs`` add to them, and an ``action_repeat`` other than the trained one
is refused. The action repeat and the episode length are printed. Actions are
deterministic (posterior mean and actor mode) unless ``--stochastic``. Frames are stacked as the model was
trained on them (rl_zoo3's ``frame_stack``, ``scripts/benchmark_learning.py --frame-stack``), found from its image
channels. The discounted return uses the model's
``gamma`` unless ``--gamma`` is given; it is the evaluation metric of the DBD paper (100 episodes).

The JSON (default: ``evaluation_<env>.json`` next to the model) holds the settings, ``discounted_return`` and
``return`` as ``{"mean", "std"}`` (std with ``ddof=0``), ``ep_length``, ``action_repeat``, ``frame_stack``, and the
per-episode values.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

try:
    import sb3_dbd
except ImportError:  # running from a checkout without the package installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import sb3_dbd  # noqa: F401
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv, VecFrameStack, VecNormalize

from sb3_dbd import DBD, Dreamer
from sb3_dbd.evaluation import evaluate_returns, heldout_env_id, no_heldout_counterpart, stack_frames_as_trained
from sb3_dbd.trained_env import (
    ActionRepeatMismatch,
    TrainedEnv,
    action_repeat_line,
    check_action_repeat,
    env_action_repeat,
    inherited_env_kwargs,
    read_trained_env,
)

ALGOS = {"dbd": DBD, "dreamer": Dreamer, "hybrid": Dreamer}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model", type=Path, help="path of the saved model (.zip)")
    parser.add_argument(
        "--env", default=None, help="env id (default: held-out counterpart of the training env, a state id itself)"
    )
    parser.add_argument(
        "--env-kwargs",
        type=ast.literal_eval,
        default={},
        help="gym.make arguments added to the training run's, a dict literal (an action_repeat must be the trained one)",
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


def default_env_id(train_id: str) -> str:
    """
    The held-out counterpart of ``train_id``; ``train_id`` itself, said on stdout, if it has none (a state id).

    :raises SystemExit: If ``train_id`` is neither a state id nor of a form with a held-out counterpart (e.g.
        ``Pendulum-v1``): then ``--env`` names the evaluation env.
    """
    try:
        heldout = heldout_env_id(train_id)
    except ValueError as error:
        raise SystemExit(f"evaluate.py: error: {error}") from error
    if heldout is None:
        print(f"{no_heldout_counterpart(train_id)}: evaluating on the training env itself")
        return train_id
    return heldout


def evaluation_env_kwargs(env_id: str, trained: TrainedEnv, explicit: dict) -> dict:
    """
    The ``gym.make`` arguments of the evaluation env: the training env's (but its distractor choice), its action
    repeat where the env takes one, then ``explicit``.

    :raises SystemExit: If ``explicit`` sets another action repeat than the trained one.
    """
    try:
        check_action_repeat(explicit, trained)
    except ActionRepeatMismatch as error:
        raise SystemExit(f"evaluate.py: error: {error}") from error
    kwargs = inherited_env_kwargs(trained.env_kwargs)
    if trained.action_repeat is not None and env_id in gym.registry and env_action_repeat(env_id) is not None:
        kwargs["action_repeat"] = trained.action_repeat
    return {**kwargs, **explicit}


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


def resolve_model(path: Path) -> Path:
    """
    The model file ``path`` names: the file itself, ``path.zip``, or in a run folder ``<env>_<N>`` the run's final
    model ``<env>.zip``.

    :raises SystemExit: Saying what was looked for, and for a folder the models it holds.
    """
    if path.is_file():
        return path
    if path.is_dir():
        final = path / f"{path.name.rpartition('_')[0] or path.name}.zip"
        if final.is_file():
            return final
        models = sorted(model.name for model in path.glob("*.zip"))
        held = f"its models: {', '.join(models)} (pass one of them)" if models else "it holds no .zip model"
        raise SystemExit(f"evaluate.py: error: {path} is a folder without the run's final model {final.name}; {held}")
    with_suffix = path.with_name(path.name + ".zip")
    if with_suffix.is_file():
        return with_suffix
    raise SystemExit(f"evaluate.py: error: no model file {path} (looked for {path} and {with_suffix})")


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    args.model = resolve_model(args.model)
    trained = read_trained_env(args.model)
    env_id = args.env
    if env_id is None:
        if trained.env_id is None:
            raise SystemExit(
                f"evaluate.py: error: cannot tell which env the model was trained on ({trained.where()} next to "
                f"{args.model}); pass --env"
            )
        env_id = default_env_id(trained.env_id)
    env_kwargs = evaluation_env_kwargs(env_id, trained, args.env_kwargs)
    action_repeat = env_action_repeat(env_id, env_kwargs) if env_id in gym.registry else None
    line = action_repeat_line(env_id, env_kwargs, trained)
    if line is not None:
        print(f"{line}, env_kwargs={env_kwargs}")
    algo = args.algo or (trained.algo if trained.algo in ALGOS else "dbd")
    model = ALGOS[algo].load(args.model, device=args.device)
    env = make_env(env_id, args.n_envs, args.seed, args.model, model.observation_space, env_kwargs)
    frame_stack = env.stacked_obs.n_stack if isinstance(env, VecFrameStack) else 1
    gamma = float(model.gamma if args.gamma is None else args.gamma)
    results = evaluate_returns(model, env, args.n_episodes, gamma=gamma, deterministic=not args.stochastic)
    env.close()
    report = {
        "model": str(args.model),
        "algo": algo,
        "train_env_id": trained.env_id,
        "env_id": env_id,
        "env_kwargs": env_kwargs,
        "action_repeat": action_repeat,
        "trained_action_repeat": trained.action_repeat,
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
    disc, ret, length = report["discounted_return"], report["return"], report["ep_length"]
    repeat = f", action repeat {action_repeat}" if action_repeat is not None else ""
    print(f"{env_id}, {report['n_episodes']} episodes, gamma={gamma}{repeat}:")
    print(f"  discounted return: {disc['mean']:.2f} ± {disc['std']:.2f}")
    print(f"  return:            {ret['mean']:.2f} ± {ret['std']:.2f}")
    print(f"  episode length:    {length['mean']:.1f} ± {length['std']:.1f} agent steps")
    print(f"Saved to {out}")
    return report


if __name__ == "__main__":
    main()
