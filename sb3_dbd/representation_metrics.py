"""Metrics of the paired-render benchmark: is the latent moved by the state, or by the background?

Pure numpy functions on arrays with one row per step (the latents come from
:mod:`sb3_dbd.representation`). Distances are Euclidean.

- :func:`invariance_ratio`: mean distance caused by a change of background over mean distance caused by a change
  of state, with both parts returned (the denominator is the latent's sensitivity to the state).
- :func:`probe_r2_transfer`: R² of a ridge probe latent → physical state fitted on one set of renders and scored
  on another (training videos → held-out videos).
- :func:`reward_error_heldout`: RMS error of predicted rewards over the spread of the rewards.
- :func:`state_targets`: the physical state with every hinge angle replaced by its cosine and sine.
- :func:`discounted_reward_distance`: the reward part of a bisimulation distance along recorded continuations.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "Invariance",
    "discounted_reward_distance",
    "invariance_ratio",
    "other_indices",
    "probe_r2_transfer",
    "reward_error_heldout",
    "state_targets",
]


class Invariance(NamedTuple):
    """
    :param ratio: ``background_shift / state_sensitivity``: 0 when the background does not move the latent, 1 when
        it moves it as much as a change of state does
    :param background_shift: mean distance between the latents of the same step under two backgrounds
    :param state_sensitivity: mean distance between the latents of two different steps under the same background
    """

    ratio: float
    background_shift: float
    state_sensitivity: float


def _rows(name: str, array: np.ndarray, ndim: int = 2) -> np.ndarray:
    try:
        array = np.asarray(array, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a numeric array: {error}") from error
    if array.ndim != ndim:
        shape = "(n_samples, dim)" if ndim == 2 else "(n_samples,)"
        raise ValueError(f"{name} must have shape {shape}, got shape {array.shape}")
    if array.shape[0] == 0:
        raise ValueError(f"{name} is empty: need at least one row")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must contain only finite values (found NaN or inf)")
    return array


def _same_shape(**arrays: np.ndarray) -> None:
    shapes = {name: array.shape for name, array in arrays.items()}
    if len(set(shapes.values())) > 1:
        raise ValueError(f"{', '.join(shapes)} must have the same shape, got {shapes}")


def invariance_ratio(anchor: np.ndarray, other_background: np.ndarray, other_state: np.ndarray) -> Invariance:
    """
    ``mean_t ‖anchor_t − other_background_t‖ / mean_t ‖anchor_t − other_state_t‖``.

    In the benchmark, row ``t`` holds the posterior means computed from the same deterministic state ``h_t``
    (filtered on video A) for ``o_A(t)`` (``anchor``), ``o_C(t)`` (``other_background``: the same physical state
    under a held-out video) and ``o_A(t')`` (``other_state``: another step under the same video). The trajectory-level
    version passes ``[h, s]`` of two separately filtered streams instead.

    :param anchor: latents, shape ``(n_samples, dim)``
    :param other_background: latents of the same steps under another background, same shape
    :param other_state: latents of other steps under the anchor's background, same shape
    :return: the ratio and its two parts
    :raises ValueError: shapes differ, non-finite values, or the state sensitivity is 0 (the ratio is undefined)
    """
    anchor = _rows("anchor", anchor)
    other_background = _rows("other_background", other_background)
    other_state = _rows("other_state", other_state)
    _same_shape(anchor=anchor, other_background=other_background, other_state=other_state)
    background_shift = float(np.linalg.norm(anchor - other_background, axis=1).mean())
    state_sensitivity = float(np.linalg.norm(anchor - other_state, axis=1).mean())
    if state_sensitivity == 0.0:
        raise ValueError("The latents of different steps are identical (state sensitivity 0): the ratio is undefined")
    return Invariance(background_shift / state_sensitivity, background_shift, state_sensitivity)


def other_indices(n: int, rng: np.random.Generator) -> np.ndarray:
    """
    A random permutation of ``range(n)`` without fixed points: the step ``t'`` paired with each step ``t``.

    :param n: number of steps, ``>= 2``
    :param rng: random generator
    :return: int64 array of shape ``(n,)`` with ``result[t] != t``
    """
    if n < 2:
        raise ValueError(f"Need at least 2 steps to pair each with another, got {n}")
    permutation = rng.permutation(n)
    for index in np.flatnonzero(permutation == np.arange(n)):
        if permutation[index] == index:  # still fixed: swap with the next position (both then move)
            following = (index + 1) % n
            permutation[[index, following]] = permutation[[following, index]]
    return permutation


def probe_r2_transfer(
    train_latents: np.ndarray,
    train_targets: np.ndarray,
    test_latents: np.ndarray,
    test_targets: np.ndarray,
    *,
    ridge: float = 1.0,
) -> float:
    """
    R² on ``test`` of a ridge probe ``targets ≈ z·W + b`` fitted on ``train``.

    The latents are standardised with the training rows' mean and std (constant columns are left centred), then
    ``W = (ZᵀZ + ridge·I)⁻¹ Zᵀ(Y − ȳ)`` with ``b = ȳ`` (the bias is not penalised). The score is the uniform average
    over target dimensions of ``1 − Σ(y − ŷ)² / Σ(y − ȳ_test)²``; dimensions constant on the test rows are left
    out. 1 is a perfect transfer, 0 no better than the test mean; it can be negative.

    :param train_latents: ``(n_train, dim)``
    :param train_targets: ``(n_train, target_dim)``
    :param test_latents: ``(n_test, dim)``
    :param test_targets: ``(n_test, target_dim)``
    :param ridge: penalty on ``W``, ``>= 0``
    :return: the test R² (NaN if every target is constant on the test rows)
    """
    train_latents, train_targets = _rows("train_latents", train_latents), _rows("train_targets", train_targets)
    test_latents, test_targets = _rows("test_latents", test_latents), _rows("test_targets", test_targets)
    if train_latents.shape[0] != train_targets.shape[0] or test_latents.shape[0] != test_targets.shape[0]:
        raise ValueError(
            "latents and targets need one row per sample: got train "
            f"{train_latents.shape} / {train_targets.shape}, test {test_latents.shape} / {test_targets.shape}"
        )
    if train_latents.shape[1] != test_latents.shape[1] or train_targets.shape[1] != test_targets.shape[1]:
        raise ValueError(
            f"train and test must have the same columns: latents {train_latents.shape[1]} vs {test_latents.shape[1]}, "
            f"targets {train_targets.shape[1]} vs {test_targets.shape[1]}"
        )
    if not ridge >= 0:
        raise ValueError(f"ridge must be >= 0, got {ridge}")
    mean, std = train_latents.mean(axis=0), train_latents.std(axis=0)
    std = np.where(std > 0, std, 1.0)
    z_train, z_test = (train_latents - mean) / std, (test_latents - mean) / std
    target_mean = train_targets.mean(axis=0)
    gram = z_train.T @ z_train + ridge * np.eye(z_train.shape[1])
    weights = np.linalg.lstsq(gram, z_train.T @ (train_targets - target_mean), rcond=None)[0]
    predictions = z_test @ weights + target_mean
    residual = np.sum((test_targets - predictions) ** 2, axis=0)
    total = np.sum((test_targets - test_targets.mean(axis=0)) ** 2, axis=0)
    defined = total > 1e-12 * np.maximum(np.sum(test_targets**2, axis=0), 1e-300)
    if not np.any(defined):
        return float("nan")
    return float(np.mean(1.0 - residual[defined] / total[defined]))


def reward_error_heldout(predicted: np.ndarray, rewards: np.ndarray) -> float:
    """
    ``sqrt(mean((predicted − rewards)²)) / std(rewards)``: 0 is exact, 1 is the error of predicting the mean reward.

    :param predicted: predicted rewards, shape ``(n_samples,)``
    :param rewards: true rewards, same shape, not all equal
    :return: the normalised RMS error
    """
    predicted, rewards = _rows("predicted", predicted, ndim=1), _rows("rewards", rewards, ndim=1)
    _same_shape(predicted=predicted, rewards=rewards)
    spread = float(rewards.std())
    if spread == 0.0:
        raise ValueError("rewards are all equal: the error relative to their spread is undefined")
    return float(np.sqrt(np.mean((predicted - rewards) ** 2)) / spread)


def state_targets(states: np.ndarray, angle_columns: np.ndarray) -> np.ndarray:
    """
    The state with each angle column replaced by its cosine and sine (appended after the other columns), so that
    a linear probe need not cope with the wrap-around of an angle.

    :param states: ``(n_samples, state_dim)``
    :param angle_columns: ``(state_dim,)`` bool, the angle columns
    :return: ``(n_samples, state_dim + number of angles)``: the other columns, then ``cos``, then ``sin`` of the angles
    """
    states = _rows("states", states)
    angle_columns = np.asarray(angle_columns, dtype=bool)
    if angle_columns.shape != (states.shape[1],):
        raise ValueError(f"angle_columns must have shape ({states.shape[1]},), got {angle_columns.shape}")
    angles = states[:, angle_columns]
    return np.hstack([states[:, ~angle_columns], np.cos(angles), np.sin(angles)])


def discounted_reward_distance(rewards: np.ndarray, partner_rewards: np.ndarray, gamma: float) -> np.ndarray:
    """
    ``(1 − γ) Σ_k γ^k |r_k − r'_k|`` over the ``K`` recorded rewards that follow each of two states.

    For deterministic dynamics and a shared action sequence this is the bisimulation metric ``(1 − γ)|Δr| +
    γ·d(next)`` unrolled ``K`` steps with the remainder dropped; in the benchmark it is the axis on which latent
    distances are plotted (a Figure-2a-style scatter), the same for every model.

    :param rewards: ``(n_pairs, K)`` rewards after the first states
    :param partner_rewards: ``(n_pairs, K)`` rewards after their partners
    :param gamma: discount in ``[0, 1)``
    :return: ``(n_pairs,)`` distances
    """
    rewards, partner_rewards = _rows("rewards", rewards), _rows("partner_rewards", partner_rewards)
    _same_shape(rewards=rewards, partner_rewards=partner_rewards)
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must be in [0, 1), got {gamma}")
    discounts = gamma ** np.arange(rewards.shape[1])
    return (1.0 - gamma) * np.abs(rewards - partner_rewards) @ discounts
