"""Deep Bisimulation Dreaming (DBD) as an SB3 off-policy algorithm."""

import copy
import warnings
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import polyak_update, update_learning_rate
from torch import nn
from torch.nn import functional as F

from sb3_dbd import memory
from sb3_dbd.augmentation import random_shift
from sb3_dbd.auxiliary import check_auxiliary_losses
from sb3_dbd.bisimulation import bisimulation_term
from sb3_dbd.buffers import SequenceReplayBuffer, terminations
from sb3_dbd.checks import (
    CheckedKeywords,
    check_finite_losses,
    check_policy_kwargs,
    check_ranges,
    check_update_memory,
    is_integer,
    undone_unless_finite,
)
from sb3_dbd.losses import kl_loss, lambda_return, return_range, symexp, symlog
from sb3_dbd.persistence import CrashSafeSaving, check_device
from sb3_dbd.policies import Actor, CnnPolicy, DBDPolicy, MlpPolicy, MultiInputPolicy
from sb3_dbd.progress import ProgressBarCallback, update_steps
from sb3_dbd.removed_options import migrate_saved_options, migrate_saved_parameters
from sb3_dbd.type_aliases import LatentState, RSSMState, SequenceReplayBufferSamples
from sb3_dbd.world_model import WorldModel

__all__ = ["DBD", "DEFAULT_AUXILIARY_LOSSES"]

SelfDBD = TypeVar("SelfDBD", bound="DBD")

#: Updates at the start of a run over which a KL that never leaves its floor is warned about.
KL_FLOOR_WARNING_UPDATES = 100

#: DBD's default auxiliary terms: self-prediction of the encoder's embeddings 1…5 steps ahead through the prior. With
#: the bisimulation term alone the latent's state did not survive imagination and DBD trailed rewards alone from states
#: (214.5 against 594.9 with it, docs/lab/2026-12-21-why-dbd-trails.md). ``auxiliary_losses={}`` turns it off.
DEFAULT_AUXILIARY_LOSSES: dict[str, dict[str, Any]] = {"self_prediction": {"horizon": 5}}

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


def gradient_norm(module: nn.Module) -> th.Tensor:
    """Euclidean norm of the gradients of ``module``'s parameters, all together (0 where none has a gradient)."""
    norms = [parameter.grad.norm() for parameter in module.parameters() if parameter.grad is not None]
    return th.linalg.vector_norm(th.stack(norms)) if norms else th.zeros(())


class DBD(CheckedKeywords, CrashSafeSaving, OffPolicyAlgorithm):
    """
    Deep Bisimulation Dreaming: a Dreamer-v1 agent whose world model has no observation decoder; its stochastic
    latents are instead regularised so that their L1 distances match a bisimulation metric (eq. 3 of the DBD
    paper). The actor and the value network learn in imagination from λ-returns, with analytic gradients
    through the learned dynamics (Hafner et al. 2020, "Dream to Control", https://arxiv.org/abs/1912.01603).
    The bisimulation loss follows Zhang et al. 2021 (DBC, https://arxiv.org/abs/2006.10742). Each update is one
    world-model step, then one behaviour step (:meth:`train`). What every option does, and what it measured, is in
    docs/algorithm.md.

    Defaults are Dreamer v1's (``danijar/dreamer`` ``define_config``) translated from env frames to agent steps
    at action repeat 2: prefill 5000 frames → ``learning_starts=2500``; 100 updates every 1000 frames →
    ``train_freq=500, gradient_steps=100``. The KL is DreamerV2's balanced KL without free nats: with Dreamer v1's
    3 free nats and no decoder the prior, which imagination rolls forward, does not train.

    :param policy: ``"CnnPolicy"`` (images), ``"MlpPolicy"`` (vectors) or a :class:`DBDPolicy` subclass.
    :param env: The environment (gymnasium id, env or VecEnv), with a ``Box`` action space.
    :param learning_rate: World-model learning rate, constant or schedule (6e-4, Dreamer v1).
    :param actor_learning_rate: Actor learning rate (8e-5, Dreamer v1).
    :param critic_learning_rate: Value-network learning rate (8e-5, Dreamer v1).
    :param buffer_size: Replay capacity in entries (≈ agent steps), all envs together (1e6, SB3's default).
    :param learning_starts: Agent steps of uniform random actions before training (2500: Dreamer v1's 5000 frames).
    :param batch_size: Number of sequences per gradient step (50, Dreamer v1).
    :param sequence_length: Length of each sequence (50, Dreamer v1).
    :param imagination_horizon: Length ``H`` of imagined rollouts (15, Dreamer v1).
    :param gamma: Discount factor, also the ``c_T`` of the bisimulation metric unless ``bisim_gamma`` is set (0.99).
    :param td_lambda: λ of the λ-returns (0.95, Dreamer v1).
    :param train_freq: Update every ``train_freq`` steps (500: Dreamer v1's 1000 frames), or a ``(n, "step"|"episode")`` tuple.
    :param gradient_steps: Gradient steps per update (100, Dreamer v1); -1 means as many as steps collected.
    :param kl_free_nats: Free nats: floor of the batch-mean KL(posterior ‖ prior) (0: none; Dreamer v1 uses 3.0, under
        which a decoder-free model's KL sits, so that its prior gets no gradient: docs/algorithm.md).
    :param kl_coef: Weight of the KL term (1.0, Dreamer v1).
    :param kl_balance: KL balancing ``α``, the weight of the prior's side of the KL (0.8, DreamerV2: the prior learns
        toward the posterior faster than the posterior is pulled toward the prior; 0.5 is Dreamer v1's plain KL).
    :param reward_coef: Weight of the reward negative log-likelihood (1.0, Dreamer v1).
    :param bisim_coef: Weight of the bisimulation loss (0.5, DBC's weight; 0: no bisimulation term).
    :param reconstruction_coef: Weight of the observation reconstruction loss (0: no decoder is built; 1 in the
        Dreamer baseline; both non-zero gives the hybrid).
    :param bisim_pairing: ``"own_action"`` (default, DBC's released code: each state with its own stored action,
        reward and next state) or ``"same_action"`` (the paper: the partner's next state and reward are predicted under
        the row's action).
    :param bisim_gamma: Discount ``c_T`` of the bisimulation metric ``(1 − c_T)·k·|Δr| + c_T·W2`` (None: ``gamma``, as
        the paper; a separate value as in Kemertas & Aumentado-Armstrong 2021).
    :param bisim_reward_scale: Factor ``k`` on the rewards in that metric (100: ``1/(1 − c_T)`` gives DBC's released
        ``|Δr| + c_T·W2``; the paper's eq. 3 is ``k = 1``).
    :param bisim_latent: Latent the bisimulation loss regularises: ``"mean"`` (default, the posterior mean) or
        ``"sample"`` (the paper's reparameterised posterior sample).
    :param auxiliary_losses: Auxiliary world-model losses beside the paper's, ``{name: {parameter: value}}``
        (:mod:`sb3_dbd.auxiliary`; ``{}`` or None: none). The default is :data:`DEFAULT_AUXILIARY_LOSSES`, a 5-step
        self-prediction of the encoder's embeddings. Each is logged as ``train/<name>_loss``.
    :param image_shift: Random shifts of the world model's training images by up to this many pixels, one offset per
        window (:func:`~sb3_dbd.augmentation.random_shift`, DrQ's pad 4; 0: none). Image observations only.
    :param actor_entropy_coef: Weight ``η`` of an entropy bonus on the actor (0: Dreamer v1; DreamerV3 uses 3e-4).
    :param normalize_returns: Divide the actor's objective by ``max(1, S)``, ``S`` a running average of the 5th–95th
        percentile range of the λ-returns (False; DreamerV3).
    :param return_scale_decay: Decay of that running average (0.99, DreamerV3).
    :param tau: Polyak coefficient ``θ' ← τ·θ + (1 − τ)·θ'`` of the target critic that bootstraps the λ-returns (1.0:
        with ``target_update_interval=1``, Dreamer v1's self-bootstrap; DreamerV2 copies every 100 steps).
    :param target_update_interval: Gradient steps between target-critic updates (1: Dreamer v1; DreamerV2: 100).
    :param symlog_values: The critic predicts ``symlog(V)`` and regresses onto ``symlog`` of the λ-returns (False;
        DreamerV3). Use it with a target critic (``tau < 1``); without one it warns.
    :param exploration_noise: Std of the Gaussian noise added to actions in ``[-1, 1]`` when collecting (0.3, Dreamer v1).
    :param max_grad_norm: Global gradient-norm clip of each optimizer (100, Dreamer v1).
    :param precision: ``"float32"`` (default) or ``"bfloat16"``: the forward passes of :meth:`train` under
        ``torch.autocast``; parameters, optimizer states and losses stay float32, acting too.
    :param channels_last: Channels-last (NHWC) convolution weights and image batches (True: the encoder's convolutions
        and their gradients take about a third less time on CPUs); values are unchanged.
    :param torch_compile: Compile the training step's encoder, RSSM steps and decoder with ``torch.compile`` (False;
        ``True`` or a dict of ``torch.compile`` options).
    :param keep_freed_memory: Make glibc's ``malloc`` keep freed memory for reuse, process-wide (False;
        :func:`sb3_dbd.memory.keep_freed_memory`); values are unchanged.
    :param replay_buffer_class: Replay buffer class (default :class:`SequenceReplayBuffer`).
    :param replay_buffer_kwargs: Extra replay buffer keyword arguments.
    :param policy_kwargs: Architecture, Dreamer v1's by default: ``deter_size`` (200), ``stoch_size`` (30),
        ``rssm_hidden_size`` (200), ``hidden_size`` (400), ``cnn_depth`` (32), ``activation_fn`` (ELU), ``net_arch``,
        ``use_continuation`` (False, as Dreamer v1 on DMC, which has no terminal states; :class:`DBDPolicy`).
    :param stats_window_size: Window size for the rollout logging averages (100).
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
    saved_state_dicts: ClassVar[tuple[str, ...]] = ("policy", "world_model.optimizer", "actor.optimizer", "critic.optimizer")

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
        kl_free_nats: float = 0.0,
        kl_coef: float = 1.0,
        kl_balance: float = 0.8,
        reward_coef: float = 1.0,
        bisim_coef: float = 0.5,
        reconstruction_coef: float = 0.0,
        bisim_pairing: str = "own_action",
        bisim_gamma: float | None = None,
        bisim_reward_scale: float = 100.0,
        bisim_latent: str = "mean",
        auxiliary_losses: dict[str, dict[str, Any]] | None = DEFAULT_AUXILIARY_LOSSES,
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
        channels_last: bool = True,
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
        check_device(device)  # before SB3 reads it: a clear error naming the argument, as in load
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
            # Stated, so that a saved model says it: models saved before this default had a continuation head.
            policy_kwargs={"use_continuation": False, **(policy_kwargs or {})},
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
        self.auxiliary_losses = copy.deepcopy(auxiliary_losses)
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
        self._waiting_for_window = False
        self._warned_termination = False
        self._kl_floor_updates = 0  # updates of the first KL_FLOOR_WARNING_UPDATES whose KL sat under the floor
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup
    def _check_hyperparameters(self) -> None:
        check_ranges(self)
        self._check_speed_options()
        if self.symlog_values and not self.uses_target_critic:
            warnings.warn(
                "symlog_values=True without a target critic can diverge (the critic bootstraps through its own symexp); "
                "set tau < 1 (e.g. tau=0.02) or target_update_interval > 1",
                stacklevel=3,
            )
        check_auxiliary_losses(self.auxiliary_losses, self.sequence_length)
        self._check_observations()
        if "use_decoder" in self.policy_kwargs:
            raise ValueError("Set reconstruction_coef > 0 instead of policy_kwargs['use_decoder'] to build the decoder")
        check_policy_kwargs(self.policy_class, self.policy_kwargs)
        check_update_memory(self)

    def _check_observations(self) -> None:
        if isinstance(self.observation_space, spaces.Dict):
            raise ValueError(
                f"{type(self).__name__} does not support Dict observations yet: wrap the env in gymnasium's "
                "FlattenObservation and use MlpPolicy, or keep a single image observation and use CnnPolicy"
            )
        shift = self.image_shift
        if not (is_integer(shift) and shift >= 0):
            raise ValueError(f"image_shift must be an integer >= 0 (pixels), got {shift!r}")
        shape = getattr(self.observation_space, "shape", None) or ()
        if shift and len(shape) != 3:
            raise ValueError(f"image_shift={shift} shifts images, but the observations have shape {shape}: use image_shift=0")
        if shift and 2 * shift >= min(shape[1:]):
            raise ValueError(f"image_shift={shift} must be less than half the image size {shape[1:]}")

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
        migrate_saved_options(self.__dict__)  # a model saved by an earlier version: see sb3_dbd.removed_options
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
            auxiliary_losses=self.auxiliary_losses,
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

    def set_parameters(self, load_path_or_dict, exact_match: bool = True, device: th.device | str = "auto") -> None:
        """SB3's ``set_parameters``; the parameters of a model saved by an earlier version are renamed first."""
        params = load_path_or_dict
        if not isinstance(params, dict):
            _, params, _ = load_from_zip_file(load_path_or_dict, device=device, load_data=False)
        if "policy" in params:
            params = {**params, "policy": migrate_saved_parameters(params["policy"])}
        super().set_parameters(params, exact_match=exact_match, device=device)

    # ------------------------------------------------------------------ world model
    def _world_model_losses(self, batch: SequenceReplayBufferSamples) -> tuple[dict[str, th.Tensor], RSSMState]:
        """
        The world model's losses on ``B`` windows of length ``T``: reward, KL and continuation (Dreamer v1, DBD eq. 1),
        the representation term (bisimulation, eq. 3, and/or reconstruction), then the auxiliary terms.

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
            gamma = self.gamma if self.bisim_gamma is None else self.bisim_gamma
            losses["bisim_loss"] = bisimulation_term(
                self.world_model.rssm, posterior, prior_mean, prior_std, batch, gamma,
                pairing=self.bisim_pairing, latent=self.bisim_latent, reward_scale=self.bisim_reward_scale,
                reward_head=self.world_model.reward,
            )  # fmt: skip
        if self.world_model.decoder is not None:
            losses["reconstruction_loss"] = self.world_model.reconstruction_loss(features, observations)
        for name, term in self.world_model.auxiliary.items():
            losses[f"{name}_loss"] = term.loss(batch, posterior, embed, self.world_model)
        return losses, posterior

    def _weighted_world_model_terms(self, losses: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
        """The terms of the world-model loss, each with its weight, by the name of its loss in ``losses``."""
        weights = {
            "reward_loss": self.reward_coef,
            "kl_loss_clamped": self.kl_coef,
            "continuation_loss": 1.0,
            "bisim_loss": self.bisim_coef,
            "reconstruction_loss": self.reconstruction_coef,
            **{f"{name}_loss": term.coef for name, term in self.world_model.auxiliary.items()},
        }
        return {name: weight * losses[name] for name, weight in weights.items() if name in losses}

    def _weighted_world_model_loss(self, losses: dict[str, th.Tensor]) -> th.Tensor:
        reward, *others = self._weighted_world_model_terms(losses).values()
        return sum(others, reward)

    # ------------------------------------------------------------------ behaviour
    def _behavior_losses(self, posterior: RSSMState) -> dict[str, th.Tensor]:
        """
        Imagine ``H`` steps from every posterior state, then the actor loss −E[λ-return] (gradients through the
        frozen world model and critic) and the value regression onto the detached λ-returns (Dreamer eq. 7–8).
        With ``normalize_returns`` the returns are divided by ``max(1, S)`` in the actor loss, and with
        ``actor_entropy_coef`` the actor also maximises ``η·H[π]`` (single-sample estimate ``−log π(a)``).
        The λ-returns bootstrap from the target critic when :attr:`uses_target_critic`, else from the critic, whose one
        forward pass then serves both losses (:meth:`_behavior_step` takes each loss's gradient for its own network).
        """
        deter = posterior.deter.detach().flatten(0, 1)  # [N, deter]
        stoch = posterior.stoch.detach().flatten(0, 1)  # [N, stoch]
        log_probs: list[th.Tensor] = []

        def act(features: th.Tensor) -> th.Tensor:
            action, log_prob = self.actor.sample(features)
            log_probs.append(log_prob)
            return action

        with frozen(self.world_model):
            features, _ = self.world_model.rssm.imagine(deter, stoch, act, self.imagination_horizon)  # [H+1, N, F]
            rewards = self.world_model.reward(features[1:])  # [H, N]
            output = (self.critic_target if self.uses_target_critic else self.critic)(features).squeeze(-1).float()
            values = symexp(output) if self.symlog_values else output  # [H+1, N]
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
        # [H, N], in symlog space with symlog_values; without a target critic, the output above at the same states.
        prediction = self.critic(features[:-1].detach()).squeeze(-1).float() if self.uses_target_critic else output[:-1]
        target = symlog(returns.detach()) if self.symlog_values else returns.detach()
        value_loss = (weights * 0.5 * (prediction - target).pow(2)).mean()
        return {
            "actor_loss": actor_loss,
            "value_loss": value_loss,
            "imagined_return": returns[0].mean().detach(),
            "actor_entropy": entropy.mean().detach(),
        }

    def _update_return_scale(self, returns: th.Tensor) -> th.Tensor:
        """Update the running 5–95% return range ``S`` with this batch and return ``max(1, S)`` (no gradient)."""
        scale = self.actor.return_scale
        scale.mul_(self.return_scale_decay).add_((1.0 - self.return_scale_decay) * return_range(returns))
        return scale.clamp(min=1.0)

    # ------------------------------------------------------------------ training loop
    def _step(
        self,
        optimizer: th.optim.Optimizer,
        module: nn.Module,
        loss: th.Tensor,
        retain_graph: bool = False,
        measured: nn.Module | None = None,
    ) -> tuple[th.Tensor, th.Tensor | None]:
        """
        Gradient of ``loss`` for ``module``'s parameters only (no other network's), clipped.

        :return: The gradient norm before the clip, and that of ``measured`` (a part of ``module``; None without it).
        """
        optimizer.zero_grad(set_to_none=True)
        loss.backward(inputs=list(module.parameters()), retain_graph=retain_graph)
        measured_norm = None if measured is None else gradient_norm(measured)
        return th.nn.utils.clip_grad_norm_(module.parameters(), self.max_grad_norm), measured_norm

    def _autocast(self) -> th.autocast:
        """The autocast context of the training forward passes (a no-op at ``precision="float32"``)."""
        return th.autocast(self.device.type, dtype=th.bfloat16, enabled=self.precision == "bfloat16")

    def _world_model_step(self, batch: SequenceReplayBufferSamples) -> tuple[dict[str, th.Tensor], RSSMState]:
        """
        One world-model update: every world-model loss of :meth:`_world_model_losses`, weighted, then one step of
        the world-model optimizer.

        :param batch: ``B`` windows of length ``T``.
        :return: ``(metrics, posterior)``: the detached losses (``world_model_loss`` is the weighted sum),
            ``model_grad_norm``, ``prior_grad_norm`` (of the prior network ``p(s_t | h_t)``, before the clip: 0 when
            nothing trains the prior), ``kl_below_floor`` (1 when the KL was clamped at ``kl_free_nats``),
            ``latent_l1_norm`` (mean L1 norm of the posterior samples) and
            ``latent_mean_spread`` (mean L1 distance of the posterior means from their batch average: a collapse of the
            means shows here, below the samples' noise), and the posterior states ``(B, T, ·)`` (not detached).
        """
        with self._autocast():
            losses, posterior = self._world_model_losses(batch)
            losses["world_model_loss"] = self._weighted_world_model_loss(losses)
        check_finite_losses(losses, self._n_updates + 1, batch)
        model_grad_norm, prior_grad_norm = self._step(
            self.world_model.optimizer, self.world_model, losses["world_model_loss"], measured=self.world_model.rssm.prior_net
        )
        self.world_model.optimizer.step()
        metrics = {name: loss.detach() for name, loss in losses.items() if not name.endswith("_clamped")}
        means = posterior.mean.detach().flatten(0, -2)
        metrics.update(
            model_grad_norm=model_grad_norm,
            prior_grad_norm=prior_grad_norm,
            kl_below_floor=(losses["kl_loss"].detach() < self.kl_free_nats).float(),
            latent_l1_norm=posterior.stoch.detach().abs().sum(-1).mean(),
            latent_mean_spread=(means - means.mean(0)).abs().sum(-1).mean(),
        )
        return metrics, posterior

    def _behavior_step(self, posterior: RSSMState) -> dict[str, th.Tensor]:
        """
        One actor step and one critic step on trajectories imagined from ``posterior`` (:meth:`_behavior_losses`),
        then the target-critic update when it is due.

        :param posterior: Posterior states ``(B, T, ·)`` of :meth:`_world_model_step` (detached here).
        :return: The detached behaviour losses and metrics, with ``actor_grad_norm`` and ``critic_grad_norm``.
        """
        with self._autocast():
            behavior = self._behavior_losses(posterior)
        check_finite_losses(behavior, self._n_updates + 1)
        # Without a target critic the value loss backpropagates through the critic pass that the actor loss also uses:
        # the critic's gradients come first and keep that pass, which the actor's backward pass then frees.
        shared = not self.uses_target_critic
        critic_grad_norm, _ = self._step(self.critic.optimizer, self.critic, behavior["value_loss"], retain_graph=shared)
        actor_grad_norm, _ = self._step(self.actor.optimizer, self.actor, behavior["actor_loss"])
        self.actor.optimizer.step()
        self.critic.optimizer.step()
        if self.uses_target_critic and (self._n_updates + 1) % self.target_update_interval == 0:
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
        metrics = {name: value.detach() for name, value in behavior.items()}
        metrics.update(actor_grad_norm=actor_grad_norm, critic_grad_norm=critic_grad_norm)
        if self.normalize_returns:
            metrics["return_scale"] = self.actor.return_scale.clone()
        return metrics

    def _gradient_step(self, batch: SequenceReplayBufferSamples) -> dict[str, th.Tensor]:
        """
        One update: :meth:`_world_model_step` on ``batch``, then :meth:`_behavior_step` from its posterior. If either
        raises (a non-finite loss) or the update leaves a parameter non-finite, every parameter and optimizer state is
        put back as it was before the update (:func:`sb3_dbd.checks.undone_unless_finite`).
        """
        optimizers = [self.world_model.optimizer, self.actor.optimizer, self.critic.optimizer]
        with undone_unless_finite(self.policy, optimizers, self._n_updates + 1):
            metrics, posterior = self._world_model_step(batch)
            return {**metrics, **self._behavior_step(posterior)}

    def train(self, gradient_steps: int, batch_size: int = 50) -> None:
        """
        ``gradient_steps`` updates, each: one world-model step on ``batch_size`` sequences, then one actor and
        one critic step on trajectories imagined from its posterior states.
        """
        if not self._holds_a_window():
            return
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
        self._check_kl_floor(history["kl_below_floor"])
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/learning_rate", learning_rate)
        self.logger.record("train/actor_learning_rate", self.actor.optimizer.param_groups[0]["lr"])
        self.logger.record("train/critic_learning_rate", self.critic.optimizer.param_groups[0]["lr"])
        for name, values in history.items():
            self.logger.record(f"train/{name}", th.stack(values).float().mean().item())

    def _check_kl_floor(self, below_floor: list[th.Tensor]) -> None:
        """
        Warn once when the KL sat under ``kl_free_nats`` in every one of the run's first
        :data:`KL_FLOOR_WARNING_UPDATES` updates: the clamp then passed no gradient to the prior.

        :param below_floor: ``kl_below_floor`` of each update of the :meth:`train` call that just ended, in order.
        """
        first = self._n_updates - len(below_floor)
        counted = below_floor[: max(0, KL_FLOOR_WARNING_UPDATES - first)]
        if not counted or self.kl_free_nats <= 0:
            return
        self._kl_floor_updates += int(th.stack(counted).sum().item())
        if first + len(counted) == KL_FLOOR_WARNING_UPDATES and self._kl_floor_updates == KL_FLOOR_WARNING_UPDATES:
            warnings.warn(
                f"The KL sat under its floor kl_free_nats={self.kl_free_nats} in all of the first "
                f"{KL_FLOOR_WARNING_UPDATES} updates, so the prior p(s_t | h_t), which imagination rolls forward, got no "
                "gradient from it: nothing fits it to the filter's states (train/kl_below_floor, "
                "train/prior_grad_norm). Set kl_free_nats=0 (DBD's default, with kl_balance=0.8), or lower it below "
                "train/kl_loss.",
                stacklevel=2,
            )

    def _holds_a_window(self) -> bool:
        """
        Whether an env stream of the replay buffer holds a full ``sequence_length`` window to train on. After
        ``load`` without the replay buffer, ``learning_starts`` is already passed and the buffer is empty: updates
        wait until a stream fills, with one log line when the wait begins.
        """
        longest = int(self.replay_buffer.stream_sizes().max())
        if longest >= self.sequence_length:
            self._waiting_for_window = False
            return True
        if not self._waiting_for_window:
            self._waiting_for_window = True
            self.logger.info(
                f"Updates wait for a full window: the longest env stream of the replay buffer holds {longest} of the "
                f"sequence_length={self.sequence_length} entries (step {self.num_timesteps})."
            )
        return False

    def _update_current_progress_remaining(self, num_timesteps: int, total_timesteps: int) -> None:
        """
        SB3's progress, clipped at 0: collection ends at the first multiple of ``train_freq`` × ``n_envs`` past
        ``total_timesteps``, and a schedule asked beyond its end (a linear one goes negative) would give the last round
        of updates a rate the schedule never meant.
        """
        super()._update_current_progress_remaining(num_timesteps, total_timesteps)
        self._current_progress_remaining = max(0.0, self._current_progress_remaining)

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

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        """SB3's, with the env-step bar of :class:`sb3_dbd.progress.ProgressBarCallback` (time left at the average rate)."""
        if progress_bar:
            callback = [*(callback if isinstance(callback, list) else [] if callback is None else [callback])]
            callback.append(ProgressBarCallback())
        return super()._init_callback(callback, progress_bar=False)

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
        if not self._warned_termination and self.world_model.continuation_head is None:
            self._warn_if_terminated(dones, infos)
        # new_obs of a finished env is already the first observation of its next episode.
        self._last_episode_starts = np.asarray(dones, dtype=bool).copy()

    def _warn_if_terminated(self, dones: np.ndarray, infos: list[dict[str, Any]]) -> None:
        """One warning when an episode terminates (not a time limit) and the world model cannot predict it."""
        if terminations(dones, infos).any():
            self._warned_termination = True
            warnings.warn(
                f"An episode of the env terminated (step {self.num_timesteps}), but the world model has no continuation "
                "head, so imagination treats every state as non-terminal. For envs that terminate, pass "
                "policy_kwargs=dict(use_continuation=True).",
                stacklevel=2,
            )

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
        return [
            *super()._excluded_save_params(),
            "world_model",
            "actor",
            "critic",
            "critic_target",
            "_last_latent",
            "_waiting_for_window",
            "_warned_termination",
            "_kl_floor_updates",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return list(self.saved_state_dicts), []
