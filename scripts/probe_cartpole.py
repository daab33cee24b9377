"""What a cartpole model's state knows: linear probes of ``[s, h]`` for what balancing the pole needs.

Runs a saved DBD / Dreamer model's sampling policy on a cartpole env for ``--steps`` agent steps and fits linear maps
from its model state ``[s_t, h_t]`` to quantities of the physical state (:func:`sb3_dbd.metrics.linear_probe_r2`,
held-out R²): the cart position ``x``, the pole's lean ``sin θ``, its size ``|sin θ|``, ``cos θ``, the angular
velocity ``ω`` and its size ``|ω|``. They are probed over all steps and over the steps near upright
(``cos θ > 0.7``), where the controller has to know which way the pole leans.

The reward of cartpole-balance depends on ``cos θ``, ``|ω|``, ``x`` and the action, never on the sign of the lean,
so a world model trained on rewards alone is not asked to see it. Comparing ``sin θ`` with ``|sin θ|`` near upright
tells a model that sees the lean from one that only sees how far the pole is from upright.

The physical state is ``info["state"]`` of the ``sb3_dbd/cartpole-*`` pixel envs (``[x, θ, ẋ, ω]``); on dm_control's
flattened state vector (``[x, cos θ, sin θ, ẋ, ω]``, the ``benchmark/cartpole-balance-state-v0`` task of
``scripts/benchmark_learning.py``) it is read from the observation. Frames are stacked as the model was trained on
them (``--frame-stack`` of ``scripts/benchmark_learning.py``, rl_zoo3's ``frame_stack``), found from its image channels.

Usage::

    python scripts/probe_cartpole.py runs/os/cartpole-balance/dbd_k50/model.zip \\
        --env sb3_dbd/cartpole-balance-video-train-v0 --env-kwargs "{'action_repeat': 8}"
    python scripts/probe_cartpole.py runs/os/cartpole-balance-state/dbd_k50/model.zip \\
        --env benchmark/cartpole-balance-state-v0 --gym-packages benchmark_learning
"""

import argparse
import ast
import importlib
import pathlib

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

import sb3_dbd  # noqa: F401  (registers the pixel env ids)
from sb3_dbd import DBD, Dreamer
from sb3_dbd.evaluation import collect_latents, stack_frames_as_trained
from sb3_dbd.metrics import linear_probe_r2

UPRIGHT_COS = 0.7  # cos θ above which a state counts as near upright (|θ| < 45.6°)
QUANTITIES = ("x", "sin θ", "|sin θ|", "cos θ", "ω", "|ω|")


class StateFromObservation(gym.Wrapper):
    """Report dm_control cartpole's flattened observation ``[x, cos θ, sin θ, ẋ, ω]`` as ``info["state"] = [x, θ, ẋ, ω]``."""

    def __init__(self, env: gym.Env):
        if env.observation_space.shape != (5,):
            raise ValueError(
                f"{env.spec.id if env.spec else env}: expected info['state'] (an sb3_dbd/cartpole-* env) or dm_control "
                f"cartpole's flattened state vector of 5 entries, got observations of shape {env.observation_space.shape}"
            )
        super().__init__(env)

    @staticmethod
    def physical_state(observation: np.ndarray) -> np.ndarray:
        x, cos, sin, x_dot, omega = np.asarray(observation, dtype=np.float64)
        return np.array([x, np.arctan2(sin, cos), x_dot, omega])

    def reset(self, **kwargs):
        observation, info = self.env.reset(**kwargs)
        return observation, {**info, "state": self.physical_state(observation)}

    def step(self, action):
        observation, reward, terminated, truncated, info = self.env.step(action)
        return observation, reward, terminated, truncated, {**info, "state": self.physical_state(observation)}


def cartpole_quantities(states: np.ndarray) -> dict[str, np.ndarray]:
    """
    :param states: Physical states ``[x, θ, ẋ, ω]``, shape ``(N, 4)``; ``θ`` may have wound past ``±π``.
    :return: The probed quantities of :data:`QUANTITIES` by name, each of shape ``(N,)``.
    """
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != 4:
        raise ValueError(f"states must have shape (N, 4) = [x, θ, ẋ, ω], got {states.shape}")
    x, theta, omega = states[:, 0], states[:, 1], states[:, 3]
    return {
        "x": x,
        "sin θ": np.sin(theta),
        "|sin θ|": np.abs(np.sin(theta)),
        "cos θ": np.cos(theta),
        "ω": omega,
        "|ω|": np.abs(omega),
    }


def probe_table(latents: np.ndarray, states: np.ndarray) -> tuple[dict[str, tuple[float, float]], int]:
    """
    :param latents: Model states, shape ``(N, D)``.
    :param states: Physical states ``[x, θ, ẋ, ω]``, shape ``(N, 4)``.
    :return: ``({quantity: (R² over all steps, R² near upright)}, number of steps near upright)``; NaN where there are
        too few steps to probe.
    """
    quantities = cartpole_quantities(states)
    upright = quantities["cos θ"] > UPRIGHT_COS

    def r2(target: np.ndarray, rows: np.ndarray) -> float:
        if rows.sum() < 10:
            return float("nan")
        return linear_probe_r2(latents[rows], target[rows, None])

    every = np.ones(len(latents), dtype=bool)
    return {name: (r2(values, every), r2(values, upright)) for name, values in quantities.items()}, int(upright.sum())


def make_probe_env(env_id: str, env_kwargs: dict, model_space: gym.Space, seed: int) -> VecEnv:
    """
    The env to probe on, its frames stacked as the model was trained on them, with ``info["state"]`` read from the
    observation where the env does not report it.
    """

    def make() -> gym.Env:
        env = gym.make(env_id, **env_kwargs)
        _, info = env.reset(seed=seed)
        return env if "state" in info else StateFromObservation(env)

    env = DummyVecEnv([make])
    env.seed(seed)
    return stack_frames_as_trained(env, model_space)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", type=pathlib.Path, help="saved model (.zip)")
    parser.add_argument("--env", required=True, help="gymnasium id of a cartpole env (the training env)")
    parser.add_argument("--gym-packages", nargs="+", default=[], help="modules to import to register the env id")
    parser.add_argument("--env-kwargs", type=ast.literal_eval, default={}, help="gym.make arguments, a dict literal")
    parser.add_argument("--algo", choices=["dbd", "dreamer"], default="dbd")
    parser.add_argument("--steps", type=int, default=2000, help="agent steps of the model's sampling policy")
    parser.add_argument("--seed", type=int, default=123)
    args = parser.parse_args()

    for package in args.gym_packages:
        importlib.import_module(package)
    th.manual_seed(args.seed)
    model = {"dbd": DBD, "dreamer": Dreamer}[args.algo].load(args.model, device="cpu")
    env = make_probe_env(args.env, args.env_kwargs, model.observation_space, args.seed)
    latents, states = collect_latents(model, env, n_steps=args.steps, deterministic=False, feature="full")
    table, n_upright = probe_table(latents, states)
    print(f"{args.model}: {args.steps} steps of its policy on {args.env}, {n_upright} near upright (cos θ > {UPRIGHT_COS})")
    print(f"{'quantity':>9} {'R² all':>8} {'R² upright':>11}")
    for name, (everywhere, upright) in table.items():
        print(f"{name:>9} {everywhere:>8.3f} {upright:>11.3f}")


if __name__ == "__main__":
    main()
