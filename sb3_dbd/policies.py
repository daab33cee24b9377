"""Policies of DBD: every network (world model, actor, critic) and its optimizer lives here."""

import math
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space, preprocess_obs
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn
from torch.distributions import Normal
from torch.nn import functional as F

from sb3_dbd.auxiliary import AUXILIARY_LOSSES, HeadDims, build_auxiliary_losses
from sb3_dbd.checks import is_finite_number, is_integer, require
from sb3_dbd.losses import tanh_gaussian_log_prob
from sb3_dbd.torch_layers import ConvDecoder, ConvEncoder, MlpDecoder, MlpEncoder, activation_class, build_mlp
from sb3_dbd.type_aliases import LatentState
from sb3_dbd.world_model import RSSM, WorldModel

__all__ = ["Actor", "CnnPolicy", "DBDPolicy", "MlpPolicy", "MultiInputPolicy"]


class Actor(nn.Module):
    """
    Dreamer-v1 tanh-Gaussian actor: ``a = tanh(u)``, ``u ~ N(μ, σ)`` with
    ``μ = mean_scale·tanh(m / mean_scale)`` and ``σ = softplus(x + softplus⁻¹(init_std)) + min_std``.

    :param feature_dim: Width of the model state ``[s, h]``.
    :param action_dim: Action dimension.
    :param hidden_sizes: Widths of the hidden layers (Dreamer v1: 4 × 400).
    :param activation_fn: Activation class.
    :param init_std: Standard deviation at initialisation (Dreamer v1: 5).
    :param mean_scale: Soft bound of the pre-tanh mean (Dreamer v1: 5).
    :param min_std: Lower bound of the standard deviation (Dreamer v1: 1e-4).
    """

    def __init__(
        self,
        feature_dim: int,
        action_dim: int,
        hidden_sizes: list[int],
        activation_fn: type[nn.Module] = nn.ELU,
        init_std: float = 5.0,
        mean_scale: float = 5.0,
        min_std: float = 1e-4,
    ):
        super().__init__()
        self.net = build_mlp(feature_dim, hidden_sizes, 2 * action_dim, activation_fn)
        self.raw_init_std = math.log(math.expm1(init_std))
        self.mean_scale = mean_scale
        self.min_std = min_std
        # Running scale of the imagined returns (used when the algorithm normalises the actor's objective).
        self.register_buffer("return_scale", th.zeros(()))

    def distribution(self, features: th.Tensor) -> Normal:
        """The Gaussian over pre-tanh actions, batch shape ``(N, action_dim)``."""
        mean, std = self.net(features).float().chunk(2, dim=-1)  # float32 also under autocast
        mean = self.mean_scale * th.tanh(mean / self.mean_scale)
        std = F.softplus(std + self.raw_init_std) + self.min_std
        return Normal(mean, std)

    def forward(self, features: th.Tensor, deterministic: bool = False) -> th.Tensor:
        """
        :param features: Model states ``[s, h]``, shape ``(N, feature_dim)``.
        :param deterministic: Return ``tanh(μ)`` instead of a reparameterised sample.
        :return: Actions in ``[-1, 1]``, shape ``(N, action_dim)``.
        """
        distribution = self.distribution(features)
        return th.tanh(distribution.mean if deterministic else distribution.rsample())

    def sample(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Reparameterised sample and its log-density under the tanh-Gaussian (change of variables, as in SAC).

        :param features: Model states ``[s, h]``, shape ``(N, feature_dim)``.
        :return: ``(actions, log_prob)``: actions in ``[-1, 1]`` ``(N, action_dim)`` and ``log π(a)`` ``(N,)``.
        """
        distribution = self.distribution(features)
        pre_tanh = distribution.rsample()
        return th.tanh(pre_tanh), tanh_gaussian_log_prob(distribution, pre_tanh)


class DBDPolicy(BasePolicy):
    """
    World-model policy of DBD and Dreamer. It owns the :class:`~sb3_dbd.world_model.WorldModel`, the
    actor and the critic (value network), each with its own Adam optimizer (``world_model.optimizer``,
    ``actor.optimizer``, ``critic.optimizer``), plus ``critic_target``, a slowly updated copy of the critic that the
    algorithm uses for the λ-return bootstrap when ``tau < 1`` or ``target_update_interval > 1``. It acts by
    filtering the RSSM posterior: the recurrent latent ``(h, s, a_prev)`` is passed in and returned by
    :meth:`predict`, never kept on the policy.

    Defaults are Dreamer v1's (Hafner et al. 2020, ``danijar/dreamer`` ``define_config``).

    :param observation_space: Observation space (channel-first images or vectors).
    :param action_space: ``Box`` action space.
    :param lr_schedule: Learning-rate schedule of the world model.
    :param net_arch: SB3-style MLP widths for the reward, value and actor heads: a list (shared by all) or a
        dict with keys ``pi`` (actor) / ``qf`` or ``vf`` (critic) / ``reward`` / ``continuation`` / the name of an
        auxiliary loss (its head); ``None`` uses Dreamer v1's depths (reward 2, value 3, actor 4, continuation 3
        layers of ``hidden_size``; auxiliary heads 2).
    :param activation_fn: Activation of the MLPs (Dreamer v1: ELU): a ``torch.nn`` class or its name (``"elu"``,
        ``"relu"``, ``"tanh"``, ``"silu"``, ...: :data:`sb3_dbd.torch_layers.ACTIVATIONS`).
    :param deter_size: Width of the deterministic state ``h`` (200).
    :param stoch_size: Width of the stochastic state ``s`` (30).
    :param rssm_hidden_size: Hidden width of the RSSM (200).
    :param rssm_min_std: Lower bound of the standard deviations of the RSSM's prior and posterior (Dreamer v1: 0.1).
    :param hidden_size: Width of the reward/value/actor MLPs (400).
    :param cnn_depth: Channels of the first convolution of the image encoder/decoder (32).
    :param use_decoder: Build an observation decoder (Dreamer baseline and hybrid).
    :param use_continuation: Build a continuation head, for envs whose episodes terminate (False: Dreamer v1 on DMC,
        which has no terminal states).
    :param auxiliary_losses: Auxiliary world-model losses to build with their heads, ``{name: {parameter: value}}``
        (:mod:`sb3_dbd.auxiliary`; DBD's ``auxiliary_losses``).
    :param actor_learning_rate: Learning rate of the actor (8e-5).
    :param critic_learning_rate: Learning rate of the critic (8e-5).
    :param features_extractor_class: Encoder class; default :class:`ConvEncoder` for images, else :class:`MlpEncoder`.
    :param features_extractor_kwargs: Keyword arguments of the encoder.
    :param normalize_images: Scale uint8 images to ``[0, 1]``.
    :param optimizer_class: Optimizer class of all three optimizers.
    :param optimizer_kwargs: Extra optimizer keyword arguments.
    """

    world_model: WorldModel
    actor: Actor
    critic: nn.Module
    critic_target: nn.Module

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ELU,
        deter_size: int = 200,
        stoch_size: int = 30,
        rssm_hidden_size: int = 200,
        rssm_min_std: float = 0.1,
        hidden_size: int = 400,
        cnn_depth: int = 32,
        use_decoder: bool = False,
        use_continuation: bool = False,
        auxiliary_losses: dict[str, dict[str, Any]] | None = None,
        actor_learning_rate: float = 8e-5,
        critic_learning_rate: float = 8e-5,
        features_extractor_class: type[BaseFeaturesExtractor] | None = None,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ):
        if not isinstance(action_space, spaces.Box):
            raise ValueError(f"DBD policies need a Box action space, got {action_space}")
        if isinstance(observation_space, spaces.Dict):
            raise ValueError("DBD policies do not support Dict observations; wrap the env in gymnasium's FlattenObservation")
        activation_fn = activation_class(activation_fn)
        _check_sizes(
            deter_size=deter_size,
            stoch_size=stoch_size,
            rssm_hidden_size=rssm_hidden_size,
            hidden_size=hidden_size,
            cnn_depth=cnn_depth,
        )
        require(
            is_finite_number(rssm_min_std) and rssm_min_std > 0,
            "policy_kwargs['rssm_min_std']",
            rssm_min_std,
            "a finite number > 0 (the floor of the RSSM's standard deviations)",
        )
        _check_net_arch(net_arch)
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class=features_extractor_class or self._default_encoder_class(observation_space),
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
        )
        self.net_arch = net_arch
        self.activation_fn = activation_fn
        self.deter_size = deter_size
        self.stoch_size = stoch_size
        self.rssm_hidden_size = rssm_hidden_size
        self.rssm_min_std = rssm_min_std
        self.hidden_size = hidden_size
        self.cnn_depth = cnn_depth
        self.use_decoder = use_decoder
        self.use_continuation = use_continuation
        self.auxiliary_losses = auxiliary_losses or {}
        self.actor_learning_rate = actor_learning_rate
        self.critic_learning_rate = critic_learning_rate
        self._build(lr_schedule)

    @staticmethod
    def _default_encoder_class(observation_space: spaces.Space) -> type[BaseFeaturesExtractor]:
        return ConvEncoder if is_image_space(observation_space, check_channels=False) else MlpEncoder

    def _head_sizes(self) -> dict[str, list[int]]:
        width = self.hidden_size
        sizes = {
            "reward": [width] * 2,
            "critic": [width] * 3,
            "actor": [width] * 4,
            "continuation": [width] * 3,
            **{name: [width] * 2 for name in AUXILIARY_LOSSES},
        }
        if isinstance(self.net_arch, dict):
            unknown = set(self.net_arch) - {"pi", "qf", "vf", *sizes}
            if unknown:
                raise ValueError(
                    f"Unknown net_arch keys {sorted(unknown)}; use pi, qf (or vf), reward, continuation or the name of "
                    f"an auxiliary loss ({', '.join(AUXILIARY_LOSSES)})"
                )
            sizes["actor"] = list(self.net_arch.get("pi", sizes["actor"]))
            sizes["critic"] = list(self.net_arch.get("qf", self.net_arch.get("vf", sizes["critic"])))
            for head in ("reward", "continuation", *AUXILIARY_LOSSES):  # keys named as the heads
                sizes[head] = list(self.net_arch.get(head, sizes[head]))
        elif self.net_arch is not None:
            sizes = {key: list(self.net_arch) for key in sizes}
        return sizes

    def _make_encoder(self) -> BaseFeaturesExtractor:
        kwargs = dict(self.features_extractor_kwargs)
        if self.features_extractor_class is ConvEncoder:
            kwargs.setdefault("cnn_depth", self.cnn_depth)
        elif self.features_extractor_class is MlpEncoder:
            kwargs.setdefault("hidden_sizes", [self.hidden_size, self.hidden_size])
            kwargs.setdefault("activation_fn", self.activation_fn)
        return self.features_extractor_class(self.observation_space, **kwargs)

    def _make_decoder(self, feature_dim: int) -> nn.Module:
        shape = self.observation_space.shape
        assert shape is not None
        if isinstance(self.features_extractor, ConvEncoder):
            return ConvDecoder(feature_dim, shape, cnn_depth=self.cnn_depth)
        return MlpDecoder(feature_dim, shape, [self.hidden_size] * 2, self.activation_fn)

    def _build(self, lr_schedule: Schedule) -> None:
        sizes = self._head_sizes()
        action_dim = int(np.prod(self.action_space.shape))
        self.features_extractor = self._make_encoder()
        rssm = RSSM(
            action_dim,
            self.features_extractor.features_dim,
            deter_size=self.deter_size,
            stoch_size=self.stoch_size,
            hidden_size=self.rssm_hidden_size,
            activation_fn=self.activation_fn,
            min_std=self.rssm_min_std,
        )
        feature_dim = rssm.feature_dim
        self.world_model = WorldModel(
            encoder=self.features_extractor,
            rssm=rssm,
            reward_head=build_mlp(feature_dim, sizes["reward"], 1, self.activation_fn),
            continuation_head=build_mlp(feature_dim, sizes["continuation"], 1, self.activation_fn)
            if self.use_continuation
            else None,
            decoder=self._make_decoder(feature_dim) if self.use_decoder else None,
            auxiliary=build_auxiliary_losses(
                self.auxiliary_losses,
                lambda name: HeadDims(
                    feature_dim, self.features_extractor.features_dim, action_dim, sizes[name], self.activation_fn
                ),
            ),
        )
        self.actor = Actor(feature_dim, action_dim, sizes["actor"], self.activation_fn)
        self.critic = build_mlp(feature_dim, sizes["critic"], 1, self.activation_fn)
        self.critic_target = build_mlp(feature_dim, sizes["critic"], 1, self.activation_fn)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        # Parameter lists are built in module order, so optimizer states map back exactly on load.
        self.world_model.optimizer = self.optimizer_class(  # type: ignore[assignment]
            self.world_model.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )
        self.actor.optimizer = self.optimizer_class(  # type: ignore[assignment]
            self.actor.parameters(), lr=self.actor_learning_rate, **self.optimizer_kwargs
        )
        self.critic.optimizer = self.optimizer_class(  # type: ignore[assignment]
            self.critic.parameters(), lr=self.critic_learning_rate, **self.optimizer_kwargs
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            deter_size=self.deter_size,
            stoch_size=self.stoch_size,
            rssm_hidden_size=self.rssm_hidden_size,
            rssm_min_std=self.rssm_min_std,
            hidden_size=self.hidden_size,
            cnn_depth=self.cnn_depth,
            use_decoder=self.use_decoder,
            use_continuation=self.use_continuation,
            auxiliary_losses=self.auxiliary_losses,
            actor_learning_rate=self.actor_learning_rate,
            critic_learning_rate=self.critic_learning_rate,
            features_extractor_class=self.features_extractor_class,
            features_extractor_kwargs=self.features_extractor_kwargs,
            lr_schedule=self._dummy_schedule,
        )
        return data

    # ------------------------------------------------------------------ acting
    def preprocess(self, observations: th.Tensor) -> th.Tensor:
        """
        Observations as the encoder expects them (images as floats in ``[0, 1]``), any leading shape.

        The values are those of SB3's ``preprocess_obs``. uint8 images take one pass less: the float copy is scaled in
        place, and under ``channels_last`` the uint8 images are laid out channels-last before they become floats,
        where the copy moves a fourth of the bytes (:meth:`WorldModel.embed` then needs no copy of its own).
        """
        if (
            observations.dtype == th.uint8
            and self.normalize_images
            and is_image_space(self.observation_space, check_channels=False)
        ):
            if self.world_model.image_memory_format == th.channels_last and observations.ndim >= 4:
                observations = observations.movedim(-3, -1).contiguous().movedim(-1, -3)
            return observations.float().div_(255.0)
        return preprocess_obs(observations, self.observation_space, normalize_images=self.normalize_images)  # type: ignore[return-value]

    def initial_state(self, n_envs: int) -> LatentState:
        """:return: The zero latent ``(h, s, a_prev)`` for ``n_envs`` envs, as numpy arrays."""
        action_dim = int(np.prod(self.action_space.shape))
        return (
            np.zeros((n_envs, self.deter_size), dtype=np.float32),
            np.zeros((n_envs, self.stoch_size), dtype=np.float32),
            np.zeros((n_envs, action_dim), dtype=np.float32),
        )

    def _check_state(self, state: LatentState, n_envs: int) -> None:
        expected = [array.shape for array in self.initial_state(n_envs)]
        if not isinstance(state, tuple | list) or len(state) != 3:
            raise ValueError(f"`state` must be the tuple (h, s, a_prev) returned by predict(), got {type(state).__name__}")
        actual = [np.shape(array) for array in state]
        if actual != expected:
            raise ValueError(f"`state` shapes {actual} do not match {expected} for {n_envs} observation(s)")

    def step_latent(
        self,
        observation: th.Tensor,
        state: LatentState,
        episode_start: np.ndarray,
        deterministic: bool,
    ) -> tuple[th.Tensor, LatentState]:
        """
        Filter one observation per env and choose actions.

        :param observation: Observation batch as a tensor, shape ``(n_envs, *obs_shape)``.
        :param state: Latent ``(h_{t-1}, s_{t-1}, a_{t-1})`` from the previous call.
        :param episode_start: Where True, the latent of that env is reset first, shape ``(n_envs,)``.
        :param deterministic: Posterior mean and actor mode instead of samples.
        :return: ``(actions, new_state)``: actions in ``[-1, 1]`` ``(n_envs, action_dim)`` and ``(h_t, s_t, a_t)``.
        """
        device = self.device  # SB3 looks it up from the parameters on every access
        keep = th.as_tensor(1.0 - np.asarray(episode_start, dtype=np.float32), device=device).view(-1, 1)
        deter, stoch, action = (th.as_tensor(np.asarray(x, dtype=np.float32), device=device) * keep for x in state)
        embed = self.world_model.encoder(self.preprocess(observation))
        posterior = self.world_model.rssm.filter_step(deter, stoch, action, embed, deterministic=deterministic)
        actions = self.actor(WorldModel.features(posterior), deterministic=deterministic)
        new_state = (posterior.deter.cpu().numpy(), posterior.stoch.cpu().numpy(), actions.cpu().numpy())
        return actions, new_state

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        raise RuntimeError("DBD policies are recurrent: call predict(obs, state, episode_start) instead of _predict")

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray,
        state: LatentState | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, LatentState]:
        """
        Recurrent ``predict`` in the SB3 / RecurrentPPO convention (works with ``evaluate_policy``, ``EvalCallback``
        and rl_zoo3's ``enjoy``).

        :param observation: One observation or a batch ``(n_envs, *obs_shape)``.
        :param state: ``(h, s, a_prev)`` returned by the previous call, or ``None`` to start fresh.
        :param episode_start: Bool ``(n_envs,)``; resets the latent of those envs. ``None`` means no reset.
        :param deterministic: Use the posterior mean and the actor's mode.
        :return: ``(actions, state)``: env-scale actions ``(n_envs, *action_shape)`` (no batch dimension for a
            single non-vectorised observation) and the new latent.
        """
        if self.training:  # set_training_mode walks every submodule: ~1 ms of a pixel step (scripts/benchmark_predict.py)
            self.set_training_mode(False)
        obs_tensor, vectorized = self.obs_to_tensor(observation)
        n_envs = obs_tensor.shape[0]  # type: ignore[union-attr]
        _check_finite_observation(obs_tensor)  # type: ignore[arg-type]
        if state is None:
            state = self.initial_state(n_envs)
        self._check_state(state, n_envs)
        episode_start = _episode_starts(episode_start, n_envs)
        with th.no_grad():
            actions, state = self.step_latent(obs_tensor, state, episode_start, deterministic)  # type: ignore[arg-type]
        actions_np = self.unscale_action(actions.cpu().numpy().reshape((-1, *self.action_space.shape)))
        if not vectorized:
            actions_np = actions_np.squeeze(axis=0)
        return actions_np, state


def _check_finite_observation(observation: th.Tensor) -> None:
    """:raises ValueError: If a float observation holds NaN or infinite values, naming the envs and entries."""
    if not observation.is_floating_point():
        return
    bad = ~th.isfinite(observation)
    if bool(bad.any()):
        envs = th.nonzero(bad.flatten(1).any(1)).flatten().tolist()
        raise ValueError(
            f"predict got an observation with {int(bad.sum())} NaN or infinite entries (env {envs}, observation shape "
            f"{tuple(observation.shape[1:])}): the policy's latent would become NaN. Check the env's observations, "
            "e.g. with stable_baselines3.common.env_checker.check_env or VecCheckNan"
        )


def _episode_starts(episode_start: np.ndarray | None, n_envs: int) -> np.ndarray:
    """``episode_start`` as a bool array of shape ``(n_envs,)`` (None: no start); a ``ValueError`` for another size."""
    if episode_start is None:
        return np.zeros(n_envs, dtype=bool)
    starts = np.asarray(episode_start)
    if starts.size != n_envs:
        raise ValueError(
            f"episode_start must hold one flag per env, {n_envs} for this observation batch; got shape {starts.shape}"
        )
    return starts.reshape(n_envs)


#: What each size of :class:`DBDPolicy` is, for the messages.
SIZES = {
    "deter_size": "the width of the deterministic state h",
    "stoch_size": "the width of the stochastic state s",
    "rssm_hidden_size": "the hidden width of the RSSM",
    "hidden_size": "the width of the reward, value and actor MLPs",
    "cnn_depth": "the channels of the first convolution",
}


def _check_sizes(**sizes: Any) -> None:
    """Each size an integer >= 1, else a ``ValueError`` naming it, what it is and the value given."""
    for name, value in sizes.items():
        require(is_integer(value) and value >= 1, f"policy_kwargs['{name}']", value, f"an integer >= 1 ({SIZES[name]})")


def _check_net_arch(net_arch: Any) -> None:
    """``None``, a list of widths, or a dict of such lists; each width an integer >= 1."""
    lists = net_arch.items() if isinstance(net_arch, dict) else [(None, net_arch)] if net_arch is not None else []
    for key, widths in lists:
        name = "policy_kwargs['net_arch']" + (f"['{key}']" if key is not None else "")
        valid = isinstance(widths, list | tuple) and all(is_integer(width) and width >= 1 for width in widths)
        require(valid, name, widths, "a list of layer widths, each an integer >= 1 (e.g. [400, 400])")


class CnnPolicy(DBDPolicy):
    """:class:`DBDPolicy` for image observations (Dreamer-v1 :class:`ConvEncoder`)."""

    def __init__(self, observation_space: spaces.Space, *args, **kwargs):
        if not is_image_space(observation_space, check_channels=False):
            raise ValueError(
                f"CnnPolicy needs image observations (a uint8 Box of shape (C, H, W)), got {observation_space}: "
                'for vector observations use MlpPolicy, e.g. DBD("MlpPolicy", env)'
            )
        kwargs.setdefault("features_extractor_class", ConvEncoder)
        super().__init__(observation_space, *args, **kwargs)


class MlpPolicy(DBDPolicy):
    """:class:`DBDPolicy` for vector observations (:class:`MlpEncoder`)."""

    def __init__(self, observation_space: spaces.Space, *args, **kwargs):
        kwargs.setdefault("features_extractor_class", MlpEncoder)
        super().__init__(observation_space, *args, **kwargs)


class MultiInputPolicy(DBDPolicy):
    """Placeholder alias so that SB3's advice for Dict observations leads to a clear message."""

    def __init__(self, observation_space: spaces.Space, *args, **kwargs):
        raise ValueError(
            "DBD policies do not support Dict observations yet: wrap the env in gymnasium's FlattenObservation "
            "(vectors) and use MlpPolicy, or keep a single image observation and use CnnPolicy"
        )
