"""Evaluation of recurrent world-model agents: returns (discounted and not), latents and held-out env ids.

Every function drives the agent through its recurrent ``predict(obs, state, episode_start, deterministic)``,
so the RSSM latent is filtered along each episode exactly as during training and in ``evaluate_policy``.

- :func:`heldout_env_id`: the ``-video-test-`` counterpart of a training env id.
- :func:`evaluate_returns`: undiscounted and discounted return of each episode.
- :func:`collect_latents`: latents of the visited observations, aligned with the ground-truth ``info["state"]``.
- :func:`evaluate`: both at once (used by :class:`~sb3_dbd.callbacks.HeldOutEvalCallback`).
- :func:`representation_metrics`: ``rank_correlation``, ``order_distance`` and ``linear_probe_r2`` on a subsample.
- :func:`frames_stacked` / :func:`stack_frames_as_trained`: the env's frames stacked as a saved model takes them.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.vec_env import VecEnv, VecFrameStack

from sb3_dbd.envs import STATE_ENV_IDS
from sb3_dbd.metrics import linear_probe_r2, order_distance, rank_correlation

__all__ = [
    "LATENT_FEATURES",
    "EvaluationResults",
    "collect_latents",
    "evaluate",
    "evaluate_returns",
    "frames_stacked",
    "heldout_env_id",
    "latent_features",
    "no_heldout_counterpart",
    "representation_metrics",
    "stack_frames_as_trained",
]

#: ``"stoch"``: the posterior stochastic latent ``s_t``; ``"full"``: the model state ``[s_t, h_t]``.
LATENT_FEATURES = ("stoch", "full")

_VIDEO_ID = re.compile(r"^(?P<base>.+)-video-(?P<split>train|test)-(?P<version>v\d+)$")
_PROJECT_ID = re.compile(r"^(?P<base>sb3_dbd/.+)-(?P<version>v\d+)$")


def heldout_env_id(env_id: str) -> str | None:
    """
    The held-out-distractor counterpart of a training env id.

    ``sb3_dbd/cartpole-swingup-video-train-v0`` and the clean ``sb3_dbd/cartpole-swingup-v0`` both map to
    ``sb3_dbd/cartpole-swingup-video-test-v0``; a ``-video-test-`` id maps to itself. Any id of the form
    ``<name>-video-train-v<N>`` maps to ``<name>-video-test-v<N>``. A state id of :data:`sb3_dbd.envs.STATE_ENV_IDS`
    (``sb3_dbd/<domain>-<task>-state-v0``, with or without distractor dimensions) has none: no videos to hold out and
    no held-out split of its distractor dimensions.

    :param env_id: Gymnasium id the agent is trained on.
    :return: The id of the same task with held-out (test) videos; ``None`` for a state id.
    :raises ValueError: If the id is no state id and has no held-out counterpart (pass the evaluation id explicitly then).
    """
    if env_id in STATE_ENV_IDS:
        return None
    match = _VIDEO_ID.match(env_id)
    if match is not None:
        return f"{match['base']}-video-test-{match['version']}"
    match = _PROJECT_ID.match(env_id)
    if match is not None:
        return f"{match['base']}-video-test-{match['version']}"
    raise ValueError(
        f"Cannot derive a held-out (-video-test-) env id from {env_id!r}: expected '<name>-video-train-v<N>' or "
        "'sb3_dbd/<domain>-<task>-v<N>'. Pass the evaluation env id explicitly (eval_env_id / --env)."
    )


def no_heldout_counterpart(env_id: str) -> str:
    """:return: What to say where a held-out evaluation of ``env_id`` is skipped (:func:`heldout_env_id` is None)."""
    return f"{env_id} has no held-out counterpart (a state id: there are no distractor videos to hold out)"


class EvaluationResults(NamedTuple):
    """
    Outcome of :func:`evaluate`.

    :param returns: Undiscounted return of each episode, shape ``(n_episodes,)``.
    :param discounted_returns: ``Σ_t γ^t r_t`` of each episode (``t`` from 0 at its first step), ``(n_episodes,)``.
    :param lengths: Length of each episode in agent steps, ``(n_episodes,)``.
    :param latents: Latent of every visited observation, ``(n_samples, latent_dim)``, or ``None`` if not collected.
    :param states: ``info["state"]`` of the same observations, ``(n_samples, state_dim)``, or ``None``.
    """

    returns: np.ndarray
    discounted_returns: np.ndarray
    lengths: np.ndarray
    latents: np.ndarray | None = None
    states: np.ndarray | None = None


class _Step(NamedTuple):
    latent: tuple[np.ndarray, ...]  # the recurrent state returned by predict for the current observations
    infos: list[dict[str, Any]]  # info dicts that describe the current observations (reset or step infos)
    rewards: np.ndarray  # [n_envs]
    dones: np.ndarray  # [n_envs]


def frames_stacked(model_space: gym.Space, env_space: gym.Space) -> int:
    """
    :return: How many of the env's observations the model takes at once (``VecFrameStack`` on the channel axis, as
        rl_zoo3's ``frame_stack`` and ``scripts/benchmark_learning.py --frame-stack`` stack them): the ratio of the
        channels of the model's images to those of the env's, 1 for vector observations.
    """
    if not is_image_space(env_space, check_channels=False):
        return 1

    def channels(space: gym.Space) -> int:
        return space.shape[0] if is_image_space_channels_first(space) else space.shape[-1]

    model_channels, env_channels = channels(model_space), channels(env_space)
    if model_channels % env_channels:
        raise ValueError(
            f"The model takes images of shape {model_space.shape}, which are not a stack of the env's {env_space.shape}"
        )
    return model_channels // env_channels


def stack_frames_as_trained(env: VecEnv, model_space: gym.Space, frame_stack: int | None = None) -> VecEnv:
    """
    The env with its frames stacked as the model takes them (:func:`frames_stacked`), unchanged where it takes one.

    :param env: The env to act in, as the model's training env was before ``VecFrameStack``.
    :param model_space: The model's ``observation_space``.
    :param frame_stack: The number of frames the caller expects the model to take; ``None`` to find it from the
        model. A number the model does not take raises ``ValueError``, which names the number it does take.
    """
    n_stack = frames_stacked(model_space, env.observation_space)
    if frame_stack is not None and frame_stack != n_stack:
        raise ValueError(
            f"The model takes {n_stack} stacked frame(s) (images of shape {model_space.shape} from the env's "
            f"{env.observation_space.shape}), not {frame_stack}: pass {n_stack} or leave the frame stack out"
        )
    return VecFrameStack(env, n_stack) if n_stack > 1 else env


def latent_features(state: tuple[np.ndarray, ...], feature: str = "stoch") -> np.ndarray:
    """
    Latent vectors from the recurrent state ``(h, s, a_prev)`` returned by ``predict``.

    :param state: The state tuple; ``state[1]`` is the posterior stochastic latent, ``state[0]`` the deterministic one.
    :param feature: ``"stoch"`` for ``s_t`` or ``"full"`` for ``[s_t, h_t]`` (the model state of the world model).
    :return: Array of shape ``(n_envs, latent_dim)``.
    """
    if feature == "stoch":
        return np.asarray(state[1], dtype=np.float32)
    if feature == "full":
        return np.concatenate([np.asarray(state[1]), np.asarray(state[0])], axis=-1).astype(np.float32)
    raise ValueError(f"feature must be one of {LATENT_FEATURES}, got {feature!r}")


def _as_vec_env(env: gym.Env | VecEnv) -> VecEnv:
    """A VecEnv for ``env`` (``DummyVecEnv`` around a gym env; channel-last images transposed as SB3 does)."""
    return BaseAlgorithm._wrap_env(env, verbose=0, monitor_wrapper=False)  # type: ignore[arg-type]


def _rollout(model: BaseAlgorithm, env: VecEnv, deterministic: bool) -> Iterator[_Step]:
    """
    Step ``env`` forever with the recurrent ``predict``; reset once at the start.

    Each item pairs the latent that ``predict`` returned for the current observations with the infos that
    describe those observations: the reset infos at the start of an episode, else the infos of the step that
    produced them. The rewards and dones are those of the action chosen from them.
    """
    observations = env.reset()
    base = env.unwrapped  # VecEnv wrappers keep their own, stale, reset_infos
    infos = [dict(info) for info in base.reset_infos]
    state = None
    episode_starts = np.ones(env.num_envs, dtype=bool)
    while True:
        actions, state = model.predict(
            observations,  # type: ignore[arg-type]
            state=state,
            episode_start=episode_starts,
            deterministic=deterministic,
        )
        observations, rewards, dones, step_infos = env.step(actions)
        yield _Step(state, infos, np.asarray(rewards, dtype=np.float64), np.asarray(dones, dtype=bool))  # type: ignore[arg-type]
        infos = [base.reset_infos[i] if dones[i] else step_infos[i] for i in range(env.num_envs)]
        episode_starts = np.asarray(dones, dtype=bool).copy()


def _ground_truth(infos: list[dict[str, Any]], state_key: str) -> np.ndarray:
    try:
        return np.stack([np.asarray(info[state_key], dtype=np.float64).reshape(-1) for info in infos])
    except KeyError as error:
        raise KeyError(
            f"The env does not report info[{state_key!r}] (the ground-truth state) for every observation, "
            "including the first one (reset info); use an sb3_dbd/... env or disable latent collection"
        ) from error


def evaluate(
    model: BaseAlgorithm,
    env: gym.Env | VecEnv,
    n_eval_episodes: int = 10,
    gamma: float | None = None,
    deterministic: bool = True,
    collect_latents: bool = False,
    feature: str = "stoch",
    state_key: str = "state",
) -> EvaluationResults:
    """
    Run ``n_eval_episodes`` complete episodes with the recurrent ``predict``.

    With ``n_envs > 1``, episodes are spread evenly over the envs (as SB3's ``evaluate_policy`` does), so that
    short episodes are not over-represented. Only observations of counted episodes are collected.

    :param model: A trained agent (DBD, Dreamer, or any model with a recurrent-compatible ``predict``).
    :param env: Gym env or VecEnv; channel-last images are transposed to the model's channel-first layout.
    :param n_eval_episodes: Number of episodes.
    :param gamma: Discount of the discounted return; ``None`` uses ``model.gamma``.
    :param deterministic: Deterministic actions (posterior mean and actor mode for DBD).
    :param collect_latents: Also return the latents and ``info[state_key]`` of every visited observation.
    :param feature: Latent to collect, see :func:`latent_features`.
    :param state_key: Info key of the ground-truth state.
    :return: The per-episode results (and samples).
    """
    if n_eval_episodes < 1:
        raise ValueError(f"n_eval_episodes must be >= 1, got {n_eval_episodes}")
    if feature not in LATENT_FEATURES:
        raise ValueError(f"feature must be one of {LATENT_FEATURES}, got {feature!r}")
    gamma = float(model.gamma if gamma is None else gamma)  # type: ignore[attr-defined]
    vec_env = _as_vec_env(env)
    n_envs = vec_env.num_envs
    targets = np.array([(n_eval_episodes + i) // n_envs for i in range(n_envs)], dtype=np.int64)
    counts = np.zeros(n_envs, dtype=np.int64)
    current_return, current_discounted = np.zeros(n_envs), np.zeros(n_envs)
    current_length = np.zeros(n_envs, dtype=np.int64)
    returns: list[float] = []
    discounted: list[float] = []
    lengths: list[int] = []
    latents: list[np.ndarray] = []
    states: list[np.ndarray] = []
    for step in _rollout(model, vec_env, deterministic):
        active = counts < targets  # [n_envs]
        if collect_latents and active.any():
            latents.append(latent_features(step.latent, feature)[active])
            states.append(_ground_truth([info for info, keep in zip(step.infos, active, strict=True) if keep], state_key))
        current_return += step.rewards
        current_discounted += gamma**current_length * step.rewards
        current_length += 1
        for i in np.flatnonzero(step.dones):
            if counts[i] < targets[i]:
                returns.append(float(current_return[i]))
                discounted.append(float(current_discounted[i]))
                lengths.append(int(current_length[i]))
                counts[i] += 1
            current_return[i] = current_discounted[i] = 0.0
            current_length[i] = 0
        if (counts >= targets).all():
            break
    return EvaluationResults(
        returns=np.asarray(returns),
        discounted_returns=np.asarray(discounted),
        lengths=np.asarray(lengths, dtype=np.int64),
        latents=np.concatenate(latents) if collect_latents else None,
        states=np.concatenate(states) if collect_latents else None,
    )


def evaluate_returns(
    model: BaseAlgorithm,
    env: gym.Env | VecEnv,
    n_eval_episodes: int = 10,
    gamma: float | None = None,
    deterministic: bool = True,
) -> EvaluationResults:
    """
    Undiscounted and discounted return of ``n_eval_episodes`` episodes (the paper reports the discounted one).

    :param model: The agent.
    :param env: Gym env or VecEnv.
    :param n_eval_episodes: Number of episodes.
    :param gamma: Discount; ``None`` uses ``model.gamma``.
    :param deterministic: Deterministic actions.
    :return: :class:`EvaluationResults` with ``returns``, ``discounted_returns`` and ``lengths`` (no latents).
    """
    return evaluate(model, env, n_eval_episodes, gamma=gamma, deterministic=deterministic)


def collect_latents(
    model: BaseAlgorithm,
    env: gym.Env | VecEnv,
    n_steps: int = 1000,
    deterministic: bool = True,
    feature: str = "stoch",
    state_key: str = "state",
) -> tuple[np.ndarray, np.ndarray]:
    """
    Latents of ``n_steps`` consecutive observations (episodes restart as needed) and their ground-truth states.

    Row ``k`` of both arrays describes the same observation ``o_t``: the latent is taken from the state that
    ``predict`` returned after filtering ``o_t`` (the posterior ``s_t``, or ``[s_t, h_t]``), the state is
    ``info[state_key]`` of the reset or step that produced ``o_t``.

    :param model: The agent.
    :param env: Gym env or VecEnv reporting ``info[state_key]`` at reset and at every step.
    :param n_steps: Number of samples (summed over the envs of a VecEnv).
    :param deterministic: Posterior mean and actor mode instead of samples.
    :param feature: ``"stoch"`` (``s_t``) or ``"full"`` (``[s_t, h_t]``).
    :param state_key: Info key of the ground-truth state.
    :return: ``(latents, states)`` of shapes ``(n_steps, latent_dim)`` and ``(n_steps, state_dim)``.
    """
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    vec_env = _as_vec_env(env)
    latents: list[np.ndarray] = []
    states: list[np.ndarray] = []
    collected = 0
    for step in _rollout(model, vec_env, deterministic):
        latents.append(latent_features(step.latent, feature))
        states.append(_ground_truth(step.infos, state_key))
        collected += vec_env.num_envs
        if collected >= n_steps:
            break
    return np.concatenate(latents)[:n_steps], np.concatenate(states)[:n_steps]


def representation_metrics(
    latents: np.ndarray, states: np.ndarray, max_samples: int | None = 1000, seed: int = 0
) -> dict[str, float]:
    """
    ``rank_correlation``, ``order_distance`` and ``linear_probe_r2`` (see :mod:`sb3_dbd.metrics`).

    The pairwise metrics cost O(n²) memory, and the order distance grows with ``n``: a fixed-size random
    subsample of ``max_samples`` rows keeps the values comparable across evaluations.

    :param latents: ``(n_samples, latent_dim)``.
    :param states: ``(n_samples, state_dim)``.
    :param max_samples: Subsample size (``None``: all samples).
    :param seed: Seed of the subsample.
    :return: The three metrics by name; NaN where fewer than 3 samples are available.
    """
    latents, states = np.asarray(latents), np.asarray(states)
    if max_samples is not None and len(latents) > max_samples:
        rows = np.sort(np.random.default_rng(seed).choice(len(latents), size=max_samples, replace=False))
        latents, states = latents[rows], states[rows]
    if len(latents) < 3:
        return {"rank_correlation": float("nan"), "order_distance": float("nan"), "linear_probe_r2": float("nan")}
    return {
        "rank_correlation": rank_correlation(latents, states),
        "order_distance": order_distance(latents, states),
        "linear_probe_r2": linear_probe_r2(latents, states),
    }
