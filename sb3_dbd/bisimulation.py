"""The bisimulation term of the world model: pairs of states from a batch of windows, scored by DBD's eq. (3)."""

from collections.abc import Callable

import torch as th

from sb3_dbd.losses import (
    BISIMULATION_DISTANCES,
    LATENT_NORMALIZATIONS,
    bisimulation_loss,
    normalize_gaussian,
    normalize_latent,
)
from sb3_dbd.type_aliases import RSSMState, SequenceReplayBufferSamples
from sb3_dbd.world_model import RSSM

#: The reward head: features ``[s, h]`` of shape ``(N, F)`` to predicted rewards ``(N,)``.
RewardHead = Callable[[th.Tensor], th.Tensor]

__all__ = [
    "BISIM_DISTANCES",
    "BISIM_LATENTS",
    "BISIM_NORMALIZATIONS",
    "BISIM_PAIRINGS",
    "BISIM_TARGETS",
    "bisimulation_term",
]

#: How a partner's next state is predicted: under its own stored action (DBC's released code, the default) or under the
#: row's action (the paper).
BISIM_PAIRINGS = ("own_action", "same_action")
#: Latent the bisimulation loss regularises: the posterior mean (the default) or the posterior sample (the paper).
BISIM_LATENTS = ("mean", "sample")
#: The state the target's next-state Gaussian is predicted from: the posterior sample (the default, the prior that
#: filtering produced) or the posterior mean (a deterministic target: two equal states have a zero transition distance).
BISIM_TARGETS = ("sample", "mean")
#: Coordinates the metric is computed in (:func:`~sb3_dbd.losses.normalize_latent`): the latent as it is (the default),
#: LayerNorm without affine parameters (DBC's released encoder), or capped at an L2 norm (Kemertas & Aumentado-Armstrong).
BISIM_NORMALIZATIONS = LATENT_NORMALIZATIONS
#: Distances of the metric: L1 and W2 (the default, eq. 3) or SimSR's cosine distance (Zang et al. 2022).
BISIM_DISTANCES = BISIMULATION_DISTANCES


def _next_state(rssm: RSSM, deter: th.Tensor, state: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """
    :return: ``(h', mean, std)``: ``h' = f(h, s, a)`` and the prior ``p(s' | h')``, without gradients; inputs ``(N, ·)``.
    """
    with th.no_grad():
        next_deter = rssm.transition(deter, state, action)
        return next_deter, *rssm.prior(next_deter)


def bisimulation_term(
    rssm: RSSM,
    posterior: RSSMState,
    prior_mean: th.Tensor,
    prior_std: th.Tensor,
    batch: SequenceReplayBufferSamples,
    gamma: float,
    pairing: str = "own_action",
    latent: str = "mean",
    reward_scale: float = 100.0,
    reward_head: RewardHead | None = None,
    target: str = "sample",
    normalization: str = "none",
    max_norm: float | None = None,
    distance: str = "l1",
) -> th.Tensor:
    """
    Eq. (3) over pairs formed by a random permutation of all ``(b, t)`` states that have a successor in the same
    episode. For state ``s_t`` the reward is ``r_t`` (stored at ``t + 1``) and the next-state Gaussian is the prior
    ``p(s_{t+1} | f(h_t, s_t, a_t))``.

    With ``pairing="same_action"`` both states of a pair take the row's action ``a_i``, as eq. (3) is written. The
    partner's next state under ``a_i`` is predicted by the RSSM, and so is its reward under ``a_i``, which was never
    observed: the reward head at the partner's predicted next state ``[E s', h']``. The row's own reward is the stored
    one. With ``pairing="own_action"`` every state keeps its stored action, reward and next state (DBC's code).

    With ``target="mean"`` every next-state Gaussian is the prior at ``f(h_t, μ_t, a_t)``, the transition of the
    posterior mean (the partner's too, under either pairing), instead of the filter's prior from the posterior sample.
    With a ``normalization``, the regularised latents are mapped by :func:`~sb3_dbd.losses.normalize_latent` and each
    next-state Gaussian by the map of its own mean (:func:`~sb3_dbd.losses.normalize_gaussian`) before the distances.

    :param rssm: The RSSM, to predict a partner's next state under the row's action (``pairing="same_action"``) and
        the next states of ``target="mean"``.
    :param posterior: Posterior states of the windows, ``(B, T, ·)``.
    :param prior_mean: Prior means ``p(s_t | h_t)``, shape ``(B, T, Z)``.
    :param prior_std: Prior standard deviations, shape ``(B, T, Z)``.
    :param batch: The windows.
    :param gamma: Discount ``c_T`` of the metric, in ``[0, 1)``.
    :param pairing: One of :data:`BISIM_PAIRINGS`.
    :param latent: One of :data:`BISIM_LATENTS`.
    :param reward_scale: Factor ``k`` on the rewards in the metric.
    :param reward_head: The world model's reward head, to predict a partner's reward under the row's action; needed
        with ``pairing="same_action"``.
    :param target: One of :data:`BISIM_TARGETS`.
    :param normalization: One of :data:`BISIM_NORMALIZATIONS`.
    :param max_norm: The radius ``R > 0`` of ``normalization="max_norm"``.
    :param distance: One of :data:`BISIM_DISTANCES`.
    :return: The scalar loss.
    """
    if target not in BISIM_TARGETS:
        raise ValueError(f"bisimulation_term: `target` must be one of {BISIM_TARGETS}, got {target!r}")
    has_next = batch.is_first[:, 1:] == 0  # [B, T-1]
    deter = posterior.deter[:, :-1][has_next]  # [N, deter]
    sample, mean = posterior.stoch[:, :-1][has_next], posterior.mean[:, :-1][has_next]  # [N, Z]
    regularised = sample if latent == "sample" else mean
    start = sample if target == "sample" else mean  # the state the dynamics continue from
    reward = reward_scale * batch.rewards[:, 1:][has_next]  # [N]
    action = batch.actions[:, 1:][has_next]  # [N, A]: a_t, stored with o_{t+1}
    if target == "sample":
        next_mean, next_std = prior_mean[:, 1:][has_next], prior_std[:, 1:][has_next]
    else:
        _, next_mean, next_std = _next_state(rssm, deter, mean, action)
    permutation = th.randperm(regularised.shape[0], device=regularised.device)
    if pairing == "same_action":
        if reward_head is None:
            raise ValueError(
                'bisimulation_term: pairing="same_action" needs the `reward_head` to predict the partner\'s reward'
            )
        partner_deter, partner_next_mean, partner_next_std = _next_state(rssm, deter[permutation], start[permutation], action)
        with th.no_grad():
            partner_reward = reward_scale * reward_head(th.cat([partner_next_mean, partner_deter], dim=-1))
    else:
        partner_next_mean, partner_next_std = next_mean[permutation], next_std[permutation]
        partner_reward = reward[permutation]
    regularised, _ = normalize_latent(regularised, normalization, max_norm)
    next_mean, next_std = normalize_gaussian(next_mean, next_std, normalization, max_norm)
    partner_next_mean, partner_next_std = normalize_gaussian(partner_next_mean, partner_next_std, normalization, max_norm)
    return bisimulation_loss(
        regularised,
        regularised[permutation],
        reward,
        partner_reward,
        next_mean,
        next_std,
        partner_next_mean,
        partner_next_std,
        gamma,
        distance=distance,
    )
