"""Deep Bisimulation Dreaming (DBD) and the Dreamer baseline as SB3 off-policy algorithms."""

import io
import os
import pathlib
import pickle
import warnings
import zipfile
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import polyak_update, update_learning_rate
from torch import nn
from torch.nn import functional as F

from sb3_dbd import memory
from sb3_dbd.augmentation import random_shift
from sb3_dbd.buffers import SequenceReplayBuffer
from sb3_dbd.losses import (
    LATENT_DISTANCES,
    bisimulation_loss,
    inverse_dynamics_loss,
    kl_loss,
    lambda_return,
    latent_overshooting_loss,
    open_loop_reward_loss,
    return_range,
    self_prediction_loss,
    shift_left,
    symexp,
    symlog,
)
from sb3_dbd.policies import Actor, CnnPolicy, DBDPolicy, MlpPolicy, MultiInputPolicy
from sb3_dbd.progress import update_steps
from sb3_dbd.type_aliases import LatentState, RSSMState, SequenceReplayBufferSamples
from sb3_dbd.world_model import WorldModel

__all__ = ["DBD", "Dreamer"]

SelfDBD = TypeVar("SelfDBD", bound="DBD")

BISIM_PAIRINGS = ("same_action", "own_action")
#: Latent the bisimulation loss regularises: the posterior sample (the paper) or the posterior mean.
BISIM_LATENTS = ("sample", "mean")
#: Precisions of the training forward passes: plain float32, or bfloat16 autocast (mixed precision).
PRECISIONS = ("float32", "bfloat16")


@contextmanager
def frozen(*modules: nn.Module) -> Iterator[None]:
    """Disable parameter gradients of ``modules`` (gradients still flow *through* them to their inputs)."""
    parameters = [p for module in modules for p in module.parameters() if p.requires_grad]
    for parameter in parameters:
        parameter.requires_grad_(False)
    try:
        yield
    finally:
        for parameter in parameters:
            parameter.requires_grad_(True)


def _atomic_write(path: str | pathlib.Path, payload: bytes) -> None:
    """Write ``payload`` next to ``path`` then rename it into place, so ``path`` is never half-written."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as file:
        file.write(payload)
        file.flush()
        os.fsync(file.fileno())
    os.replace(tmp, path)


class DBD(OffPolicyAlgorithm):
    """
    Deep Bisimulation Dreaming: a Dreamer-v1 agent whose world model has no observation decoder; its stochastic
    latents are instead regularised so that their L1 distances match a bisimulation metric (eq. 3 of the DBD
    paper). The actor and the value network learn in imagination from λ-returns, with analytic gradients
    through the learned dynamics (Hafner et al. 2020, "Dream to Control", https://arxiv.org/abs/1912.01603).
    The bisimulation loss follows Zhang et al. 2021, "Learning Invariant Representations for Reinforcement
    Learning without Reconstruction" (https://arxiv.org/abs/2006.10742).

    Defaults are Dreamer v1's (``danijar/dreamer`` ``define_config``) translated from env frames to agent steps
    at action repeat 2: prefill 5000 frames → ``learning_starts=2500``; 100 updates every 1000 frames →
    ``train_freq=500, gradient_steps=100``.

    :param policy: ``"CnnPolicy"`` (images), ``"MlpPolicy"`` (vectors) or a :class:`DBDPolicy` subclass.
    :param env: The environment (gymnasium id, env or VecEnv), with a ``Box`` action space.
    :param learning_rate: World-model learning rate, constant or schedule (6e-4).
    :param actor_learning_rate: Actor learning rate (8e-5).
    :param critic_learning_rate: Value-network learning rate (8e-5).
    :param buffer_size: Replay capacity in entries (≈ agent steps), all envs together.
    :param learning_starts: Agent steps of uniform random actions before training (2500 = 5000 frames).
    :param batch_size: Number of sequences per gradient step (50).
    :param sequence_length: Length of each sequence (50).
    :param imagination_horizon: Length ``H`` of imagined rollouts (15).
    :param gamma: Discount factor, also the γ of the bisimulation metric (0.99).
    :param td_lambda: λ of the λ-returns (0.95).
    :param train_freq: Update the model every ``train_freq`` steps (500), or a ``(n, "step"|"episode")`` tuple.
    :param gradient_steps: Gradient steps per update (100); -1 means as many as steps collected.
    :param kl_free_nats: Free nats: floor of the batch-mean KL(posterior ‖ prior) (3.0).
    :param kl_coef: Weight of the KL term (1.0).
    :param kl_balance: KL balancing ``α`` (DreamerV2): the prior is trained toward the posterior with weight ``α``
        and the posterior toward the prior with ``1 − α``; 0.5 (default) is Dreamer v1's plain KL. Without a decoder
        the posterior carries few nats, the batch-mean KL stays under the free nats, and the prior, which imagination
        rolls forward, then gets no gradient at all. ``kl_free_nats=0`` restores that gradient, and ``kl_balance=0.8``
        holds the posterior less toward the prior; together they let DBD learn Pendulum (docs/benchmarks.md).
    :param reward_coef: Weight of the reward negative log-likelihood (1.0).
    :param bisim_coef: Weight of the bisimulation loss (0.5, the weight used by DBC).
    :param reconstruction_coef: Weight of the observation reconstruction loss; 0 for DBD (no decoder is built),
        1 for the Dreamer baseline; both non-zero gives the hybrid.
    :param bisim_pairing: ``"same_action"`` (the paper: the partner's next state is predicted under the row's own
        action) or ``"own_action"`` (DBC's released code: each state under its own stored action).
    :param bisim_gamma: Discount ``c_T`` of the bisimulation metric, ``(1 − c_T)|Δr| + c_T·W2``; ``None`` (default) uses
        ``gamma`` as the paper does. With ``gamma=0.99`` the reward difference weighs only 0.01 and the latents tend to
        contract (``train/latent_l1_norm`` falls, ``train/reward_loss`` rises); a smaller value such as 0.9 weighs
        rewards more, as the separate ``c_R``/``c_T`` weights of later bisimulation work do (Kemertas &
        Aumentado-Armstrong 2021, "Towards Robust Bisimulation Metric Learning").
    :param bisim_reward_scale: Factor ``k`` on the rewards in the bisimulation metric,
        ``(1 − c_T)·k·|Δr| + c_T·W2`` (1.0: the paper). The metric's fixed point, and with it the distances between
        latents, scales with ``k``; ``k = 1/(1 − c_T)`` (100 at ``c_T = 0.99``) gives DBC's released form
        ``|Δr| + c_T·W2``. The loss grows with ``k²``: ``bisim_reward_scale=k, bisim_coef=c/k²`` is the term at weight
        ``c`` on latents measured in units of ``1/k``, the same balance against the other losses at ``k`` times the
        spread. At ``k = 1`` the metric's distances on cartpole-balance (rewards of a few units) lie far inside the
        posterior's sampling noise (:func:`~sb3_dbd.open_loop.latent_signal_to_noise` 0.15–0.25): the stochastic state
        the transition reads is mostly noise, and imagination cannot follow the environment. ``k = 20`` or ``50`` with
        ``c = 0.05`` raised that ratio to 0.8–1.6 and the returns from states from at most 456 to 675–883; on pixels
        the returns stayed at the random policy's level (docs/benchmarks.md).
    :param bisim_latent_distance: Distance between latents in the bisimulation loss: ``"l1"`` (default, the paper's
        ``‖s − s'‖₁``) or ``"l2"``, the norm of the W2 target (:func:`~sb3_dbd.losses.bisimulation_loss`; the choice
        of distance of Kemertas & Aumentado-Armstrong 2021). With L1 the loss fits ``‖Δs‖₁ ≥ ‖Δs‖₂`` to a Euclidean
        target, which contracts well-spread latents. On cartpole-balance from states DBD learned the task with
        neither choice (docs/benchmarks.md).
    :param bisim_latent: Which latent the bisimulation loss regularises: ``"sample"`` (default, the paper and the
        issue's eq. 3: the reparameterised posterior sample ``s_t``) or ``"mean"`` (the posterior mean). The sample
        carries the posterior noise, whose std is at least ``min_std`` (0.1), so ``E‖s − s'‖₁ ≥ Z·2·0.1/√π ≈ 0.113·Z``
        even for identical states; where the metric is smaller than that (with ``c_T = 0.99`` and rewards of a few
        units) the loss can only shrink the distances between the means, and the latents collapse
        (docs/benchmarks.md). On the mean the loss shapes the geometry it is meant to and the KL keeps the noise small.
    :param overshooting_horizon: Open-loop steps ``K`` of the reward overshooting loss (0, the default: off). From every
        posterior state of a window the prior is rolled ``K`` steps under the recorded actions, as imagination rolls it,
        and the rewards it predicts are fitted to the real ones (:func:`~sb3_dbd.losses.open_loop_reward_loss`; PlaNet's
        latent overshooting, Hafner et al. 2019, applied to rewards). Without a decoder, the one-step reward and KL terms
        do not ask the latent for what the dynamics need (velocities, from images); this term does, and its gradient
        reaches the transition, the prior and, through the start states, the encoder. Logged as
        ``train/overshooting_loss``.
    :param overshooting_coef: Weight of the reward overshooting loss (1.0).
    :param latent_overshooting_horizon: Open-loop steps ``K`` of latent overshooting (0, the default: off; PlaNet's
        eq. 7). From every posterior state of a window the prior is rolled ``K`` steps under the recorded actions and
        each prior reached is fitted to the posterior the filter infers at that step, ``KL(sg(q) ‖ p_k)``
        (:func:`~sb3_dbd.losses.latent_overshooting_loss`, with ``kl_free_nats`` as its floor). The one-step KL only asks
        the prior to predict one step ahead, and imagination rolls it ``imagination_horizon`` steps; this term asks for
        the rollout itself. Its gradient reaches the transition, the prior and, through the start states, the encoder;
        the posterior it is fitted to gets none. Logged as ``train/latent_overshooting_loss`` (the unclamped KL). On
        distracted pixel cartpole-balance (``K = 5``) it did not help: 256.5 and 287.0 over two seeds (docs/benchmarks.md).
    :param latent_overshooting_coef: Weight of latent overshooting (1.0; PlaNet weights every distance by ``β``).
    :param inverse_dynamics_coef: Weight of an inverse-dynamics loss on the encoder (0, the default: off; Kemertas &
        Aumentado-Armstrong 2021 use 10 next to their bisimulation loss): a head predicts each action ``a_t`` from the
        embeddings of ``o_t`` and ``o_{t+1}`` and the mean absolute error is minimised
        (:func:`~sb3_dbd.losses.inverse_dynamics_loss`). It asks the encoder to keep what the actions move (the cart and,
        through it, the pole) and not what they leave alone (a background video), a dense signal next to the rewards.
        The embeddings, not the RSSM states, are used: the posterior at ``t + 1`` sees ``a_t`` through ``h_{t+1}`` and
        could copy it. Pairs that cross an episode start are left out. Logged as ``train/inverse_dynamics_loss``. On
        cartpole-balance it did not help DBD, from states or pixels (docs/benchmarks.md).
    :param self_prediction_horizon: Open-loop steps ``K`` of the self-prediction loss (0, the default: off). From every
        posterior state of a window the prior is rolled ``K`` steps under the recorded actions, a head predicts the
        encoder's embedding of each observation reached, and ``1 − cos`` to the stop-gradient embedding is minimised
        (:func:`~sb3_dbd.losses.self_prediction_loss`; SimSiam, EfficientZero's temporal consistency). It asks the
        state, without a decoder, for how the scene moves. On cartpole-balance, whose reward is mirror-symmetric, the
        one-step losses never ask the pixel model which way the pole leans (docs/benchmarks.md). Its gradient reaches
        the transition, the prior and, through the start states, the encoder; the target embedding gets none. Logged
        as ``train/self_prediction_loss``. On distracted pixel cartpole-balance (``K = 5``) two of four seeds ended
        above 400 and two at 238, and the lean stayed mostly unlearned (docs/benchmarks.md).
    :param self_prediction_coef: Weight of the self-prediction loss (1.0).
    :param image_shift: Random-shift augmentation of the training images by up to this many pixels (0, the default:
        off; DrQ uses 4 at 84×84): each replayed window is padded and cropped back at a random offset, the same for all
        its frames (:func:`~sb3_dbd.augmentation.random_shift`). Only :meth:`train` sees shifted images; acting does not.
        Image observations only.
    :param actor_entropy_coef: Weight ``η`` of an entropy bonus on the actor (0: Dreamer v1 has none). It keeps the
        tanh-Gaussian from collapsing onto a saturated action; use it with ``normalize_returns`` so that ``η`` does
        not depend on the reward scale (DreamerV3 uses ``η = 3e-4``).
    :param normalize_returns: Divide the actor's objective by ``max(1, S)``, ``S`` a running average (decay
        ``return_scale_decay``) of the 5th–95th percentile range of the λ-returns (DreamerV3, Hafner et al. 2023).
    :param return_scale_decay: Decay of that running average (0.99).
    :param tau: Polyak coefficient of the target critic that bootstraps the λ-returns, updated every
        ``target_update_interval`` gradient steps: ``θ' ← τ·θ + (1 − τ)·θ'``. The default ``tau=1,
        target_update_interval=1`` is Dreamer v1 (the critic bootstraps itself, no target network is evaluated);
        DreamerV2 copies every 100 steps (``tau=1, target_update_interval=100``), SAC-style averaging is
        ``tau=0.01, target_update_interval=1``.
    :param target_update_interval: Gradient steps between target-critic updates (1).
    :param symlog_values: The critic predicts ``symlog(V)`` and regresses onto ``symlog`` of the λ-returns (DreamerV3's
        symlog prediction, Hafner et al. 2023). Without it (Dreamer v1) a freshly initialised critic needs many updates to
        reach returns of a few hundred (Pendulum's are about −500), and the bootstrap is wrong until it does. Use it with
        a target critic (``tau < 1``): bootstrapping through ``symexp`` of the critic being trained diverged on Pendulum
        within 60 updates (docs/benchmarks.md), so that combination warns.
    :param exploration_noise: Std of the Gaussian noise added to actions in ``[-1, 1]`` when collecting (0.3).
    :param max_grad_norm: Global gradient-norm clip of each optimizer (100).
    :param precision: ``"float32"`` (default) or ``"bfloat16"``: run the forward passes of :meth:`train` under
        ``torch.autocast`` in bfloat16 (matrix products and convolutions in bfloat16; parameters, optimizer states,
        gradients, Gaussian statistics, rewards, values and every loss in float32; no gradient scaler is needed).
        Acting stays in float32. 2.0–2.7× faster per update at Dreamer-v1 size on a CPU with AMX (docs/benchmarks.md);
        CPUs without bfloat16 instructions emulate it and get slower. GPUs need bfloat16 support (Ampere or newer).
    :param channels_last: Keep convolution weights and image batches in channels-last memory format (NHWC); values
        are unchanged. It helps bfloat16 convolutions (docs/benchmarks.md); no effect without images.
    :param torch_compile: Compile the training step's encoder, RSSM steps and decoder with ``torch.compile``
        (:meth:`~sb3_dbd.world_model.WorldModel.compile_for_training`): graphs are built during the first updates
        (tens of seconds on a CPU), later updates run the fused kernels. ``True`` uses the default options; a dict is
        passed to ``torch.compile`` (e.g. ``{"mode": "max-autotune"}``).
    :param keep_freed_memory: Make glibc's ``malloc`` keep freed memory for reuse (:func:`sb3_dbd.memory.keep_freed_memory`,
        applied to the whole process when the model is set up), so that the large tensors of each update reuse mapped
        pages instead of page-faulting in new ones; values are unchanged. 1.2-1.3x faster updates at the size of the
        pixel CPU configs (``scripts/benchmark_allocator.py``, docs/benchmarks.md). Warns and has no effect where the C
        library is not glibc.
    :param replay_buffer_class: Replay buffer class (default :class:`SequenceReplayBuffer`).
    :param replay_buffer_kwargs: Extra replay buffer keyword arguments.
    :param policy_kwargs: Architecture: ``deter_size`` (200), ``stoch_size`` (30), ``rssm_hidden_size`` (200),
        ``hidden_size`` (400), ``cnn_depth`` (32), ``activation_fn`` (ELU), ``net_arch``, ``use_continuation``.
    :param stats_window_size: Window size for the rollout logging averages.
    :param tensorboard_log: TensorBoard log directory (None: no logging).
    :param verbose: 0 none, 1 info, 2 debug.
    :param seed: Seed of the pseudo-random generators.
    :param device: Device (cpu, cuda, ...) of the networks; ``"auto"`` picks cuda when available.
    :param _init_setup_model: Whether to build the networks at creation.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: DBDPolicy
    replay_buffer: SequenceReplayBuffer
    world_model: WorldModel
    actor: Actor
    critic: nn.Module
    _tb_log_name: ClassVar[str] = "DBD"

    def __init__(
        self,
        policy: str | type[DBDPolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule = 6e-4,
        actor_learning_rate: float = 8e-5,
        critic_learning_rate: float = 8e-5,
        buffer_size: int = 1_000_000,
        learning_starts: int = 2500,
        batch_size: int = 50,
        sequence_length: int = 50,
        imagination_horizon: int = 15,
        gamma: float = 0.99,
        td_lambda: float = 0.95,
        train_freq: int | tuple[int, str] = 500,
        gradient_steps: int = 100,
        kl_free_nats: float = 3.0,
        kl_coef: float = 1.0,
        kl_balance: float = 0.5,
        reward_coef: float = 1.0,
        bisim_coef: float = 0.5,
        reconstruction_coef: float = 0.0,
        bisim_pairing: str = "same_action",
        bisim_gamma: float | None = None,
        bisim_reward_scale: float = 1.0,
        bisim_latent: str = "sample",
        bisim_latent_distance: str = "l1",
        overshooting_horizon: int = 0,
        overshooting_coef: float = 1.0,
        latent_overshooting_horizon: int = 0,
        latent_overshooting_coef: float = 1.0,
        inverse_dynamics_coef: float = 0.0,
        self_prediction_horizon: int = 0,
        self_prediction_coef: float = 1.0,
        image_shift: int = 0,
        actor_entropy_coef: float = 0.0,
        normalize_returns: bool = False,
        return_scale_decay: float = 0.99,
        tau: float = 1.0,
        target_update_interval: int = 1,
        symlog_values: bool = False,
        exploration_noise: float = 0.3,
        max_grad_norm: float = 100.0,
        precision: str = "float32",
        channels_last: bool = False,
        torch_compile: bool | dict[str, Any] = False,
        keep_freed_memory: bool = False,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            tau=tau,
            sde_support=False,
            support_multi_env=True,
        )
        if getattr(self, "action_space", None) is not None and not isinstance(self.action_space, spaces.Box):
            raise ValueError(
                f"{type(self).__name__} supports only continuous (Box) action spaces, got {self.action_space}. "
                "Discrete actions would need a one-hot actor, which is not implemented."
            )
        self.actor_learning_rate = actor_learning_rate
        self.critic_learning_rate = critic_learning_rate
        self.sequence_length = sequence_length
        self.imagination_horizon = imagination_horizon
        self.td_lambda = td_lambda
        self.kl_free_nats = kl_free_nats
        self.kl_coef = kl_coef
        self.kl_balance = kl_balance
        self.reward_coef = reward_coef
        self.bisim_coef = bisim_coef
        self.reconstruction_coef = reconstruction_coef
        self.bisim_pairing = bisim_pairing
        self.bisim_gamma = bisim_gamma
        self.bisim_reward_scale = bisim_reward_scale
        self.bisim_latent = bisim_latent
        self.bisim_latent_distance = bisim_latent_distance
        self.overshooting_horizon = overshooting_horizon
        self.overshooting_coef = overshooting_coef
        self.latent_overshooting_horizon = latent_overshooting_horizon
        self.latent_overshooting_coef = latent_overshooting_coef
        self.inverse_dynamics_coef = inverse_dynamics_coef
        self.self_prediction_horizon = self_prediction_horizon
        self.self_prediction_coef = self_prediction_coef
        self.image_shift = image_shift
        self.actor_entropy_coef = actor_entropy_coef
        self.normalize_returns = normalize_returns
        self.return_scale_decay = return_scale_decay
        self.target_update_interval = target_update_interval
        self.symlog_values = symlog_values
        self.exploration_noise = exploration_noise
        self.max_grad_norm = max_grad_norm
        self.precision = precision
        self.channels_last = channels_last
        self.torch_compile = torch_compile
        self.keep_freed_memory = keep_freed_memory
        self._last_latent: LatentState | None = None
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup
    def _check_hyperparameters(self) -> None:
        for name, choices in (
            ("bisim_pairing", BISIM_PAIRINGS),
            ("bisim_latent", BISIM_LATENTS),
            ("bisim_latent_distance", LATENT_DISTANCES),
        ):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {choices}, got {getattr(self, name)!r}")
        self._check_speed_options()
        for name in (
            "kl_coef",
            "reward_coef",
            "bisim_coef",
            "reconstruction_coef",
            "actor_entropy_coef",
            "exploration_noise",
            "kl_free_nats",
            "bisim_reward_scale",
            "overshooting_coef",
            "latent_overshooting_coef",
            "inverse_dynamics_coef",
            "self_prediction_coef",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.kl_balance <= 1.0:
            raise ValueError(f"kl_balance must be in [0, 1], got {self.kl_balance}")
        if self.bisim_gamma is not None and not 0.0 <= self.bisim_gamma < 1.0:
            raise ValueError(f"bisim_gamma must be in [0, 1) or None, got {self.bisim_gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if self.target_update_interval < 1:
            raise ValueError(f"target_update_interval must be >= 1, got {self.target_update_interval}")
        if self.symlog_values and not self.uses_target_critic:
            warnings.warn(
                "symlog_values=True without a target critic can diverge (the critic bootstraps through its own symexp); "
                "set tau < 1 (e.g. tau=0.02) or target_update_interval > 1",
                stacklevel=3,
            )
        if not 0.0 <= self.return_scale_decay < 1.0:
            raise ValueError(f"return_scale_decay must be in [0, 1), got {self.return_scale_decay}")
        self._check_horizons()
        if not 0.0 <= self.td_lambda <= 1.0:
            raise ValueError(f"td_lambda must be in [0, 1], got {self.td_lambda}")
        self._check_observations()
        for key, option in (
            ("use_decoder", "reconstruction_coef"),
            ("use_inverse_dynamics", "inverse_dynamics_coef"),
            ("use_self_prediction", "self_prediction_horizon"),
        ):
            if key in self.policy_kwargs:
                raise ValueError(f"Set {option} > 0 instead of policy_kwargs['{key}'] to build that head")

    def _check_observations(self) -> None:
        if isinstance(self.observation_space, spaces.Dict):
            raise ValueError(
                f"{type(self).__name__} does not support Dict observations yet: wrap the env in gymnasium's "
                "FlattenObservation and use MlpPolicy, or keep a single image observation and use CnnPolicy"
            )
        if not isinstance(self.image_shift, int | np.integer) or self.image_shift < 0:
            raise ValueError(f"image_shift must be an integer >= 0 (0: off), got {self.image_shift!r}")
        if self.image_shift and len(self.observation_space.shape or ()) != 3:
            raise ValueError(
                f"image_shift shifts images, but the observations have shape {self.observation_space.shape}: use image_shift=0"
            )

    def _check_horizons(self) -> None:
        if self.imagination_horizon < 1:
            raise ValueError(f"imagination_horizon must be >= 1, got {self.imagination_horizon}")
        for name, what in (
            ("overshooting_horizon", "rewards"),
            ("latent_overshooting_horizon", "posteriors"),
            ("self_prediction_horizon", "embeddings"),
        ):
            horizon = getattr(self, name)
            if not isinstance(horizon, int | np.integer) or horizon < 0:
                raise ValueError(f"{name} must be an integer >= 0 (0: off), got {horizon!r}")
            if horizon >= self.sequence_length:
                raise ValueError(
                    f"{name} ({horizon}) must be shorter than sequence_length ({self.sequence_length}): "
                    f"the predicted {what} are compared with the window's"
                )

    def _check_speed_options(self) -> None:
        if self.precision not in PRECISIONS:
            hint = " (float16 would need a gradient scaler: use bfloat16)" if self.precision == "float16" else ""
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}{hint}")
        if self.precision == "bfloat16" and self.device.type == "cuda" and not th.cuda.is_bf16_supported():
            raise ValueError(f"precision='bfloat16' needs a GPU with bfloat16 support; {self.device} has none: use float32")
        if not isinstance(self.torch_compile, bool | dict):
            raise ValueError(f"torch_compile must be a bool or a dict of torch.compile options, got {self.torch_compile!r}")

    def _make_replay_buffer(self) -> None:
        if self.replay_buffer_class is None:
            self.replay_buffer_class = SequenceReplayBuffer
        kwargs = dict(self.replay_buffer_kwargs)
        if issubclass(self.replay_buffer_class, SequenceReplayBuffer):
            if kwargs.setdefault("sequence_length", self.sequence_length) != self.sequence_length:
                raise ValueError("Set sequence_length on the algorithm, not in replay_buffer_kwargs")
        else:
            raise ValueError(f"replay_buffer_class must be a SequenceReplayBuffer subclass, got {self.replay_buffer_class}")
        self.replay_buffer = self.replay_buffer_class(  # type: ignore[assignment]
            self.buffer_size,
            self.observation_space,
            self.action_space,
            device=self.device,
            n_envs=self.n_envs,
            optimize_memory_usage=self.optimize_memory_usage,
            **kwargs,
        )

    def _setup_model(self) -> None:
        self._check_hyperparameters()
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        if self.keep_freed_memory and not memory.keep_freed_memory():
            warnings.warn("keep_freed_memory=True has no effect here: the C library is not glibc", stacklevel=2)
        if self.replay_buffer is None:
            self._make_replay_buffer()
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space,
            self.action_space,
            self.lr_schedule,
            use_decoder=self.reconstruction_coef > 0,
            use_inverse_dynamics=self.inverse_dynamics_coef > 0,
            use_self_prediction=self.self_prediction_horizon > 0,
            actor_learning_rate=self.actor_learning_rate,
            critic_learning_rate=self.critic_learning_rate,
            **self.policy_kwargs,
        )
        self.policy = self.policy.to(self.device)
        self._create_aliases()
        if self.channels_last:
            self.world_model.use_channels_last()
        if self.torch_compile:
            self.world_model.compile_for_training(**(self.torch_compile if isinstance(self.torch_compile, dict) else {}))
        self._convert_train_freq()

    def _create_aliases(self) -> None:
        self.world_model = self.policy.world_model
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target

    @property
    def uses_target_critic(self) -> bool:
        """Whether the λ-returns bootstrap from the target critic (``tau < 1`` or ``target_update_interval > 1``)."""
        return self.tau < 1.0 or self.target_update_interval > 1

    # ------------------------------------------------------------------ world model
    def _world_model_losses(self, batch: SequenceReplayBufferSamples) -> tuple[dict[str, th.Tensor], RSSMState]:
        """
        Losses of the world model on a batch of sequences (``B`` windows of length ``T``).

        :return: ``(losses, posterior)``: unweighted scalar losses by name and the posterior states ``(B, T, ·)``.
        """
        observations = self.policy.preprocess(batch.observations)  # [B, T, *obs_shape]
        if self.image_shift:
            observations = random_shift(observations, self.image_shift)
        embed = self.world_model.embed(observations)  # [B, T, embed_dim]
        posterior, prior_mean, prior_std = self.world_model.rssm.observe(embed, batch.actions, batch.is_first)
        features = WorldModel.features(posterior)  # [B, T, feature_dim]
        # r_{t-1} is predicted from the state it led to; the zero reward stored at episode starts is not learned.
        valid = 1.0 - batch.is_first
        reward_error = 0.5 * (self.world_model.reward(features) - batch.rewards).pow(2)
        losses = {"reward_loss": (reward_error * valid).sum() / valid.sum().clamp(min=1.0)}
        losses["kl_loss_clamped"], losses["kl_loss"] = kl_loss(
            posterior.mean, posterior.std, prior_mean, prior_std, self.kl_free_nats, self.kl_balance
        )
        if self.world_model.continuation_head is not None:
            logits = self.world_model.continuation_logits(features)
            losses["continuation_loss"] = F.binary_cross_entropy_with_logits(logits, 1.0 - batch.is_terminal)
        if self.bisim_coef > 0:
            losses["bisim_loss"] = self._bisimulation_term(posterior, prior_mean, prior_std, batch)
        if self.world_model.decoder is not None:
            losses["reconstruction_loss"] = self._reconstruction_term(features, observations)
        if self.world_model.inverse_dynamics_head is not None:
            losses["inverse_dynamics_loss"] = self._inverse_dynamics_term(embed, batch)
        open_loop_horizon = max(self.overshooting_horizon, self.latent_overshooting_horizon, self.self_prediction_horizon)
        if open_loop_horizon > 0:
            open_loop = self._open_loop_features(posterior, batch, open_loop_horizon)  # one rollout for all terms
            if self.overshooting_horizon > 0:
                losses["overshooting_loss"] = self._overshooting_term(open_loop, batch)
            if self.latent_overshooting_horizon > 0:
                losses["latent_overshooting_loss_clamped"], losses["latent_overshooting_loss"] = (
                    self._latent_overshooting_term(open_loop, posterior, batch)
                )
            if self.self_prediction_horizon > 0:
                losses["self_prediction_loss"] = self._self_prediction_term(open_loop, embed, batch)
        return losses, posterior

    def _bisimulation_term(
        self,
        posterior: RSSMState,
        prior_mean: th.Tensor,
        prior_std: th.Tensor,
        batch: SequenceReplayBufferSamples,
    ) -> th.Tensor:
        """
        Eq. (3) over pairs formed by a random permutation of all ``(b, t)`` states that have a successor in
        the same episode. For state ``s_t`` the reward is ``r_t`` (stored at ``t + 1``) and the next-state
        Gaussian is the prior ``p(s_{t+1} | f(h_t, s_t, a_t))``.
        """
        has_next = batch.is_first[:, 1:] == 0  # [B, T-1]
        stoch = posterior.stoch[:, :-1][has_next]  # [N, Z]: the state the dynamics continue from
        latent = stoch if self.bisim_latent == "sample" else posterior.mean[:, :-1][has_next]  # what is regularised
        reward = self.bisim_reward_scale * batch.rewards[:, 1:][has_next]  # [N]
        action = batch.actions[:, 1:][has_next]  # [N, A]: a_t, stored with o_{t+1}
        next_mean, next_std = prior_mean[:, 1:][has_next], prior_std[:, 1:][has_next]
        permutation = th.randperm(latent.shape[0], device=latent.device)
        if self.bisim_pairing == "same_action":
            with th.no_grad():
                rssm = self.world_model.rssm
                deter = posterior.deter[:, :-1][has_next]
                partner_deter = rssm.transition(deter[permutation], stoch[permutation], action)
                partner_next_mean, partner_next_std = rssm.prior(partner_deter)
        else:
            partner_next_mean, partner_next_std = next_mean[permutation], next_std[permutation]
        return bisimulation_loss(
            latent,
            latent[permutation],
            reward,
            reward[permutation],
            next_mean,
            next_std,
            partner_next_mean,
            partner_next_std,
            self.gamma if self.bisim_gamma is None else self.bisim_gamma,
            latent_distance=self.bisim_latent_distance,
        )

    def _overshooting_term(self, open_loop: th.Tensor, batch: SequenceReplayBufferSamples) -> th.Tensor:
        """
        Reward overshooting: score the rewards predicted from the first ``K = overshooting_horizon`` steps of the prior
        rolled from every posterior state (:meth:`_open_loop_features`); steps past the window or into a new episode
        are masked in the loss.

        :param open_loop: Open-loop model states, shape ``(K', B·T, feature_dim)`` with ``K' >= K``.
        """
        batch_size, length = batch.is_first.shape
        features = open_loop[: self.overshooting_horizon]  # [K, B*T, F]
        predicted = self.world_model.reward(features).view(-1, batch_size, length)  # [K, B, T]
        return open_loop_reward_loss(predicted, batch.rewards, batch.is_first)

    def _latent_overshooting_term(
        self, open_loop: th.Tensor, posterior: RSSMState, batch: SequenceReplayBufferSamples
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Latent overshooting: fit the priors of the first ``K = latent_overshooting_horizon`` steps of the prior rolled
        from every posterior state (:meth:`_open_loop_features`) to the posteriors of those steps, masked as for
        overshooting.

        :param open_loop: Open-loop model states ``[s, h]``, shape ``(K', B·T, feature_dim)`` with ``K' >= K``.
        :return: ``(loss, kl)`` as :func:`~sb3_dbd.losses.latent_overshooting_loss` returns them.
        """
        rssm = self.world_model.rssm
        deter = open_loop[: self.latent_overshooting_horizon, :, rssm.stoch_size :]  # [K, B*T, deter]
        prior_mean, prior_std = rssm.prior(deter)
        shape = (-1, *posterior.mean.shape)  # [K, B, T, Z]
        return latent_overshooting_loss(
            prior_mean.view(shape), prior_std.view(shape), posterior.mean, posterior.std, batch.is_first, self.kl_free_nats
        )

    def _self_prediction_term(self, open_loop: th.Tensor, embed: th.Tensor, batch: SequenceReplayBufferSamples) -> th.Tensor:
        """
        Self-prediction: predict the embeddings of ``o_{t+1} … o_{t+K}`` from the first ``K = self_prediction_horizon``
        steps of the prior rolled from every posterior state (:meth:`_open_loop_features`), masked as for overshooting.

        :param open_loop: Open-loop model states, shape ``(K', B·T, feature_dim)`` with ``K' >= K``.
        """
        features = open_loop[: self.self_prediction_horizon]  # [K, B*T, F]
        predicted = self.world_model.predict_embedding(features).view(-1, *embed.shape)  # [K, B, T, E]
        return self_prediction_loss(predicted, embed, batch.is_first)

    def _open_loop_features(self, posterior: RSSMState, batch: SequenceReplayBufferSamples, horizon: int) -> th.Tensor:
        """
        Model states after rolling the prior ``1 … K`` steps from every posterior state ``(b, t)`` under the recorded
        actions ``a_t … a_{t+K−1}`` (stored with ``o_{t+1} … o_{t+K}``); all ``B·T`` starts run as one batch. Reward
        overshooting, latent overshooting and self-prediction share one rollout, as long as the longest of their horizons.

        :return: Shape ``(K, B·T, feature_dim)``.
        """
        actions = th.stack([shift_left(batch.actions, k).flatten(0, 1) for k in range(1, horizon + 1)])  # [K, B*T, A]
        return self.world_model.rssm.rollout(posterior.deter.flatten(0, 1), posterior.stoch.flatten(0, 1), actions)

    def _inverse_dynamics_term(self, embed: th.Tensor, batch: SequenceReplayBufferSamples) -> th.Tensor:
        """
        Predict ``a_t`` (stored with ``o_{t+1}``) from the embeddings of ``o_t`` and ``o_{t+1}``, for every ``t`` of a
        window whose successor is in the same episode.
        """
        has_next = batch.is_first[:, 1:] == 0  # [B, T-1]
        predicted = self.world_model.inverse_dynamics(embed[:, :-1][has_next], embed[:, 1:][has_next])  # [N, A]
        return inverse_dynamics_loss(predicted, batch.actions[:, 1:][has_next])

    def _reconstruction_term(self, features: th.Tensor, observations: th.Tensor) -> th.Tensor:
        """Unit-Gaussian negative log-likelihood of the observations (up to its constant), summed over pixels."""
        assert self.world_model.decoder is not None
        target = observations.flatten(0, 1)  # [B*T, *obs_shape]
        if target.ndim == 4:
            target = target - 0.5  # images are modelled centred, as the encoder sees them
        prediction = self.world_model.decode(features.flatten(0, 1))
        return 0.5 * (prediction - target).pow(2).flatten(1).sum(dim=1).mean()

    def _weighted_world_model_loss(self, losses: dict[str, th.Tensor]) -> th.Tensor:
        total = self.reward_coef * losses["reward_loss"] + self.kl_coef * losses["kl_loss_clamped"]
        total = total + losses.get("continuation_loss", 0.0)
        total = total + self.bisim_coef * losses.get("bisim_loss", 0.0)
        total = total + self.overshooting_coef * losses.get("overshooting_loss", 0.0)
        total = total + self.latent_overshooting_coef * losses.get("latent_overshooting_loss_clamped", 0.0)
        total = total + self.inverse_dynamics_coef * losses.get("inverse_dynamics_loss", 0.0)
        total = total + self.self_prediction_coef * losses.get("self_prediction_loss", 0.0)
        return total + self.reconstruction_coef * losses.get("reconstruction_loss", 0.0)

    # ------------------------------------------------------------------ behaviour
    def _behavior_losses(self, posterior: RSSMState) -> dict[str, th.Tensor]:
        """
        Imagine ``H`` steps from every posterior state, then the actor loss −E[λ-return] (gradients through the
        frozen world model and critic) and the value regression onto the detached λ-returns (Dreamer eq. 7–8).
        With ``normalize_returns`` the returns are divided by ``max(1, S)`` in the actor loss, and with
        ``actor_entropy_coef`` the actor also maximises ``η·H[π]`` (single-sample estimate ``−log π(a)``).
        The λ-returns bootstrap from the target critic when :attr:`uses_target_critic`, else from the critic.
        """
        deter = posterior.deter.detach().flatten(0, 1)  # [N, deter]
        stoch = posterior.stoch.detach().flatten(0, 1)  # [N, stoch]
        log_probs: list[th.Tensor] = []

        def act(features: th.Tensor) -> th.Tensor:
            action, log_prob = self.actor.sample(features)
            log_probs.append(log_prob)
            return action

        with frozen(self.world_model, self.critic):
            features, _ = self.world_model.rssm.imagine(deter, stoch, act, self.imagination_horizon)  # [H+1, N, F]
            rewards = self.world_model.reward(features[1:])  # [H, N]
            values = self._value(self.critic_target if self.uses_target_critic else self.critic, features)  # [H+1, N]
            if self.world_model.continuation_head is not None:
                continues = self.gamma * th.sigmoid(self.world_model.continuation_logits(features[1:]))
            else:
                continues = th.full_like(rewards, self.gamma)
            returns = lambda_return(rewards, values, continues, self.td_lambda)  # [H, N]
            # Weight of state k: probability of still being in the episode, discounted (detached).
            weights = th.cumprod(th.cat([th.ones_like(continues[:1]), continues[:-1]]), dim=0).detach()
            objective = returns / self._update_return_scale(returns) if self.normalize_returns else returns
            entropy = -th.stack(log_probs)  # [H, N]
            if self.actor_entropy_coef > 0:
                objective = objective + self.actor_entropy_coef * entropy
            actor_loss = -(weights * objective).mean()
        prediction = self.critic(features[:-1].detach()).squeeze(-1).float()  # [H, N], in symlog space with symlog_values
        target = symlog(returns.detach()) if self.symlog_values else returns.detach()
        value_loss = (weights * 0.5 * (prediction - target).pow(2)).mean()
        return {
            "actor_loss": actor_loss,
            "value_loss": value_loss,
            "imagined_return": returns[0].mean().detach(),
            "actor_entropy": entropy.mean().detach(),
        }

    def _value(self, critic: nn.Module, features: th.Tensor) -> th.Tensor:
        """:return: ``V(features)`` of ``critic`` (symexp of its output with ``symlog_values``), ``features.shape[:-1]``"""
        output = critic(features).squeeze(-1).float()
        return symexp(output) if self.symlog_values else output

    def _update_return_scale(self, returns: th.Tensor) -> th.Tensor:
        """Update the running 5–95% return range ``S`` with this batch and return ``max(1, S)`` (no gradient)."""
        scale = self.actor.return_scale
        scale.mul_(self.return_scale_decay).add_((1.0 - self.return_scale_decay) * return_range(returns))
        return scale.clamp(min=1.0)

    # ------------------------------------------------------------------ training loop
    def _step(self, optimizer: th.optim.Optimizer, module: nn.Module, loss: th.Tensor) -> th.Tensor:
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        return th.nn.utils.clip_grad_norm_(module.parameters(), self.max_grad_norm)

    def _check_finite(self, losses: dict[str, th.Tensor]) -> None:
        values = th.stack([loss.detach().float() for loss in losses.values()])
        if not bool(th.isfinite(values).all()):
            bad = [
                f"{name}={value:.4g}" for name, value in zip(losses, values.tolist(), strict=True) if not np.isfinite(value)
            ]
            raise ValueError(
                f"Non-finite loss at update {self._n_updates + 1}: {', '.join(bad)}. Parameters were not updated. "
                "Try a lower learning rate, a smaller bisim_coef or max_grad_norm."
            )

    def _autocast(self) -> th.autocast:
        """The autocast context of the training forward passes (a no-op at ``precision="float32"``)."""
        return th.autocast(self.device.type, dtype=th.bfloat16, enabled=self.precision == "bfloat16")

    def _gradient_step(self, batch: SequenceReplayBufferSamples) -> dict[str, th.Tensor]:
        with self._autocast():
            losses, posterior = self._world_model_losses(batch)
            losses["world_model_loss"] = self._weighted_world_model_loss(losses)
        self._check_finite(losses)
        model_grad_norm = self._step(self.world_model.optimizer, self.world_model, losses["world_model_loss"])
        self.world_model.optimizer.step()

        with self._autocast():
            behavior = self._behavior_losses(posterior)
        self._check_finite(behavior)
        actor_grad_norm = self._step(self.actor.optimizer, self.actor, behavior["actor_loss"])
        self.actor.optimizer.step()
        critic_grad_norm = self._step(self.critic.optimizer, self.critic, behavior["value_loss"])
        self.critic.optimizer.step()
        if self.uses_target_critic and (self._n_updates + 1) % self.target_update_interval == 0:
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)

        metrics = {name: loss.detach() for name, loss in {**losses, **behavior}.items() if not name.endswith("_clamped")}
        metrics.update(
            model_grad_norm=model_grad_norm,
            actor_grad_norm=actor_grad_norm,
            critic_grad_norm=critic_grad_norm,
            latent_l1_norm=posterior.stoch.detach().abs().sum(-1).mean(),
        )
        if self.normalize_returns:
            metrics["return_scale"] = self.actor.return_scale.clone()
        return metrics

    def train(self, gradient_steps: int, batch_size: int = 50) -> None:
        """
        ``gradient_steps`` updates, each: one world-model step on ``batch_size`` sequences, then one actor and
        one critic step on trajectories imagined from its posterior states.
        """
        self.policy.set_training_mode(True)
        learning_rate = self.lr_schedule(self._current_progress_remaining)
        update_learning_rate(self.world_model.optimizer, learning_rate)
        history: dict[str, list[th.Tensor]] = defaultdict(list)
        for _ in update_steps(self, gradient_steps, show_bar=getattr(self, "_show_update_bar", False)):
            batch = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            for name, value in self._gradient_step(batch).items():
                history[name].append(value)  # kept on the device: one transfer per train() call
            self._n_updates += 1
        self.policy.set_training_mode(False)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/learning_rate", learning_rate)
        for name, values in history.items():
            self.logger.record(f"train/{name}", th.stack(values).float().mean().item())

    # ------------------------------------------------------------------ acting with a recurrent latent
    def _setup_learn(
        self, total_timesteps: int, callback: MaybeCallback = None, reset_num_timesteps: bool = True, *args, **kwargs
    ):
        env_reset = reset_num_timesteps or self._last_obs is None
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, *args, **kwargs)
        if env_reset:
            # The env was reset: restart the latent and open new episodes in the buffer.
            self._last_latent = None
            self.replay_buffer.start_new_episodes()
        return result

    def _sample_action(self, learning_starts: int, action_noise=None, n_envs: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """
        Filter the latent with the new observation (also during random warm-up, so it is valid when learning
        starts), pick an action (uniform before ``learning_starts``, else the actor's sample plus Gaussian
        exploration noise), and remember the action actually taken as ``a_{t-1}`` of the next step.
        """
        assert self._last_obs is not None, "self._last_obs was not set"
        if self._last_latent is None:
            self._last_latent = self.policy.initial_state(n_envs)
        _, latent = self.policy.predict(
            self._last_obs, state=self._last_latent, episode_start=self._last_episode_starts, deterministic=False
        )
        if self.num_timesteps < learning_starts:
            scaled_action = self.policy.scale_action(np.array([self.action_space.sample() for _ in range(n_envs)]))
        else:
            scaled_action = latent[2] + self.exploration_noise * np.random.randn(*latent[2].shape)
        buffer_action = np.clip(scaled_action, -1.0, 1.0).astype(np.float32)
        self._last_latent = (latent[0], latent[1], buffer_action)
        return self.policy.unscale_action(buffer_action), buffer_action

    def _store_transition(self, replay_buffer, buffer_action, new_obs, reward, dones, infos) -> None:
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        # new_obs of a finished env is already the first observation of its next episode.
        self._last_episode_starts = np.asarray(dones, dtype=bool).copy()

    def learn(
        self: SelfDBD,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDBD:
        self._show_update_bar = progress_bar  # read by train(): a bar over each update phase
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name or self._tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    # ------------------------------------------------------------------ persistence
    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "world_model", "actor", "critic", "critic_target", "_last_latent"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "world_model.optimizer", "actor.optimizer", "critic.optimizer"], []

    def save(self, path: str | pathlib.Path | io.BufferedIOBase, exclude=None, include=None) -> None:
        """Save the model; a file path is written atomically (to a temporary file, then renamed)."""
        if isinstance(path, io.BufferedIOBase):
            super().save(path, exclude=exclude, include=include)
            return
        path = pathlib.Path(path)
        if path.suffix == "":
            path = path.with_suffix(".zip")
        buffer = io.BytesIO()
        super().save(buffer, exclude=exclude, include=include)
        _atomic_write(path, buffer.getvalue())

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Pickle the replay buffer; a file path is written atomically (to a temporary file, then renamed)."""
        if isinstance(path, io.BufferedIOBase):
            super().save_replay_buffer(path)
            return
        path = pathlib.Path(path)
        if path.suffix == "":
            path = path.with_suffix(".pkl")
        _atomic_write(path, pickle.dumps(self.replay_buffer, protocol=pickle.HIGHEST_PROTOCOL))

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """Load a replay buffer saved by :meth:`save_replay_buffer`; a corrupt file raises a ``ValueError``."""
        try:
            super().load_replay_buffer(path, truncate_last_traj)
        except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError) as error:
            raise ValueError(
                f"Could not load the replay buffer from {path}: the file is corrupt or truncated ({error})"
            ) from error
        self.replay_buffer.start_new_episodes()

    @classmethod
    def load(cls, path, env=None, device="auto", custom_objects=None, print_system_info=False, force_reset=True, **kwargs):  # type: ignore[override]
        """SB3's ``load``; a corrupt or truncated file raises a ``ValueError`` naming it."""
        try:
            return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        except (zipfile.BadZipFile, EOFError, KeyError, pickle.UnpicklingError, RuntimeError, AssertionError) as error:
            raise ValueError(
                f"Could not load a {cls.__name__} model from {path}: the file is corrupt or truncated ({error})"
            ) from error


class Dreamer(DBD):
    """
    The Dreamer (v1) baseline: the same agent with a convolutional observation decoder trained by pixel
    reconstruction and no bisimulation term (``reconstruction_coef=1``, ``bisim_coef=0``). Any other
    :class:`DBD` argument is accepted; a non-zero ``bisim_coef`` gives the hybrid.

    :param policy: The policy (see :class:`DBD`).
    :param env: The environment.
    :param bisim_coef: Weight of the bisimulation loss (0).
    :param reconstruction_coef: Weight of the reconstruction loss (1).
    :param kwargs: Other :class:`DBD` arguments.
    """

    _tb_log_name: ClassVar[str] = "Dreamer"

    def __init__(
        self,
        policy: str | type[DBDPolicy],
        env: GymEnv | str | None,
        bisim_coef: float = 0.0,
        reconstruction_coef: float = 1.0,
        **kwargs: Any,
    ):
        super().__init__(policy, env, bisim_coef=bisim_coef, reconstruction_coef=reconstruction_coef, **kwargs)
