"""The bisimulation term of the world model: pairs of states from a batch of windows, scored by DBD's eq. (3)."""

import torch as th

from sb3_dbd.losses import bisimulation_loss
from sb3_dbd.type_aliases import RSSMState, SequenceReplayBufferSamples
from sb3_dbd.world_model import RSSM

__all__ = ["BISIM_LATENTS", "BISIM_PAIRINGS", "bisimulation_term"]

#: How a partner's next state is predicted: under the row's own action (the paper) or the partner's (DBC's code).
BISIM_PAIRINGS = ("same_action", "own_action")
#: Latent the bisimulation loss regularises: the posterior sample (the paper) or the posterior mean.
BISIM_LATENTS = ("sample", "mean")


def bisimulation_term(
    rssm: RSSM,
    posterior: RSSMState,
    prior_mean: th.Tensor,
    prior_std: th.Tensor,
    batch: SequenceReplayBufferSamples,
    gamma: float,
    pairing: str = "same_action",
    latent: str = "sample",
    reward_scale: float = 1.0,
) -> th.Tensor:
    """
    Eq. (3) over pairs formed by a random permutation of all ``(b, t)`` states that have a successor in the same
    episode. For state ``s_t`` the reward is ``r_t`` (stored at ``t + 1``) and the next-state Gaussian is the prior
    ``p(s_{t+1} | f(h_t, s_t, a_t))``.

    :param rssm: The RSSM, to predict a partner's next state under the row's action (``pairing="same_action"``).
    :param posterior: Posterior states of the windows, ``(B, T, ·)``.
    :param prior_mean: Prior means ``p(s_t | h_t)``, shape ``(B, T, Z)``.
    :param prior_std: Prior standard deviations, shape ``(B, T, Z)``.
    :param batch: The windows.
    :param gamma: Discount ``c_T`` of the metric, in ``[0, 1)``.
    :param pairing: One of :data:`BISIM_PAIRINGS`.
    :param latent: One of :data:`BISIM_LATENTS`.
    :param reward_scale: Factor ``k`` on the rewards in the metric.
    :return: The scalar loss.
    """
    has_next = batch.is_first[:, 1:] == 0  # [B, T-1]
    stoch = posterior.stoch[:, :-1][has_next]  # [N, Z]: the state the dynamics continue from
    regularised = stoch if latent == "sample" else posterior.mean[:, :-1][has_next]
    reward = reward_scale * batch.rewards[:, 1:][has_next]  # [N]
    action = batch.actions[:, 1:][has_next]  # [N, A]: a_t, stored with o_{t+1}
    next_mean, next_std = prior_mean[:, 1:][has_next], prior_std[:, 1:][has_next]
    permutation = th.randperm(regularised.shape[0], device=regularised.device)
    if pairing == "same_action":
        with th.no_grad():
            deter = posterior.deter[:, :-1][has_next]
            partner_deter = rssm.transition(deter[permutation], stoch[permutation], action)
            partner_next_mean, partner_next_std = rssm.prior(partner_deter)
    else:
        partner_next_mean, partner_next_std = next_mean[permutation], next_std[permutation]
    return bisimulation_loss(
        regularised,
        regularised[permutation],
        reward,
        reward[permutation],
        next_mean,
        next_std,
        partner_next_mean,
        partner_next_std,
        gamma,
    )
