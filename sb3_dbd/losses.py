"""Loss functions of Deep Bisimulation Dreaming, as pure functions of tensors.

Equation numbers refer to the DBD paper ("Deep Bisimulation Dreaming: Combating Distractions with State
Abstractions"); the Dreamer-v1 terms follow Hafner et al. (2020), "Dream to Control".
"""

import math
from collections.abc import Callable

import torch as th
from torch.distributions import Normal, kl_divergence
from torch.nn import functional as F

__all__ = [
    "bisimulation_loss",
    "kl_loss",
    "lambda_return",
    "n_step_returns",
    "open_loop_masks",
    "return_range",
    "self_prediction_loss",
    "shift_left",
    "symexp",
    "symlog",
    "tanh_gaussian_log_prob",
    "w2_diag_gaussian",
]


def _check_same_shape(name_a: str, a: th.Tensor, name_b: str, b: th.Tensor) -> None:
    if a.shape != b.shape:
        raise ValueError(f"`{name_a}` and `{name_b}` must have the same shape, got {tuple(a.shape)} and {tuple(b.shape)}")


def _check_ndim(name: str, tensor: th.Tensor, ndim: int, what: str) -> None:
    if tensor.ndim != ndim:
        raise ValueError(f"`{name}` must be a {ndim}-D tensor of shape {what}, got shape {tuple(tensor.shape)}")


def w2_diag_gaussian(mean_a: th.Tensor, std_a: th.Tensor, mean_b: th.Tensor, std_b: th.Tensor) -> th.Tensor:
    """
    2-Wasserstein distance between diagonal Gaussians, row by row (closed form, DBD §3.2):

    ``W2(N(μa, σa²), N(μb, σb²)) = sqrt(‖μa − μb‖²₂ + ‖σa − σb‖²₂)``

    (for diagonal covariances the Frobenius norm of the difference of the covariance square roots is the
    Euclidean norm of the difference of the standard deviations).

    :param mean_a: Means of the first Gaussians, shape ``(N, D)``.
    :param std_a: Standard deviations of the first Gaussians, shape ``(N, D)``.
    :param mean_b: Means of the second Gaussians, shape ``(N, D)``.
    :param std_b: Standard deviations of the second Gaussians, shape ``(N, D)``.
    :return: The distances, shape ``(N,)``.
    """
    _check_ndim("mean_a", mean_a, 2, "(N, D)")
    for name, tensor in (("std_a", std_a), ("mean_b", mean_b), ("std_b", std_b)):
        _check_same_shape("mean_a", mean_a, name, tensor)
    squared = (mean_a - mean_b).pow(2).sum(dim=-1) + (std_a - std_b).pow(2).sum(dim=-1)
    return squared.sqrt()


def bisimulation_loss(
    latent: th.Tensor,
    partner_latent: th.Tensor,
    reward: th.Tensor,
    partner_reward: th.Tensor,
    next_mean: th.Tensor,
    next_std: th.Tensor,
    partner_next_mean: th.Tensor,
    partner_next_std: th.Tensor,
    gamma: float,
) -> th.Tensor:
    """
    Bisimulation regulariser of DBD, eq. (3):

    ``mean_i ( ‖s_i − s'_i‖₁ − (1 − γ)|r_i − r'_i| − γ·W2(P̂(·|s_i, a_i), P̂(·|s'_i, a'_i)) )²``

    Row ``i`` of every argument describes the pair (state ``i``, its partner); the caller forms the
    partners, e.g. with a random permutation of the flattened batch. ``latent`` is the reparameterised
    posterior sample, so gradients flow into it (and into ``partner_latent``); the target part
    (reward difference and transition distance) is detached here, as in DBC.

    :param latent: Stochastic latent states ``s``, shape ``(N, Z)``.
    :param partner_latent: Partner latent states ``s'``, shape ``(N, Z)``.
    :param reward: Rewards ``r`` obtained from ``s``, shape ``(N,)``.
    :param partner_reward: Rewards ``r'`` obtained from ``s'``, shape ``(N,)``.
    :param next_mean: Mean of the predicted next-state Gaussian from ``s``, shape ``(N, Z)``.
    :param next_std: Its standard deviation, shape ``(N, Z)``.
    :param partner_next_mean: Mean of the predicted next-state Gaussian from ``s'``, shape ``(N, Z)``.
    :param partner_next_std: Its standard deviation, shape ``(N, Z)``.
    :param gamma: Discount factor γ of the bisimulation metric, in ``[0, 1)``.
    :return: The scalar loss.
    """
    _check_ndim("latent", latent, 2, "(N, Z)")
    _check_same_shape("latent", latent, "partner_latent", partner_latent)
    _check_ndim("reward", reward, 1, "(N,)")
    _check_same_shape("reward", reward, "partner_reward", partner_reward)
    if reward.shape[0] != latent.shape[0]:
        raise ValueError(f"`reward` must have one entry per latent row: {reward.shape[0]} rewards for {latent.shape[0]} rows")
    for name, tensor in (
        ("next_mean", next_mean),
        ("next_std", next_std),
        ("partner_next_mean", partner_next_mean),
        ("partner_next_std", partner_next_std),
    ):
        _check_ndim(name, tensor, 2, "(N, Z)")
        if tensor.shape[0] != latent.shape[0]:
            raise ValueError(f"`{name}` must have {latent.shape[0]} rows like `latent`, got shape {tuple(tensor.shape)}")
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"`gamma` must be in [0, 1), got {gamma}")

    # ‖s − s'‖₁: the latent distance that is regularised (gradients flow here; zero at s = s')
    distance = th.linalg.vector_norm(latent - partner_latent, ord=1, dim=-1)
    with th.no_grad():
        # (1 − γ)|r − r'| + γ·W2(next, partner_next): the bisimulation target (eq. 2 with W1 → W2)
        reward_distance = (reward - partner_reward).abs()
        transition_distance = w2_diag_gaussian(next_mean, next_std, partner_next_mean, partner_next_std)
        target = (1.0 - gamma) * reward_distance + gamma * transition_distance
    return (distance - target).pow(2).mean()


def kl_loss(
    posterior_mean: th.Tensor,
    posterior_std: th.Tensor,
    prior_mean: th.Tensor,
    prior_std: th.Tensor,
    free_nats: float,
    balance: float = 0.5,
) -> tuple[th.Tensor, th.Tensor]:
    """
    KL(posterior ‖ prior) term of the ELBO (DBD eq. 1), summed over latent dimensions and averaged over
    the batch, with Dreamer-v1 free nats: the *batch mean* is clamped from below at ``free_nats``, so no
    gradient flows while the model already spends fewer nats than that.

    With ``balance = α ≠ 0.5`` the term is DreamerV2's KL balancing (Hafner et al. 2021, "Mastering Atari with
    Discrete World Models", §2.2), ``α·max(KL(sg(q) ‖ p), F) + (1 − α)·max(KL(q ‖ sg(p)), F)``: the same value,
    but the prior is trained toward the posterior with weight ``α`` and the posterior regularised toward the prior
    with weight ``1 − α`` (DreamerV2 uses ``α = 0.8``). ``α = 0.5`` is the plain KL (Dreamer v1).

    :param posterior_mean: Posterior means, shape ``(..., Z)``.
    :param posterior_std: Posterior standard deviations, shape ``(..., Z)``.
    :param prior_mean: Prior means, shape ``(..., Z)``.
    :param prior_std: Prior standard deviations, shape ``(..., Z)``.
    :param free_nats: The floor ``F`` on the batch-mean KL.
    :param balance: Weight ``α`` of the prior's side, in ``[0, 1]`` (0.5: plain KL).
    :return: ``(loss, kl)``: the clamped loss and the unclamped batch-mean KL (for logging), both scalars.
    """
    for name, tensor in (("posterior_std", posterior_std), ("prior_mean", prior_mean), ("prior_std", prior_std)):
        _check_same_shape("posterior_mean", posterior_mean, name, tensor)
    if not 0.0 <= balance <= 1.0:
        raise ValueError(f"`balance` must be in [0, 1], got {balance}")

    def mean_kl(post_mean, post_std, pri_mean, pri_std) -> th.Tensor:
        return kl_divergence(Normal(post_mean, post_std), Normal(pri_mean, pri_std)).sum(dim=-1).mean()

    if balance == 0.5:
        kl = mean_kl(posterior_mean, posterior_std, prior_mean, prior_std)
        return th.clamp(kl, min=free_nats), kl
    prior_side = mean_kl(posterior_mean.detach(), posterior_std.detach(), prior_mean, prior_std)
    posterior_side = mean_kl(posterior_mean, posterior_std, prior_mean.detach(), prior_std.detach())
    loss = balance * th.clamp(prior_side, min=free_nats) + (1.0 - balance) * th.clamp(posterior_side, min=free_nats)
    return loss, prior_side.detach()  # both sides have the KL's value


def lambda_return(
    rewards: th.Tensor,
    values: th.Tensor,
    continues: th.Tensor,
    td_lambda: float,
) -> th.Tensor:
    """
    TD(λ) returns over an imagined trajectory (Dreamer eq. 6), computed backwards in time:

    ``G_k = r_k + c_k·((1 − λ)·v_{k+1} + λ·G_{k+1})``, with ``G_H = v_H``.

    Time is the first dimension. ``r_k`` and ``c_k`` belong to the transition from state ``k`` to ``k+1``
    (``c_k`` is the discount γ times the probability that the episode continues).

    :param rewards: Rewards ``r_0 … r_{H-1}``, shape ``(H, N)``.
    :param values: Values ``v_0 … v_H`` of the states, shape ``(H + 1, N)``.
    :param continues: Discounts ``c_0 … c_{H-1}``, shape ``(H, N)``.
    :param td_lambda: λ in ``[0, 1]``: 0 gives one-step TD targets, 1 Monte-Carlo returns bootstrapped at ``H``.
    :return: The returns ``G_0 … G_{H-1}``, shape ``(H, N)``.
    """
    _check_same_shape("rewards", rewards, "continues", continues)
    if values.shape[0] != rewards.shape[0] + 1 or values.shape[1:] != rewards.shape[1:]:
        raise ValueError(
            f"`values` must have shape (H + 1, N) = {(rewards.shape[0] + 1, *rewards.shape[1:])}, got {tuple(values.shape)}"
        )
    next_return = values[-1]
    returns = []
    for k in reversed(range(rewards.shape[0])):
        next_return = rewards[k] + continues[k] * ((1.0 - td_lambda) * values[k + 1] + td_lambda * next_return)
        returns.append(next_return)
    return th.stack(returns[::-1])


def _mean_over_counted_predictions(
    predictions: th.Tensor, is_first: th.Tensor, step_error: Callable[[int, th.Tensor], th.Tensor]
) -> th.Tensor:
    """
    Mean of an open-loop loss over the predictions :func:`open_loop_masks` counts (0 when none counts).

    :param predictions: The open-loop predictions, shape ``(K, B, T, ...)``: their first dimension gives the horizon
        and their dtype and device the result's.
    :param is_first: 1.0 where a new episode starts, shape ``(B, T)``.
    :param step_error: Maps ``k`` and its mask ``(B, T)`` to the errors of the ``k``-step predictions, shape ``(B, T)``.
    """
    total = predictions.new_zeros(())
    count = predictions.new_zeros(())
    for k, valid in enumerate(open_loop_masks(is_first, predictions.shape[0]), start=1):
        total = total + (step_error(k, valid) * valid).sum()
        count = count + valid.sum()
    return total / count.clamp(min=1.0)


def open_loop_masks(is_first: th.Tensor, horizon: int) -> list[th.Tensor]:
    """
    Which open-loop predictions of a window count: entry ``k − 1`` is 1.0 at ``t`` where ``t + k`` is inside the window
    and no episode starts in ``(t, t + k]`` (a rollout from ``t`` knows nothing of resets).

    :param is_first: 1.0 where a new episode starts, shape ``(B, T)``.
    :param horizon: Open-loop steps ``K``.
    :return: ``K`` masks, each of shape ``(B, T)``.
    """
    masks = []
    valid = th.ones_like(is_first)
    for k in range(1, horizon + 1):
        valid = valid * shift_left(1.0 - is_first, k)
        masks.append(valid)
    return masks


def self_prediction_loss(predicted_embeddings: th.Tensor, embeddings: th.Tensor, is_first: th.Tensor) -> th.Tensor:
    """
    Self-predictive representation loss (SimSiam's negative cosine similarity with a stop-gradient target, Chen & He
    2021, as EfficientZero's temporal consistency, Ye et al. 2021): ``1 − cos(ê, sg(e))`` between the embedding of
    ``o_{t+k}`` predicted ``k`` steps open-loop from the model state at ``t`` and the encoder's own embedding of
    ``o_{t+k}``. Predicting what the encoder will see next asks the state for how the scene moves (which way the pole
    leans, not only how far), what a reward alone never asks for when it is symmetric.

    The target is centred on the batch's mean embedding, ``e − mean_{b,t}(e)``, so that the cosine measures what tells
    observations apart and not the part all embeddings share (after a ReLU every embedding is non-negative, and the
    cosine between two raw embeddings is high whatever they show). Row ``k − 1`` of ``predicted_embeddings`` holds, at
    time ``t``, the prediction for ``t + k``; it counts where :func:`open_loop_masks` says so. No gradient reaches
    ``embeddings`` (the target).

    :param predicted_embeddings: Predicted embeddings, shape ``(K, B, T, E)``.
    :param embeddings: The encoder's embeddings of the window, shape ``(B, T, E)``.
    :param is_first: 1.0 where a new episode starts, shape ``(B, T)``.
    :return: The mean of ``1 − cos`` over all counted predictions, in ``[0, 2]`` (0 when none counts).
    """
    _check_ndim("predicted_embeddings", predicted_embeddings, 4, "(K, B, T, E)")
    _check_ndim("embeddings", embeddings, 3, "(B, T, E)")
    _check_ndim("is_first", is_first, 2, "(B, T)")
    if predicted_embeddings.shape[1:] != embeddings.shape or embeddings.shape[:2] != is_first.shape:
        raise ValueError(
            f"`predicted_embeddings` (K, B, T, E), `embeddings` (B, T, E) and `is_first` (B, T) must agree, got "
            f"{tuple(predicted_embeddings.shape)}, {tuple(embeddings.shape)} and {tuple(is_first.shape)}"
        )
    target = embeddings.detach()
    target = target - target.mean(dim=(0, 1))

    def step_error(k: int, _valid: th.Tensor) -> th.Tensor:
        return 1.0 - F.cosine_similarity(predicted_embeddings[k - 1], shift_left(target, k), dim=-1)  # [B, T]

    return _mean_over_counted_predictions(predicted_embeddings, is_first, step_error)


def n_step_returns(rewards: th.Tensor, is_first: th.Tensor, horizon: int, gamma: float) -> tuple[th.Tensor, th.Tensor]:
    """
    The discounted sum of the ``horizon`` rewards that followed each state of a window in the data,
    ``G_t = Σ_{j=1..H} γ^(j−1) r_j'`` with ``r_j'`` the reward stored at ``t + j`` (the reward of ``a_{t+j−1}``), and
    where it is known: ``t + H`` inside the window and no episode start in ``(t, t + H]``.

    :param rewards: Rewards as stored, ``r_{t−1}`` at ``t``, shape ``(B, T)``.
    :param is_first: 1.0 where a new episode starts, shape ``(B, T)``.
    :param horizon: Rewards summed ``H >= 1``.
    :param gamma: Discount, in ``[0, 1]``.
    :return: ``(returns, known)``, both of shape ``(B, T)`` (returns 0 where not known).
    """
    _check_ndim("rewards", rewards, 2, "(B, T)")
    _check_same_shape("rewards", rewards, "is_first", is_first)
    if horizon < 1:
        raise ValueError(f"`horizon` must be >= 1, got {horizon}")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"`gamma` must be in [0, 1], got {gamma}")
    masks = open_loop_masks(is_first, horizon)
    returns = sum(gamma**j * shift_left(rewards, j + 1) for j in range(horizon))
    return returns * masks[-1], masks[-1]


def shift_left(sequence: th.Tensor, steps: int) -> th.Tensor:
    """
    :param sequence: A batch of sequences, shape ``(B, T, ...)``.
    :param steps: Shift ``k >= 0``.
    :return: ``sequence[:, t + k]`` at ``t``, zero where ``t + k >= T``; same shape.
    """
    if steps == 0:
        return sequence
    shifted = sequence[:, steps:]
    padding = sequence.new_zeros((sequence.shape[0], min(steps, sequence.shape[1]), *sequence.shape[2:]))
    return th.cat([shifted, padding], dim=1)


def tanh_gaussian_log_prob(distribution: Normal, pre_tanh: th.Tensor) -> th.Tensor:
    """
    Log-density of ``a = tanh(u)``, ``u ~ distribution``, summed over action dimensions:
    ``log N(u) − Σ log(1 − tanh²(u))``, with ``log(1 − tanh²(u)) = 2·(log 2 − u − softplus(−2u))`` for stability.

    :param distribution: The Gaussian over pre-tanh actions, batch shape ``(N, A)``.
    :param pre_tanh: Pre-tanh samples ``u``, shape ``(N, A)``.
    :return: ``log π(a)``, shape ``(N,)``.
    """
    log_det = 2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))
    return (distribution.log_prob(pre_tanh) - log_det).sum(dim=-1)


def return_range(returns: th.Tensor, low: float = 0.05, high: float = 0.95) -> th.Tensor:
    """
    Spread of the returns between two quantiles (DreamerV3's return scale, Hafner et al. 2023, eq. 7), used to
    normalise the actor's objective so that its weight against the entropy bonus does not depend on the reward scale.

    :param returns: λ-returns, any shape.
    :param low: Lower quantile.
    :param high: Upper quantile.
    :return: ``quantile(high) − quantile(low)``, a scalar (no gradient).
    """
    if not 0.0 <= low < high <= 1.0:
        raise ValueError(f"Need 0 <= low < high <= 1, got low={low}, high={high}")
    flat = returns.detach().flatten().float()
    quantiles = th.quantile(flat, flat.new_tensor([low, high]))  # one sort for both quantiles
    return quantiles[1] - quantiles[0]


def symlog(x: th.Tensor) -> th.Tensor:
    """
    ``sign(x)·log(1 + |x|)`` (DreamerV3, Hafner et al. 2023, eq. 9): compresses large magnitudes so that a network
    can regress onto returns of any scale; the inverse of :func:`symexp`.

    :param x: Any shape.
    :return: Same shape.
    """
    return th.sign(x) * th.log1p(x.abs())


def symexp(x: th.Tensor) -> th.Tensor:
    """
    ``sign(x)·(exp(|x|) − 1)``, the inverse of :func:`symlog`.

    :param x: Any shape.
    :return: Same shape.
    """
    return th.sign(x) * th.expm1(x.abs())
