"""Auxiliary world-model losses: research terms beside the paper's, behind one interface.

A term is an :class:`AuxiliaryLoss`, a ``nn.Module`` whose heads are its own submodules. The world model holds the
terms (``WorldModel.auxiliary``), so their heads are saved and optimised with it. The algorithm configures them
through one argument, ``auxiliary_losses={"self_prediction": {"horizon": 5}}``: the keys are names in
:data:`AUXILIARY_LOSSES`, the values the term's own parameters (``coef`` is every term's weight).
"""

import difflib
import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import torch as th
from torch import nn

from sb3_dbd.checks import is_finite_number, is_integer
from sb3_dbd.losses import n_step_returns, self_prediction_loss, shift_left
from sb3_dbd.torch_layers import build_mlp
from sb3_dbd.type_aliases import RSSMState, SequenceReplayBufferSamples
from sb3_dbd.world_model import RSSM, WorldModel

__all__ = [
    "AUXILIARY_LOSSES",
    "AuxiliaryLoss",
    "HeadDims",
    "ReturnPrediction",
    "SelfPrediction",
    "build_auxiliary_losses",
    "check_auxiliary_losses",
    "open_loop_features",
]


@dataclass(frozen=True)
class HeadDims:
    """
    Sizes a term's heads are built from.

    :param feature_dim: Width of the model state ``[s, h]``.
    :param embed_dim: Width of the encoder's embedding.
    :param action_dim: Action dimension.
    :param hidden_sizes: Widths of a head's hidden layers (``net_arch[<name>]``, else two layers of ``hidden_size``).
    :param activation_fn: Activation class of the heads.
    """

    feature_dim: int
    embed_dim: int
    action_dim: int
    hidden_sizes: list[int]
    activation_fn: type[nn.Module]


class AuxiliaryLoss(nn.Module):
    """
    One auxiliary world-model loss. Subclasses set :attr:`name`, take their own parameters as keyword arguments of
    ``__init__`` after ``dims`` and ``coef``, check their values in :meth:`check` and compute the unweighted loss in
    :meth:`loss`. The algorithm adds ``coef · loss`` to the world-model loss and logs ``train/<name>_loss``.

    :param dims: Sizes of the heads.
    :param coef: Weight of the term in the world-model loss (>= 0).
    """

    #: Key of the term in ``auxiliary_losses`` and in the logs.
    name: ClassVar[str]

    def __init__(self, dims: HeadDims, coef: float = 1.0):
        super().__init__()
        self.coef = coef

    @classmethod
    def check(cls, params: dict[str, Any], sequence_length: int | None) -> None:
        """
        Raise a ``ValueError`` for a bad parameter value.

        :param params: The term's parameters as given in ``auxiliary_losses``.
        :param sequence_length: Length of the training windows (``None``: not known here).
        """
        coef = params.get("coef", 1.0)
        if not (is_finite_number(coef) and coef >= 0):
            raise ValueError(f"auxiliary_losses[{cls.name!r}]['coef'] must be a finite number >= 0, got {coef!r}")

    def loss(
        self,
        batch: SequenceReplayBufferSamples,
        posterior: RSSMState,
        embed: th.Tensor,
        world_model: WorldModel,
    ) -> th.Tensor:
        """
        :param batch: ``B`` windows of length ``T``.
        :param posterior: Posterior states of the windows, ``(B, T, ·)``.
        :param embed: Encoder embeddings of the windows' observations, shape ``(B, T, embed_dim)``.
        :param world_model: The :class:`~sb3_dbd.world_model.WorldModel` that holds this term.
        :return: The unweighted scalar loss.
        """
        raise NotImplementedError


def open_loop_features(rssm: RSSM, posterior: RSSMState, actions: th.Tensor, horizon: int) -> th.Tensor:
    """
    Model states after rolling the prior ``1 … K`` steps from every posterior state ``(b, t)`` under the recorded
    actions ``a_t … a_{t+K−1}`` (stored with ``o_{t+1} … o_{t+K}``; zeros past the window); all ``B·T`` starts run as
    one batch.

    :param rssm: The :class:`~sb3_dbd.world_model.RSSM`.
    :param posterior: Posterior states, ``(B, T, ·)``.
    :param actions: The windows' actions as stored, shape ``(B, T, action_dim)``.
    :param horizon: Open-loop steps ``K``.
    :return: Shape ``(K, B·T, feature_dim)``.
    """
    steps = th.stack([shift_left(actions, k).flatten(0, 1) for k in range(1, horizon + 1)])  # [K, B*T, A]
    return rssm.rollout(posterior.deter.flatten(0, 1), posterior.stoch.flatten(0, 1), steps)


def _check_horizon(name: str, horizon: Any, sequence_length: int | None, why: str) -> None:
    if not (is_integer(horizon) and horizon >= 1):
        raise ValueError(f"auxiliary_losses[{name!r}]['horizon'] must be an integer >= 1, got {horizon!r}")
    if sequence_length is not None and horizon >= sequence_length:
        raise ValueError(
            f"auxiliary_losses[{name!r}]['horizon'] ({horizon}) must be shorter than sequence_length ({sequence_length}): "
            f"{why}. Use a shorter horizon, a longer sequence_length, or leave the term out"
        )


class SelfPrediction(AuxiliaryLoss):
    """
    Self-prediction of the encoder's embeddings (SimSiam's stop-gradient cosine, Chen & He 2021, as EfficientZero's
    temporal consistency, Ye et al. 2021): from every posterior state the prior is rolled ``horizon`` steps under the
    recorded actions (:func:`open_loop_features`), a head predicts the embedding of each observation reached, and
    :func:`~sb3_dbd.losses.self_prediction_loss` scores it. The gradient reaches the transition, the prior and, through
    the start states, the encoder; the target embedding gets none.

    :param dims: Sizes of the head (``[s, h] → e``).
    :param coef: Weight of the term (1.0).
    :param horizon: Open-loop steps ``K`` (>= 1, shorter than ``sequence_length``).
    """

    name: ClassVar[str] = "self_prediction"

    def __init__(self, dims: HeadDims, coef: float = 1.0, *, horizon: int):
        super().__init__(dims, coef)
        self.horizon = int(horizon)
        self.head = build_mlp(dims.feature_dim, dims.hidden_sizes, dims.embed_dim, dims.activation_fn)

    @classmethod
    def check(cls, params: dict[str, Any], sequence_length: int | None) -> None:
        super().check(params, sequence_length)
        _check_horizon(cls.name, params["horizon"], sequence_length, "the predicted embeddings are compared with the window's")

    def loss(
        self,
        batch: SequenceReplayBufferSamples,
        posterior: RSSMState,
        embed: th.Tensor,
        world_model: WorldModel,
    ) -> th.Tensor:
        features = open_loop_features(world_model.rssm, posterior, batch.actions, self.horizon)  # [K, B*T, F]
        predicted = self.head(features).float().view(-1, *embed.shape)  # [K, B, T, E], float32 also under autocast
        return self_prediction_loss(predicted, embed, batch.is_first)


class ReturnPrediction(AuxiliaryLoss):
    """
    A multi-step task signal for the encoder (after MuDreamer, Burchi & Timofte 2024, which predicts values instead
    of pixels): a head on the posterior state ``[s, h]`` at ``t`` regresses the discounted mean of the ``horizon``
    rewards that followed in the data (:func:`~sb3_dbd.losses.n_step_returns` divided by ``Σ_j γ^j``, so that its scale
    is the reward's), by squared error where the window holds them. The gradient reaches the head, the filter and the
    encoder.

    :param dims: Sizes of the head (``[s, h] → 1``).
    :param coef: Weight of the term (1.0).
    :param horizon: Rewards summed ``H`` (>= 1, shorter than ``sequence_length``).
    :param gamma: Their discount, in ``[0, 1]`` (0.99).
    """

    name: ClassVar[str] = "return_prediction"

    def __init__(self, dims: HeadDims, coef: float = 1.0, *, horizon: int, gamma: float = 0.99):
        super().__init__(dims, coef)
        self.horizon = int(horizon)
        self.gamma = float(gamma)
        self.head = build_mlp(dims.feature_dim, dims.hidden_sizes, 1, dims.activation_fn)

    @classmethod
    def check(cls, params: dict[str, Any], sequence_length: int | None) -> None:
        super().check(params, sequence_length)
        _check_horizon(cls.name, params["horizon"], sequence_length, "the rewards summed must lie in the window")
        gamma = params.get("gamma", 0.99)
        if not (is_finite_number(gamma) and 0 <= gamma <= 1):
            raise ValueError(f"auxiliary_losses['return_prediction']['gamma'] must be a number in [0, 1], got {gamma!r}")

    def loss(
        self,
        batch: SequenceReplayBufferSamples,
        posterior: RSSMState,
        embed: th.Tensor,
        world_model: WorldModel,
    ) -> th.Tensor:
        returns, known = n_step_returns(batch.rewards, batch.is_first, self.horizon, self.gamma)
        returns = returns / sum(self.gamma**j for j in range(self.horizon))
        predicted = self.head(WorldModel.features(posterior)).squeeze(-1).float()  # [B, T]
        return (0.5 * (predicted - returns).pow(2) * known).sum() / known.sum().clamp(min=1.0)


#: The auxiliary terms by name.
AUXILIARY_LOSSES: dict[str, type[AuxiliaryLoss]] = {term.name: term for term in (SelfPrediction, ReturnPrediction)}


def _did_you_mean(name: str, choices: list[str]) -> str:
    close = difflib.get_close_matches(name, choices, n=1)
    return f" Did you mean {close[0]!r}?" if close else ""


def _parameters(term: type[AuxiliaryLoss]) -> tuple[list[str], list[str]]:
    """:return: ``(all, required)`` parameter names of a term (``dims`` excluded)."""
    signature = inspect.signature(term.__init__).parameters.values()
    names = [p.name for p in signature if p.name not in ("self", "dims")]
    required = [p.name for p in signature if p.name not in ("self", "dims") and p.default is inspect.Parameter.empty]
    return names, required


def check_auxiliary_losses(config: dict[str, dict[str, Any]] | None, sequence_length: int | None = None) -> None:
    """
    Check an ``auxiliary_losses`` argument: known names, known and complete parameters, valid values.

    :param config: ``{name: {parameter: value}}`` (``None`` or ``{}``: no auxiliary term).
    :param sequence_length: Length of the training windows, to check horizons against (``None``: not checked).
    :raises ValueError: Naming the term or parameter, with a "did you mean" hint for a misspelt name.
    """
    if config is None:
        return
    if not isinstance(config, dict):
        raise ValueError(f"auxiliary_losses must be a dict such as {{'self_prediction': {{'horizon': 5}}}}, got {config!r}")
    for name, params in config.items():
        if name not in AUXILIARY_LOSSES:
            hint = _did_you_mean(name, list(AUXILIARY_LOSSES))
            raise ValueError(f"Unknown auxiliary loss {name!r}; known: {sorted(AUXILIARY_LOSSES)}.{hint}")
        if not isinstance(params, dict):
            raise ValueError(f"auxiliary_losses[{name!r}] must be a dict of its parameters, got {params!r}")
        term = AUXILIARY_LOSSES[name]
        names, required = _parameters(term)
        for key in params:
            if key not in names:
                raise ValueError(
                    f"Unknown parameter {key!r} of auxiliary loss {name!r}; its parameters: {names}."
                    f"{_did_you_mean(key, names)}"
                )
        missing = [key for key in required if key not in params]
        if missing:
            raise ValueError(f"auxiliary_losses[{name!r}] needs {missing} (its parameters: {names})")
        term.check(params, sequence_length)


def build_auxiliary_losses(config: dict[str, dict[str, Any]] | None, dims_of: Callable[[str], HeadDims]) -> nn.ModuleDict:
    """
    Build the terms of an ``auxiliary_losses`` argument (checked first with :func:`check_auxiliary_losses`).

    :param config: ``{name: {parameter: value}}`` (``None`` or ``{}``: none).
    :param dims_of: Maps a term's name to the :class:`HeadDims` of its heads.
    :return: The terms by name, in the order given.
    """
    check_auxiliary_losses(config)
    return nn.ModuleDict({name: AUXILIARY_LOSSES[name](dims_of(name), **params) for name, params in (config or {}).items()})
