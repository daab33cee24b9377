"""Named tuples exchanged between the buffer, the world model and the algorithm."""

from typing import NamedTuple

import numpy as np
import torch as th


class SequenceReplayBufferSamples(NamedTuple):
    """
    A batch of ``(batch_size, sequence_length)`` windows. Entry ``t`` holds the observation ``o_t`` together
    with the action that led to it and the reward received on arrival (Dreamer's layout), so each
    observation is stored once.

    :param observations: ``o_t``, shape ``(B, T, *obs_shape)``; uint8 for images.
    :param actions: ``a_{t-1}`` scaled to ``[-1, 1]``, shape ``(B, T, action_dim)``; zeros where ``is_first``.
    :param rewards: ``r_{t-1}``, the reward of the transition into ``o_t``, shape ``(B, T)``; 0 where ``is_first``.
    :param is_first: 1.0 where ``o_t`` is the first observation of an episode, shape ``(B, T)``.
    :param is_terminal: 1.0 where ``o_t`` is terminal (``terminated``, not ``truncated``), shape ``(B, T)``.
    """

    observations: th.Tensor
    actions: th.Tensor
    rewards: th.Tensor
    is_first: th.Tensor
    is_terminal: th.Tensor


class RSSMState(NamedTuple):
    """
    State of the recurrent state-space model, with or without a time dimension.

    :param deter: Deterministic GRU state ``h``, shape ``(..., deter_size)``.
    :param stoch: Stochastic state sample ``s``, shape ``(..., stoch_size)``.
    :param mean: Mean of the Gaussian ``s`` was drawn from, shape ``(..., stoch_size)``.
    :param std: Its standard deviation, shape ``(..., stoch_size)``.
    """

    deter: th.Tensor
    stoch: th.Tensor
    mean: th.Tensor
    std: th.Tensor


#: Recurrent latent carried by ``predict``: ``(h_t, s_t, a_t)`` as numpy arrays with the env batch first,
#: shapes ``(n_envs, deter_size)``, ``(n_envs, stoch_size)``, ``(n_envs, action_dim)``; ``a_t`` in ``[-1, 1]``.
LatentState = tuple[np.ndarray, np.ndarray, np.ndarray]
