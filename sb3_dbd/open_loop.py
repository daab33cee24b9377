"""Open-loop prediction error of the world model: how well imagination follows the real environment.

The behaviour is learned only from imagined rollouts (Dreamer §3): the prior ``p(s_t | h_t)`` is rolled forward
with the actor's actions, and the reward head and critic are read off those imagined states. A representation can
hold the state (a high :func:`~sb3_dbd.metrics.linear_probe_r2`) while its prior cannot predict it, and then the
actor learns from rewards that never happen. :func:`open_loop_error` measures this on replayed sequences: it filters
the posterior over ``context`` real observations, then rolls the prior forward under the *recorded* actions for
``horizon`` steps, exactly as imagination does, and compares the predicted rewards with the real ones. It also
reports :func:`latent_signal_to_noise`: a stochastic state whose means lie closer together than its samples' noise
reaches gives imagination nothing to roll forward but the noise.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch as th

from sb3_dbd.world_model import WorldModel

if TYPE_CHECKING:
    from sb3_dbd.buffers import SequenceReplayBuffer
    from sb3_dbd.dbd import DBD

__all__ = ["OpenLoopError", "latent_signal_to_noise", "open_loop_error", "preserved_random_state"]


@contextmanager
def preserved_random_state(device: th.device) -> Iterator[None]:
    """Run a block with the global NumPy and torch random states (CPU and ``device``) restored afterwards."""
    numpy_state = np.random.get_state()
    try:
        with th.random.fork_rng(devices=[device.index or 0] if device.type == "cuda" else []):
            yield
    finally:
        np.random.set_state(numpy_state)


class OpenLoopError(NamedTuple):
    """
    Errors of the reward predicted ``k = 1 … H`` steps after the last filtered observation.

    :param open_loop_reward: Mean ``|r̂ − r|`` of the prior rollout under the recorded actions, shape ``(H,)``.
    :param filtered_reward: Mean ``|r̂ − r|`` of the posterior (every observation seen) at the same steps, ``(H,)``.
    :param reward_spread: Mean ``|r − median(r)|`` of the true rewards at those steps: the error of the best constant
        prediction (the median reward), the scale the two errors above are read against. A prediction that knows
        nothing of the reward (independent of it) errs at least this much in expectation.
    :param latent: Mean L1 distance between the open-loop prior mean and the posterior mean at each step, divided by
        the mean L1 distance between posterior means of random pairs of states, shape ``(H,)``: 0 tracks the
        posterior exactly, about 1 is no closer than a random state.
    :param n_windows: Number of sequences the errors average over (steps after an episode start are left out).
    :param latent_signal_to_noise: :func:`latent_signal_to_noise` of the posterior over all steps of the windows: the
        mean L1 distance between the posterior means of random pairs of states over the L1 norm of the noise of a
        posterior sample. Below about 1 the sampled stochastic state, which the transition and the heads read, is more
        noise than state, and imagination, which rolls such samples forward, cannot follow the environment.
    """

    open_loop_reward: np.ndarray
    filtered_reward: np.ndarray
    reward_spread: np.ndarray
    latent: np.ndarray
    n_windows: int
    latent_signal_to_noise: float

    def relative_reward_error(self, steps: int) -> float:
        """
        :param steps: Open-loop steps ``k``, at most the horizon.
        :return: The open-loop reward error over steps ``1 … k`` divided by the reward spread over the same steps:
            1 or more in expectation for a prior that knows nothing of the rewards (no better than the best constant),
            0 for a perfect one. NaN where every true reward at those steps is the median (a sparse task's windows
            that never reach a reward): there is nothing beyond a constant to predict, and no scale to read against.
        """
        if not 1 <= steps <= len(self.open_loop_reward):
            raise ValueError(f"steps must be in [1, {len(self.open_loop_reward)}] (the horizon), got {steps}")
        spread = float(self.reward_spread[:steps].sum())
        return float(self.open_loop_reward[:steps].sum() / spread) if spread > 0 else float("nan")

    def summary(self) -> dict[str, float]:
        """
        :return: The reward errors averaged over the horizon (``open_loop_reward_error``, ``filtered_reward_error``,
            ``reward_spread``), the latent error after the last step (``open_loop_latent_error``) and
            ``latent_signal_to_noise``.
        """
        return dict(
            open_loop_reward_error=float(self.open_loop_reward.mean()),
            filtered_reward_error=float(self.filtered_reward.mean()),
            reward_spread=float(self.reward_spread.mean()),
            open_loop_latent_error=float(self.latent[-1]),
            latent_signal_to_noise=self.latent_signal_to_noise,
        )


def open_loop_error(
    model: DBD,
    n_windows: int = 64,
    context: int = 5,
    horizon: int | None = None,
    sample: bool = True,
    buffer: SequenceReplayBuffer | None = None,
) -> OpenLoopError:
    """
    Open-loop prediction error of ``model``'s world model on windows drawn from its replay buffer (or ``buffer``).

    The windows and latent samples are drawn from the current NumPy and torch random states, which are restored
    afterwards: measuring during training (e.g. from a callback) does not change what training does next.

    :param model: A trained :class:`~sb3_dbd.DBD` or :class:`~sb3_dbd.Dreamer` with a filled replay buffer.
    :param n_windows: Number of sequences to draw.
    :param context: Observations filtered before the open-loop rollout starts (at least 1).
    :param horizon: Open-loop steps ``H`` (default: the model's ``imagination_horizon``).
    :param sample: Roll forward samples of the prior, as imagination does (default), or its means: the error of the
        prior's mean prediction, without the noise of its samples.
    :param buffer: The sequences to draw from (default: the model's replay buffer), e.g. held-out data.
    :return: The errors as an :class:`OpenLoopError`.
    :raises ValueError: If ``context`` or ``horizon`` is below 1, or the buffer holds no window of
        ``context + horizon`` steps.
    """
    horizon = model.imagination_horizon if horizon is None else horizon
    if context < 1 or horizon < 1:
        raise ValueError(f"context and horizon must be at least 1, got context={context}, horizon={horizon}")
    with preserved_random_state(model.device):
        return _open_loop_error(model, model.replay_buffer if buffer is None else buffer, n_windows, context, horizon, sample)


@th.no_grad()
def _open_loop_error(
    model: DBD, buffer: SequenceReplayBuffer, n_windows: int, context: int, horizon: int, sample: bool
) -> OpenLoopError:
    time_indices, env_indices = buffer.window_indices(n_windows, context + horizon)
    batch = buffer._get_samples((time_indices, env_indices), env=model._vec_normalize_env)
    world_model, rssm = model.world_model, model.world_model.rssm
    was_training = model.policy.training
    model.policy.set_training_mode(False)
    try:
        embed = world_model.embed(model.policy.preprocess(batch.observations))
        posterior, _, _ = rssm.observe(embed, batch.actions, batch.is_first)
        deter, stoch = posterior.deter[:, context - 1], posterior.stoch[:, context - 1]
        predicted_rewards, prior_means = [], []
        for step in range(context, context + horizon):
            deter = rssm.transition(deter, stoch, batch.actions[:, step])
            mean, std = rssm.prior(deter)
            stoch = mean + std * th.randn_like(std) if sample else mean
            predicted_rewards.append(world_model.reward(th.cat([stoch, deter], dim=-1)))
            prior_means.append(mean)
    finally:
        model.policy.set_training_mode(was_training)
    future = slice(context, context + horizon)
    rewards = batch.rewards[:, future]  # [B, H]: r_{t-1} stored with o_t
    # A step counts while no episode has started since the rollout began (the rollout knows nothing of resets).
    valid = th.cumsum(batch.is_first[:, future], dim=1) == 0  # [B, H]
    open_loop = (th.stack(predicted_rewards, dim=1) - rewards).abs()
    filtered = (world_model.reward(WorldModel.features(posterior))[:, future] - rewards).abs()
    spread = (rewards - rewards[valid].median()).abs()
    posterior_mean = posterior.mean[:, future]  # [B, H, Z]
    latent_distance = (th.stack(prior_means, dim=1) - posterior_mean).abs().sum(-1)  # [B, H]
    flat = posterior.mean.flatten(0, 1)
    partner = th.randperm(flat.shape[0], device=flat.device)
    random_pair_distance = (flat - flat[partner]).abs().sum(-1).mean()

    def masked_mean(errors: th.Tensor) -> np.ndarray:
        count = valid.sum(dim=0).clamp(min=1)
        return ((errors * valid).sum(dim=0) / count).cpu().numpy()

    return OpenLoopError(
        open_loop_reward=masked_mean(open_loop),
        filtered_reward=masked_mean(filtered),
        reward_spread=masked_mean(spread),
        latent=masked_mean(latent_distance) / max(float(random_pair_distance), 1e-8),
        n_windows=n_windows,
        latent_signal_to_noise=float(latent_signal_to_noise(flat, posterior.std.flatten(0, 1), partner)),
    )


def latent_signal_to_noise(mean: th.Tensor, std: th.Tensor, partner: th.Tensor) -> th.Tensor:
    """
    How far apart the states of a diagonal-Gaussian latent are, relative to the noise of its samples: the mean L1
    distance ``‖μ_i − μ_{partner(i)}‖₁`` between the means of paired states, divided by the mean L1 norm of the
    sampling noise, ``E‖σ_i ⊙ ε‖₁ = √(2/π)·Σ_z σ_iz`` for ``ε ~ N(0, I)``.

    :param mean: Means, shape ``(N, Z)``.
    :param std: Standard deviations, shape ``(N, Z)``.
    :param partner: Index of each row's partner (e.g. a random permutation), shape ``(N,)``.
    :return: The ratio, a scalar tensor.
    :raises ValueError: On mismatched shapes.
    """
    if mean.ndim != 2 or mean.shape != std.shape or partner.shape != mean.shape[:1]:
        raise ValueError(
            f"Need mean and std of shape (N, Z) and partner of shape (N,), got {tuple(mean.shape)}, "
            f"{tuple(std.shape)} and {tuple(partner.shape)}"
        )
    signal = (mean - mean[partner]).abs().sum(-1).mean()
    noise = math.sqrt(2.0 / math.pi) * std.sum(-1).mean()
    return signal / noise.clamp(min=1e-12)
