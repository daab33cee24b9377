"""The bisimulation term of the world model: pairs of states from a batch of windows, scored by DBD's eq. (3)."""

from collections.abc import Callable

import torch as th

from sb3_dbd.losses import bisimulation_loss
from sb3_dbd.type_aliases import RSSMState, SequenceReplayBufferSamples
from sb3_dbd.world_model import RSSM

#: The reward head: features ``[s, h]`` of shape ``(N, F)`` to predicted rewards ``(N,)``.
RewardHead = Callable[[th.Tensor], th.Tensor]

__all__ = ["BISIM_LATENTS", "BISIM_PAIRINGS", "bisimulation_term"]

#: How a partner's next state is predicted: under its own stored action (DBC's released code, the default) or under the
#: row's action (the paper).
BISIM_PAIRINGS = ("own_action", "same_action")
#: Latent the bisimulation loss regularises: the posterior mean (the default) or the posterior sample (the paper).
BISIM_LATENTS = ("mean", "sample")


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
) -> th.Tensor:
    """
    Eq. (3) over pairs formed by a random permutation of all ``(b, t)`` states that have a successor in the same
    episode. For state ``s_t`` the reward is ``r_t`` (stored at ``t + 1``) and the next-state Gaussian is the prior
    ``p(s_{t+1} | f(h_t, s_t, a_t))``.

    With ``pairing="same_action"`` both states of a pair take the row's action ``a_i``, as eq. (3) is written. The
    partner's next state under ``a_i`` is predicted by the RSSM, and so is its reward under ``a_i``, which was never
    observed: the reward head at the partner's predicted next state ``[E s', h']``. The row's own reward is the stored
    one. With ``pairing="own_action"`` every state keeps its stored action, reward and next state (DBC's code).

    :param rssm: The RSSM, to predict a partner's next state under the row's action (``pairing="same_action"``).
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
        if reward_head is None:
            raise ValueError(
                'bisimulation_term: pairing="same_action" needs the `reward_head` to predict the partner\'s reward'
            )
        with th.no_grad():
            deter = posterior.deter[:, :-1][has_next]
            partner_deter = rssm.transition(deter[permutation], stoch[permutation], action)
            partner_next_mean, partner_next_std = rssm.prior(partner_deter)
            partner_reward = reward_scale * reward_head(th.cat([partner_next_mean, partner_deter], dim=-1))
    else:
        partner_next_mean, partner_next_std = next_mean[permutation], next_std[permutation]
        partner_reward = reward[permutation]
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
    )
