"""Recurrent state-space model (RSSM) and the world model built around it (Dreamer v1, PlaNet)."""

from collections.abc import Callable

import torch as th
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn
from torch.nn import functional as F

from sb3_dbd.torch_layers import build_mlp
from sb3_dbd.type_aliases import RSSMState

__all__ = ["RSSM", "WorldModel"]


class RSSM(nn.Module):
    """
    Recurrent state-space model (Hafner et al., PlaNet; DBD §3.1) with diagonal Gaussian latents:

    - deterministic transition ``h_t = f(h_{t-1}, s_{t-1}, a_{t-1})`` (a GRU cell),
    - prior ``p(s_t | h_t)`` and posterior ``q(s_t | h_t, o_t)`` (MLPs on ``h_t`` and the observation embedding),
    - standard deviations ``softplus(x) + min_std``.

    :param action_dim: Action dimension.
    :param embed_dim: Width of the observation embedding.
    :param deter_size: Width of the deterministic state ``h``.
    :param stoch_size: Width of the stochastic state ``s``.
    :param hidden_size: Width of the hidden layers of the transition, prior and posterior.
    :param activation_fn: Activation class.
    :param min_std: Lower bound of the standard deviations (positive, so that the KL and W2 stay finite).
    :raises ValueError: If ``min_std`` is not positive.
    """

    def __init__(
        self,
        action_dim: int,
        embed_dim: int,
        deter_size: int = 200,
        stoch_size: int = 30,
        hidden_size: int = 200,
        activation_fn: type[nn.Module] = nn.ELU,
        min_std: float = 0.1,
    ):
        super().__init__()
        if not min_std > 0:
            raise ValueError(f"min_std must be positive (the KL of a zero std is infinite), got {min_std}")
        self.deter_size = deter_size
        self.stoch_size = stoch_size
        self.min_std = min_std
        self.transition_in = nn.Sequential(nn.Linear(stoch_size + action_dim, hidden_size), activation_fn())
        self.gru = nn.GRUCell(hidden_size, deter_size)
        self.prior_net = build_mlp(deter_size, [hidden_size], 2 * stoch_size, activation_fn)
        # The posterior's first layer acts on [h, embed]; split in two so the embedding part of a whole
        # sequence is computed in one matrix product outside the time loop.
        self.posterior_deter = nn.Linear(deter_size, hidden_size)
        self.posterior_embed = nn.Linear(embed_dim, hidden_size, bias=False)
        self.posterior_out = nn.Sequential(activation_fn(), nn.Linear(hidden_size, 2 * stoch_size))

    @property
    def feature_dim(self) -> int:
        """Width of the model state ``[s, h]`` fed to the heads."""
        return self.deter_size + self.stoch_size

    def initial(self, batch_size: int, device: th.device) -> tuple[th.Tensor, th.Tensor]:
        """:return: zero ``(h, s)`` of shapes ``(batch_size, deter_size)`` and ``(batch_size, stoch_size)``."""
        return th.zeros(batch_size, self.deter_size, device=device), th.zeros(batch_size, self.stoch_size, device=device)

    def _gaussian(self, raw: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        # In float32 also under bfloat16 autocast: the stds, KL and W2 need the precision.
        mean, std = raw.float().chunk(2, dim=-1)
        return mean, F.softplus(std) + self.min_std

    def transition(self, deter: th.Tensor, stoch: th.Tensor, action: th.Tensor) -> th.Tensor:
        """``h_t = f(h_{t-1}, s_{t-1}, a_{t-1})``; all inputs ``(N, ·)``, output ``(N, deter_size)``."""
        return self.gru(self.transition_in(th.cat([stoch, action], dim=-1)), deter)

    def prior(self, deter: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Mean and std of ``p(s_t | h_t)``, each ``(..., stoch_size)``."""
        return self._gaussian(self.prior_net(deter))

    def posterior(self, deter: th.Tensor, embed_part: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Mean and std of ``q(s_t | h_t, o_t)``; ``embed_part`` is ``posterior_embed(embed)``."""
        return self._gaussian(self.posterior_out(self.posterior_deter(deter) + embed_part))

    def filter_step(
        self,
        deter: th.Tensor,
        stoch: th.Tensor,
        action: th.Tensor,
        embed: th.Tensor,
        deterministic: bool = False,
    ) -> RSSMState:
        """
        One step of filtering (acting): transition then posterior.

        :param deter: ``h_{t-1}``, shape ``(N, deter_size)``.
        :param stoch: ``s_{t-1}``, shape ``(N, stoch_size)``.
        :param action: ``a_{t-1}``, shape ``(N, action_dim)``.
        :param embed: Embedding of ``o_t``, shape ``(N, embed_dim)``.
        :param deterministic: Use the posterior mean instead of a sample.
        :return: The posterior state at ``t``.
        """
        deter = self.transition(deter, stoch, action)
        mean, std = self.posterior(deter, self.posterior_embed(embed))
        stoch = mean if deterministic else mean + std * th.randn_like(std)
        return RSSMState(deter, stoch, mean, std)

    def observe(self, embed: th.Tensor, actions: th.Tensor, is_first: th.Tensor) -> tuple[RSSMState, th.Tensor, th.Tensor]:
        """
        Filter a batch of sequences. The state is reset to zeros (and the incoming action ignored) at the
        first step of each window and wherever ``is_first`` marks a new episode.

        :param embed: Observation embeddings, shape ``(B, T, embed_dim)``.
        :param actions: ``a_{t-1}`` for each step, shape ``(B, T, action_dim)``.
        :param is_first: 1.0 where a new episode starts, shape ``(B, T)``.
        :return: ``(posterior, prior_mean, prior_std)``: the posterior states ``(B, T, ·)`` (reparameterised
            samples) and the prior ``p(s_t | h_t)`` statistics ``(B, T, stoch_size)``.
        """
        batch_size, length = embed.shape[:2]
        embed_part = self.posterior_embed(embed)  # [B, T, hidden]
        keep = 1.0 - is_first.clone()
        keep[:, 0] = 0.0  # the state before a window is unknown: start from zeros
        keep = keep.unsqueeze(-1)  # [B, T, 1]
        deter, stoch = self.initial(batch_size, embed.device)
        noise = th.randn(length, batch_size, self.stoch_size, device=embed.device)
        states: list[RSSMState] = []
        for t in range(length):
            state = self._observe_step(deter, stoch, actions[:, t], keep[:, t], embed_part[:, t], noise[t])
            deter, stoch = state.deter, state.stoch
            states.append(state)
        posterior = RSSMState(*(th.stack(field, dim=1) for field in zip(*states, strict=True)))
        prior_mean, prior_std = self.prior(posterior.deter)
        return posterior, prior_mean, prior_std

    def imagine(
        self,
        deter: th.Tensor,
        stoch: th.Tensor,
        policy: Callable[[th.Tensor], th.Tensor],
        horizon: int,
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Roll the prior forward with actions from ``policy`` (reparameterised, so gradients reach the policy
        through the dynamics).

        :param deter: Start ``h``, shape ``(N, deter_size)``.
        :param stoch: Start ``s``, shape ``(N, stoch_size)``.
        :param policy: Maps the detached model state ``[s, h]`` ``(N, feature_dim)`` to actions ``(N, action_dim)``.
        :param horizon: Number of imagined steps ``H``.
        :return: ``(features, actions)``: model states ``[s, h]`` of shape ``(H + 1, N, feature_dim)`` (index 0
            is the start) and the actions taken, shape ``(H, N, action_dim)``.
        """
        noise = th.randn(horizon, *stoch.shape, device=stoch.device)
        features = [th.cat([stoch, deter], dim=-1)]
        actions = []
        for k in range(horizon):
            action = policy(features[-1].detach())
            deter, stoch = self._imagine_step(deter, stoch, action, noise[k])
            features.append(th.cat([stoch, deter], dim=-1))
            actions.append(action)
        return th.stack(features), th.stack(actions)

    def rollout(self, deter: th.Tensor, stoch: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """
        Roll the prior forward open-loop under given actions (as :meth:`imagine`, with the actions fixed).

        :param deter: Start ``h``, shape ``(N, deter_size)``.
        :param stoch: Start ``s``, shape ``(N, stoch_size)``.
        :param actions: Actions of the ``K`` steps, shape ``(K, N, action_dim)``.
        :return: Model states ``[s, h]`` after each step, shape ``(K, N, feature_dim)`` (the start is not included).
        """
        steps = iter(actions)
        features, _ = self.imagine(deter, stoch, lambda _features: next(steps), actions.shape[0])
        return features[1:]

    def _observe_step(
        self,
        deter: th.Tensor,
        stoch: th.Tensor,
        action: th.Tensor,
        keep: th.Tensor,
        embed_part: th.Tensor,
        noise: th.Tensor,
    ) -> RSSMState:
        """One step of :meth:`observe`: reset where ``keep`` is 0 ``(N, 1)``, transition, posterior sample."""
        deter = self.transition(deter * keep, stoch * keep, action * keep)
        mean, std = self.posterior(deter, embed_part)
        return RSSMState(deter, mean + std * noise, mean, std)

    def _imagine_step(
        self, deter: th.Tensor, stoch: th.Tensor, action: th.Tensor, noise: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """One step of :meth:`imagine`: transition, then a sample of the prior; returns ``(h, s)``."""
        deter = self.transition(deter, stoch, action)
        mean, std = self.prior(deter)
        return deter, mean + std * noise

    def compile_steps(self, **compile_kwargs) -> None:
        """
        Compile the per-step functions of :meth:`observe` and :meth:`imagine` with ``torch.compile`` (one graph per
        step, forward and backward, instead of one per sequence: short compile times, no unrolled loop). Parameters,
        ``state_dict`` and the random numbers drawn are unchanged, so the results equal the eager ones up to
        floating-point reassociation.

        :param compile_kwargs: Keyword arguments of ``torch.compile`` (e.g. ``mode="max-autotune"``).
        """
        self._observe_step = th.compile(self._observe_step, **compile_kwargs)  # type: ignore[method-assign]
        self._imagine_step = th.compile(self._imagine_step, **compile_kwargs)  # type: ignore[method-assign]


class WorldModel(nn.Module):
    """
    Decoder-free world model of DBD (§3.1): encoder, RSSM and a Gaussian reward head, plus an optional
    continuation head (for envs that terminate) and an optional observation decoder (Dreamer baseline and
    the hybrid).

    :param encoder: Observation encoder (``(N, *obs_shape) → (N, embed_dim)``).
    :param rssm: The recurrent state-space model.
    :param reward_head: ``[s, h] → reward mean`` (``(N, feature_dim) → (N, 1)``).
    :param continuation_head: ``[s, h] → continuation logit``, or ``None``.
    :param decoder: ``[s, h] → observation mean``, or ``None``.
    :param auxiliary: Auxiliary loss terms by name (:mod:`sb3_dbd.auxiliary`), with their heads; ``None``: none.
    """

    def __init__(
        self,
        encoder: BaseFeaturesExtractor,
        rssm: RSSM,
        reward_head: nn.Module,
        continuation_head: nn.Module | None = None,
        decoder: nn.Module | None = None,
        auxiliary: nn.ModuleDict | None = None,
    ):
        super().__init__()
        self.encoder = encoder
        self.rssm = rssm
        self.reward_head = reward_head
        self.continuation_head = continuation_head
        self.decoder = decoder
        self.auxiliary = auxiliary if auxiliary is not None else nn.ModuleDict()
        #: Memory format of the image batches :meth:`embed` encodes (see :meth:`use_channels_last`).
        self.image_memory_format = th.contiguous_format

    @staticmethod
    def features(state: RSSMState) -> th.Tensor:
        """Model state ``[s, h]`` of an :class:`RSSMState`, shape ``(..., feature_dim)``."""
        return th.cat([state.stoch, state.deter], dim=-1)

    def embed(self, observations: th.Tensor) -> th.Tensor:
        """
        Encode a batch of sequences in one call.

        :param observations: Preprocessed observations, shape ``(B, T, *obs_shape)``.
        :return: Embeddings, shape ``(B, T, embed_dim)``.
        """
        batch_size, length = observations.shape[:2]
        flat = observations.flatten(0, 1)
        if flat.ndim == 4:
            flat = flat.contiguous(memory_format=self.image_memory_format)
        return self.encoder(flat).view(batch_size, length, -1)

    def decode(self, features: th.Tensor) -> th.Tensor:
        """
        Observation means from model states (float32 also under autocast).

        :param features: Model states ``[s, h]``, shape ``(N, feature_dim)``.
        :return: Observation means, shape ``(N, *obs_shape)``.
        """
        assert self.decoder is not None
        return self.decoder(features).float()

    def reconstruction_loss(self, features: th.Tensor, observations: th.Tensor) -> th.Tensor:
        """
        Unit-Gaussian negative log-likelihood of the observations (up to its constant), summed over pixels or
        vector entries and averaged over the batch (Dreamer v1's image term); images are modelled centred, as the
        encoder sees them.

        :param features: Model states ``[s, h]``, shape ``(B, T, feature_dim)``.
        :param observations: Preprocessed observations, shape ``(B, T, *obs_shape)``.
        :return: The scalar loss.
        """
        target = observations.flatten(0, 1)  # [B*T, *obs_shape]
        if target.ndim == 4:
            target = target - 0.5
        prediction = self.decode(features.flatten(0, 1))
        return 0.5 * (prediction - target).pow(2).flatten(1).sum(dim=1).mean()

    def use_channels_last(self) -> None:
        """
        Keep the convolution weights, and the image batches that :meth:`embed` encodes, in channels-last memory
        format (NHWC), which oneDNN and cuDNN convolutions run faster on; values are unchanged.
        """
        self.image_memory_format = th.channels_last
        self.to(memory_format=th.channels_last)

    def compile_for_training(self, **compile_kwargs) -> None:
        """
        Compile what a training step runs: :meth:`embed` (the encoder on whole batches of sequences), the RSSM
        steps (:meth:`RSSM.compile_steps`) and :meth:`decode`. Acting keeps the eager encoder, whose batches of
        ``n_envs`` frames would otherwise need their own graphs. ``state_dict`` is unchanged.

        :param compile_kwargs: Keyword arguments of ``torch.compile``.
        """
        self.rssm.compile_steps(**compile_kwargs)
        self.embed = th.compile(self.embed, **compile_kwargs)  # type: ignore[method-assign]
        self.decode = th.compile(self.decode, **compile_kwargs)  # type: ignore[method-assign]

    def reward(self, features: th.Tensor) -> th.Tensor:
        """Predicted reward mean (float32 also under autocast), shape ``features.shape[:-1]``."""
        return self.reward_head(features).squeeze(-1).float()

    def continuation_logits(self, features: th.Tensor) -> th.Tensor:
        """Logit of the probability that the episode continues, shape ``features.shape[:-1]``."""
        assert self.continuation_head is not None
        return self.continuation_head(features).squeeze(-1).float()
