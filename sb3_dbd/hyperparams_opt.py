"""Optuna search spaces of DBD, Dreamer and the hybrid, in rl_zoo3's sampler / converter convention.

A sampler ``sample_x_params(trial, n_actions, n_envs, additional_args) -> dict`` draws the trial's parameters and
returns constructor keyword arguments (they override the YAML values); a converter turns ``trial.params`` back into
the same keyword arguments, which is what ``--storage ... --study-name ... --trial-id N`` uses to retrain a trial.
:func:`register` puts them into ``rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER`` / ``HYPERPARAMS_CONVERTER``.

The world-model size is one categorical parameter, ``model_size`` (a key of :data:`MODEL_SIZES`), converted into
``policy_kwargs``; the self-prediction horizon is another, ``self_prediction_horizon`` (0: off), converted into
``auxiliary_losses``. ``python -m sb3_dbd.zoo`` merges these into the YAML's ``policy_kwargs``, so other policy options
of the YAML (``activation_fn``, ``use_continuation``, ...) are kept.
"""

from __future__ import annotations

from typing import Any

import optuna

__all__ = [
    "MODEL_SIZES",
    "convert_dbd_params",
    "register",
    "sample_dbd_params",
    "sample_dreamer_params",
    "sample_hybrid_params",
]

#: ``policy_kwargs`` of each ``model_size`` choice ("dreamer" is Dreamer v1's architecture).
MODEL_SIZES: dict[str, dict[str, int]] = {
    "tiny": dict(deter_size=16, stoch_size=4, rssm_hidden_size=16, hidden_size=16, cnn_depth=4),
    "small": dict(deter_size=64, stoch_size=16, rssm_hidden_size=64, hidden_size=64, cnn_depth=8),
    "medium": dict(deter_size=128, stoch_size=30, rssm_hidden_size=128, hidden_size=200, cnn_depth=16),
    "dreamer": dict(deter_size=200, stoch_size=30, rssm_hidden_size=200, hidden_size=400, cnn_depth=32),
}


def convert_dbd_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    Constructor keyword arguments from a trial's parameters (``trial.params``).

    :param sampled_params: Parameters as Optuna stores them.
    :return: Keyword arguments for :class:`~sb3_dbd.DBD` / :class:`~sb3_dbd.Dreamer`.
    """
    hyperparams = dict(sampled_params)
    if "self_prediction_horizon" in hyperparams:  # the sampled horizon decides, also over the YAML's (0: none)
        horizon = hyperparams.pop("self_prediction_horizon")
        hyperparams["auxiliary_losses"] = {"self_prediction": {"horizon": horizon}} if horizon else {}
    model_size = hyperparams.pop("model_size", None)
    if model_size is not None:
        if model_size not in MODEL_SIZES:
            raise ValueError(f"Unknown model_size {model_size!r}; expected one of {sorted(MODEL_SIZES)}")
        hyperparams["policy_kwargs"] = dict(MODEL_SIZES[model_size])
    return hyperparams


def _sample_common(trial: optuna.Trial) -> None:
    """Parameters shared by every variant (the values are read back from ``trial.params``)."""
    trial.suggest_float("learning_rate", 1e-4, 2e-3, log=True)
    trial.suggest_float("actor_learning_rate", 2e-5, 4e-4, log=True)
    trial.suggest_float("critic_learning_rate", 2e-5, 1e-3, log=True)
    trial.suggest_categorical("normalize_returns", [False, True])
    trial.suggest_categorical("actor_entropy_coef", [0.0, 3e-4, 3e-3, 3e-2])
    if trial.suggest_categorical("tau", [1.0, 0.02]) < 1.0:  # symlog values only with a target critic
        trial.suggest_categorical("symlog_values", [False, True])
    trial.suggest_float("reward_coef", 0.1, 1000.0, log=True)
    trial.suggest_categorical("kl_free_nats", [0.0, 1.0, 3.0, 5.0])
    trial.suggest_categorical("kl_balance", [0.5, 0.8])
    trial.suggest_categorical("sequence_length", [16, 32, 50, 64])
    trial.suggest_categorical("imagination_horizon", [5, 10, 15, 20])
    trial.suggest_categorical("self_prediction_horizon", [0, 1, 5])  # below every sequence_length above
    trial.suggest_categorical("model_size", list(MODEL_SIZES))


def sample_dbd_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Search space of DBD: learning rates, ``bisim_coef``, ``bisim_latent``, ``bisim_reward_scale``, ``reward_coef``,
    ``kl_free_nats``, ``kl_balance``, ``sequence_length``, ``imagination_horizon``, the self-prediction horizon
    (``auxiliary_losses``), ``model_size``, the actor's ``normalize_returns`` and ``actor_entropy_coef``, and the
    critic's ``tau`` (1: no target critic, 0.02: a slow one) and, with a target critic, ``symlog_values``.

    :param trial: The Optuna trial.
    :param n_actions: Action dimension (unused).
    :param n_envs: Number of training envs (unused).
    :param additional_args: rl_zoo3's extra arguments (unused).
    :return: Constructor keyword arguments.
    """
    _sample_common(trial)
    trial.suggest_float("bisim_coef", 0.01, 10.0, log=True)
    trial.suggest_categorical("bisim_latent", ["sample", "mean"])
    trial.suggest_categorical("bisim_reward_scale", [1.0, 10.0, 100.0])
    return convert_dbd_params(trial.params)


def sample_dreamer_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Search space of the Dreamer baseline: as :func:`sample_dbd_params` without ``bisim_coef`` (it stays 0).

    :param trial: The Optuna trial.
    :param n_actions: Action dimension (unused).
    :param n_envs: Number of training envs (unused).
    :param additional_args: rl_zoo3's extra arguments (unused).
    :return: Constructor keyword arguments.
    """
    _sample_common(trial)
    return convert_dbd_params(trial.params)


def sample_hybrid_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Search space of the hybrid (reconstruction and bisimulation): as :func:`sample_dbd_params`, plus
    ``reconstruction_coef``.

    :param trial: The Optuna trial.
    :param n_actions: Action dimension (unused).
    :param n_envs: Number of training envs (unused).
    :param additional_args: rl_zoo3's extra arguments (unused).
    :return: Constructor keyword arguments.
    """
    _sample_common(trial)
    trial.suggest_float("bisim_coef", 0.01, 10.0, log=True)
    trial.suggest_categorical("bisim_latent", ["sample", "mean"])
    trial.suggest_categorical("bisim_reward_scale", [1.0, 10.0, 100.0])
    trial.suggest_float("reconstruction_coef", 0.1, 10.0, log=True)
    return convert_dbd_params(trial.params)


SAMPLERS = {"dbd": sample_dbd_params, "dreamer": sample_dreamer_params, "hybrid": sample_hybrid_params}


def register() -> None:
    """Register the samplers and converters in rl_zoo3 under ``dbd``, ``dreamer`` and ``hybrid``."""
    from rl_zoo3 import hyperparams_opt

    for algo, sampler in SAMPLERS.items():
        hyperparams_opt.HYPERPARAMS_SAMPLER[algo] = sampler
        hyperparams_opt.HYPERPARAMS_CONVERTER[algo] = convert_dbd_params
