"""Representation metrics: how well latent states reflect the hidden ground-truth state.

All functions take two arrays with one row per sample:

- ``latents`` of shape ``(n_samples, latent_dim)``: the agent's latent states (e.g. the RSSM features),
- ``states`` of shape ``(n_samples, state_dim)``: the matching ground-truth simulator states.

They are pure numpy / scipy functions (no torch), so they can run inside an evaluation callback or on
arrays saved to disk (``latents.npz``). Pairwise distances are Euclidean throughout; every metric is
therefore invariant to rotations and translations of either point set.

- :func:`order_distance`: the order distance of the supplementary material (§6.1), comparing nearest-neighbour
  orderings. 0 means identical orderings, larger is worse.
- :func:`rank_correlation`: Spearman correlation between the pairwise distances in both spaces, the paper's
  convergence metric. 1 means the distances are monotonically related.
- :func:`linear_probe_r2`: held-out R² of an affine least-squares map from latents to states, the "single
  layer with no non-linearity" test suggested in §4. 1 means the state is linearly decodable.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial.distance import pdist, squareform
from scipy.stats import rankdata

__all__ = ["default_rank_weight", "linear_probe_r2", "neighbour_ranks", "order_distance", "rank_correlation"]


def _check_pair(latents: np.ndarray, states: np.ndarray, min_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Convert both inputs to float64 arrays and check their shapes and values.

    :param latents: expected shape ``(n_samples, latent_dim)``
    :param states: expected shape ``(n_samples, state_dim)``
    :param min_samples: the smallest ``n_samples`` the metric is defined for
    :return: ``(latents, states)`` as float64 arrays
    :raises ValueError: on a wrong number of dimensions, mismatched or too few rows, empty feature
        dimension, or non-finite values
    """
    checked = []
    for name, array, dim in (("latents", latents, "latent_dim"), ("states", states, "state_dim")):
        try:
            array = np.asarray(array, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{name} must be a numeric array of shape (n_samples, {dim}): {error}") from error
        if array.ndim != 2:
            raise ValueError(
                f"{name} must be a 2-D array of shape (n_samples, {dim}), got {array.ndim}-D array of shape {array.shape}"
            )
        if array.shape[1] == 0:
            raise ValueError(f"{name} must have at least one column (shape (n_samples, {dim})), got shape {array.shape}")
        if not np.all(np.isfinite(array)):
            raise ValueError(f"{name} must contain only finite values (found NaN or inf)")
        checked.append(array)
    latents, states = checked
    if latents.shape[0] != states.shape[0]:
        raise ValueError(
            "latents and states must have the same number of rows (one per sample), "
            f"got latents of shape {latents.shape} and states of shape {states.shape}"
        )
    if latents.shape[0] < min_samples:
        raise ValueError(
            f"need at least {min_samples} samples (rows), got latents of shape {latents.shape} "
            f"and states of shape {states.shape}"
        )
    return latents, states


def default_rank_weight(ranks: np.ndarray) -> np.ndarray:
    """Default weight of the order distance: ``w(k) = 1 / (1 + k)`` for a neighbour at rank ``k``.

    :param ranks: integer ranks (any shape), 0 for the point itself
    :return: weights with the same shape as ``ranks``
    """
    return 1.0 / (1.0 + np.asarray(ranks, dtype=np.float64))


def neighbour_ranks(points: np.ndarray) -> np.ndarray:
    """Nearest-neighbour rank of every point with respect to every other point.

    ``ranks[i, j]`` is the position of point ``j`` when all points are sorted by their Euclidean distance to
    point ``i`` (the paper's π(j, v_i)). Equal distances are ordered by index (stable sort), except that
    point ``i`` itself always has rank 0, even if other points coincide with it.

    :param points: array of shape ``(n_samples, n_features)``
    :return: int64 array of shape ``(n_samples, n_samples)``; each row is a permutation of ``0..n_samples-1``
    """
    points = np.asarray(points, dtype=np.float64)
    n_samples = points.shape[0]
    distances = squareform(pdist(points))  # [n, n]
    # Distances are >= 0, so -1 on the diagonal puts each point first in its own ordering.
    np.fill_diagonal(distances, -1.0)
    order = np.argsort(distances, axis=1, kind="stable")  # order[i, k] = index of the k-th neighbour of i
    ranks = np.empty((n_samples, n_samples), dtype=np.int64)
    np.put_along_axis(ranks, order, np.broadcast_to(np.arange(n_samples), (n_samples, n_samples)), axis=1)
    return ranks


def order_distance(
    latents: np.ndarray,
    states: np.ndarray,
    weight: Callable[[np.ndarray], np.ndarray] | None = None,
) -> float:
    """Order distance between the nearest-neighbour orderings in latent and state space (supplementary §6.1).

    For each sample ``i``, every sample ``j`` gets its rank ``π(j, v_i)`` by distance to ``latents[i]``
    and its rank ``π(j, g_i)`` by distance to ``states[i]`` (see :func:`neighbour_ranks`: rank 0 is ``i``
    itself, even when another sample is at distance 0; other ties are broken by index). Then

    ``L_i = Σ_j w(π(j, v_i)) · |π(j, v_i) - π(j, g_i)|``

    and the result is the mean of ``L_i`` over ``i``. The paper writes ``L_i`` with a leading minus sign
    (a score to maximise); here it is the non-negative distance: 0 means identical neighbour orderings,
    larger means more disagreement, and neighbours close to ``i`` in latent space weigh more.

    The value is not normalised by the number of samples (it grows with ``n_samples``), so compare
    values computed on the same number of samples. Cost is O(n² log n) time and O(n²) memory.

    :param latents: latent states, shape ``(n_samples, latent_dim)``, ``n_samples >= 2``
    :param states: ground-truth states, shape ``(n_samples, state_dim)``
    :param weight: maps an int64 array of latent-space ranks, shape ``(n_samples, n_samples)``, to weights
        of the same shape; default :func:`default_rank_weight`, ``w(k) = 1 / (1 + k)``
    :return: mean order distance (>= 0 for non-negative weights)
    """
    latents, states = _check_pair(latents, states, min_samples=2)
    weight = default_rank_weight if weight is None else weight
    latent_ranks = neighbour_ranks(latents)  # π(j, v_i) at [i, j]
    state_ranks = neighbour_ranks(states)  # π(j, g_i) at [i, j]
    weights = np.asarray(weight(latent_ranks), dtype=np.float64)
    if weights.shape != latent_ranks.shape:
        raise ValueError(
            f"weight must map a rank array of shape {latent_ranks.shape} to weights of the same shape, got {weights.shape}"
        )
    per_sample = np.sum(weights * np.abs(latent_ranks - state_ranks), axis=1)  # L_i, shape [n]
    return float(np.mean(per_sample))


def rank_correlation(latents: np.ndarray, states: np.ndarray) -> float:
    """Spearman rank correlation between pairwise latent distances and pairwise state distances.

    Both sets of ``n_samples * (n_samples - 1) / 2`` Euclidean distances (one per unordered pair) are
    ranked (ties get their average rank) and correlated. 1 means that ordering pairs by latent distance
    orders them exactly by ground-truth distance. This is the convergence metric of §4.

    :param latents: latent states, shape ``(n_samples, latent_dim)``, ``n_samples >= 3`` (two samples give
        a single distance, for which a correlation is undefined)
    :param states: ground-truth states, shape ``(n_samples, state_dim)``
    :return: correlation in [-1, 1]; NaN if all distances in either space are equal (e.g. all latents equal)
    """
    latents, states = _check_pair(latents, states, min_samples=3)
    latent_ranks = rankdata(pdist(latents))
    state_ranks = rankdata(pdist(states))
    latent_ranks -= latent_ranks.mean()
    state_ranks -= state_ranks.mean()
    denominator = np.sqrt(np.sum(latent_ranks**2) * np.sum(state_ranks**2))
    if denominator == 0.0:
        return float("nan")
    return float(np.clip(np.sum(latent_ranks * state_ranks) / denominator, -1.0, 1.0))


def linear_probe_r2(latents: np.ndarray, states: np.ndarray, test_fraction: float = 0.2, seed: int = 0) -> float:
    """Held-out R² of an affine least-squares map from latent states to ground-truth states.

    The samples are shuffled with ``numpy.random.default_rng(seed)`` and split: ``round(test_fraction *
    n_samples)`` samples, but at least 2 and leaving at least 1 for fitting, are held out. ``states ≈
    latents @ W + b`` is fitted by least squares on the rest (minimum-norm solution when under-determined,
    i.e. when ``latent_dim + 1`` exceeds the number of fitting samples, in which case the fit interpolates
    and the held-out score is usually poor).

    Multi-output R² is the **uniform average over state dimensions** of the per-dimension
    ``R²_d = 1 - Σ (y_d - ŷ_d)² / Σ (y_d - ȳ_d)²`` on the held-out samples, with ``ȳ_d`` the held-out mean.
    Each ``R²_d`` is unchanged by rescaling that state dimension, so angles and velocities count equally.
    Dimensions that are constant on the held-out samples have no defined R² and are left out of the average.
    1 is a perfect linear decoding, 0 is no better than predicting the held-out mean; it can be negative.

    :param latents: latent states, shape ``(n_samples, latent_dim)``, ``n_samples >= 3``
    :param states: ground-truth states, shape ``(n_samples, state_dim)``
    :param test_fraction: fraction of samples held out, in (0, 1)
    :param seed: seed of the random split
    :return: held-out R² (NaN if every state dimension is constant on the held-out samples)
    """
    latents, states = _check_pair(latents, states, min_samples=3)
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in the open interval (0, 1), got {test_fraction}")
    n_samples = latents.shape[0]
    n_test = int(np.clip(round(test_fraction * n_samples), 2, n_samples - 1))
    permutation = np.random.default_rng(seed).permutation(n_samples)
    test, train = permutation[:n_test], permutation[n_test:]

    def with_bias(x: np.ndarray) -> np.ndarray:
        return np.hstack([x, np.ones((x.shape[0], 1))])

    coefficients, *_ = np.linalg.lstsq(with_bias(latents[train]), states[train], rcond=None)  # [latent_dim + 1, state_dim]
    predictions = with_bias(latents[test]) @ coefficients  # [n_test, state_dim]
    residual = np.sum((states[test] - predictions) ** 2, axis=0)  # [state_dim]
    total = np.sum((states[test] - states[test].mean(axis=0)) ** 2, axis=0)  # [state_dim]
    # A dimension is constant if its spread is at rounding-error level relative to its magnitude.
    defined = total > 1e-12 * np.sum(states[test] ** 2, axis=0)
    if not np.any(defined):
        return float("nan")
    return float(np.mean(1.0 - residual[defined] / total[defined]))
