"""
Checks of what :class:`~sb3_dbd.DBD` is given: the range of every hyperparameter (run by the constructor; each error
names the argument, its valid range and the value given), and finite losses before any parameter is updated.
"""

from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_dbd.type_aliases import SequenceReplayBufferSamples

__all__ = ["check_finite_losses", "check_ranges", "is_finite_number", "is_integer", "require"]


def is_integer(value: Any) -> bool:
    """An ``int`` or NumPy integer, not a ``bool``."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def is_finite_number(value: Any) -> bool:
    """A finite real number (not a ``bool``)."""
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool) and np.isfinite(value)


def require(valid: bool, name: str, value: Any, expected: str) -> None:
    """Raise a ``ValueError`` naming the hyperparameter, its valid range and the value given, unless ``valid``."""
    if not valid:
        raise ValueError(f"{name} must be {expected}, got {value!r}")


def check_ranges(algo: OffPolicyAlgorithm) -> None:
    """
    The range of every numeric hyperparameter, each error naming the argument and its valid range;
    ``sequence_length`` first, as other checks compare with it.
    """
    for name, minimum in (
        ("sequence_length", 2),
        ("batch_size", 1),
        ("buffer_size", 1),
        ("learning_starts", 0),
        ("imagination_horizon", 1),
        ("target_update_interval", 1),
    ):
        value = getattr(algo, name)
        require(is_integer(value) and value >= minimum, name, value, f"an integer >= {minimum}")
    steps = algo.gradient_steps
    require(is_integer(steps) and (steps >= 1 or steps == -1), "gradient_steps", steps, "an integer >= 1, or -1")
    _check_train_freq(algo)
    for name in (
        "kl_free_nats",
        "kl_coef",
        "reward_coef",
        "bisim_coef",
        "reconstruction_coef",
        "bisim_reward_scale",
        "actor_entropy_coef",
        "exploration_noise",
    ):
        value = getattr(algo, name)
        require(is_finite_number(value) and value >= 0, name, value, "a finite number >= 0")
    rates = {
        "learning_rate": algo.learning_rate(1.0) if callable(algo.learning_rate) else algo.learning_rate,
        "actor_learning_rate": algo.actor_learning_rate,
        "critic_learning_rate": algo.critic_learning_rate,
    }
    for name, value in rates.items():  # 0 is allowed: rl_zoo3's enjoy loads models with learning_rate=0
        require(is_finite_number(value) and value >= 0, name, value, "a finite number >= 0")
    norm = algo.max_grad_norm
    require(is_finite_number(norm) and norm > 0, "max_grad_norm", norm, "a finite number > 0 (the clip of the gradient norm)")
    for name, low, high, expected in (
        ("gamma", 0.0, 1.0, "in [0, 1]"),
        ("td_lambda", 0.0, 1.0, "in [0, 1]"),
        ("kl_balance", 0.0, 1.0, "in [0, 1]"),
    ):
        value = getattr(algo, name)
        require(is_finite_number(value) and low <= value <= high, name, value, expected)
    require(is_finite_number(algo.tau) and 0.0 < algo.tau <= 1.0, "tau", algo.tau, "in (0, 1]")
    decay = algo.return_scale_decay
    require(is_finite_number(decay) and 0.0 <= decay < 1.0, "return_scale_decay", decay, "in [0, 1)")
    if algo.bisim_gamma is not None:
        require(
            is_finite_number(algo.bisim_gamma) and 0.0 <= algo.bisim_gamma < 1.0,
            "bisim_gamma",
            algo.bisim_gamma,
            "in [0, 1) or None",
        )
    elif algo.bisim_coef > 0 and algo.gamma == 1.0:
        raise ValueError(
            "gamma=1 cannot be the discount of the bisimulation metric (it must be in [0, 1) there): "
            "set bisim_gamma < 1 or gamma < 1"
        )


def _check_train_freq(algo: OffPolicyAlgorithm) -> None:
    frequency = algo.train_freq
    unit = "step"
    if isinstance(frequency, tuple) and len(frequency) == 2:
        frequency, unit = frequency
        unit = getattr(unit, "value", unit)  # SB3's TrainFrequencyUnit, once converted (a loaded model)
    require(
        is_integer(frequency) and frequency >= 1 and unit in ("step", "episode"),
        "train_freq",
        algo.train_freq,
        'an integer >= 1 or a tuple (n >= 1, "step" | "episode")',
    )


def check_finite_losses(losses: dict[str, th.Tensor], update: int, batch: SequenceReplayBufferSamples | None = None) -> None:
    """
    Raise a ``ValueError`` if a loss is NaN or inf, before any parameter is changed; the message blames the inputs when
    ``batch`` (the sampled windows) holds non-finite values, else the optimisation.

    :param losses: Scalar losses by name.
    :param update: Number of the update (1-based), for the message.
    :param batch: The windows the losses were computed on.
    """
    values = th.stack([loss.detach().float() for loss in losses.values()])
    if bool(th.isfinite(values).all()):
        return
    bad = [f"{name}={value:.4g}" for name, value in zip(losses, values.tolist(), strict=True) if not np.isfinite(value)]
    message = f"Non-finite loss at update {update}: {', '.join(bad)}. Parameters were not updated. "
    fields = ("observations", "actions", "rewards")
    inputs = [] if batch is None else [name for name in fields if not bool(th.isfinite(getattr(batch, name).float()).all())]
    if inputs:
        raise ValueError(
            message + f"The inputs were non-finite: the sampled {' and '.join(inputs)} hold NaN or inf. Check what "
            "the replay buffer was filled or normalised with (e.g. VecNormalize statistics, a loaded buffer)."
        )
    raise ValueError(message + "The inputs were finite: try a lower learning rate, a smaller bisim_coef or max_grad_norm.")
