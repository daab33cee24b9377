"""World-model-only fitting on a paired-render dataset, and the benchmark's metrics of the fitted latents.

- :func:`trajectory_buffer`: a :class:`~sb3_dbd.buffers.SequenceReplayBuffer` filled with one trajectory, one env
  stream per rendering of it, so that windows are sampled as in :meth:`DBD.train`; :func:`dataset_buffer` does it for
  a :class:`~sb3_dbd.datasets.PairedDataset`, one stream per view.
- :func:`fit_world_model`: ``K`` updates of a :class:`~sb3_dbd.DBD` / :class:`~sb3_dbd.Dreamer` world model by
  :meth:`DBD._world_model_step`, the step :meth:`DBD.train` takes (same losses, weights and optimizer); no actor or
  critic.
- :func:`prior_metrics`: how far the prior, rolled forward as imagination rolls it, predicts the held-out rewards.
- :func:`filter_embeddings`, :func:`filter_views`: the filtered posterior (deterministic: posterior means) of every
  entry of a trajectory's streams, of a dataset's views.
- :func:`evaluate_representation`: the metrics of :mod:`sb3_dbd.representation_metrics` and :mod:`sb3_dbd.metrics`
  on the held-out-video renders.
- :func:`bisimulation_scatter`: latent distances against an on-data bisimulation distance (Figure 2a of the paper).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.utils import update_learning_rate
from tqdm.auto import trange

from sb3_dbd.buffers import SequenceReplayBuffer
from sb3_dbd.datasets import HELDOUT_VIEW, TRAINING_VIEWS, PairedDataset
from sb3_dbd.dbd import DBD
from sb3_dbd.losses import kl_loss
from sb3_dbd.metrics import order_distance, rank_correlation
from sb3_dbd.open_loop import open_loop_error
from sb3_dbd.representation_metrics import (
    discounted_reward_distance,
    invariance_ratio,
    other_indices,
    probe_r2_transfer,
    reward_error_heldout,
    state_targets,
)
from sb3_dbd.type_aliases import RSSMState
from sb3_dbd.world_model import WorldModel

__all__ = [
    "bisimulation_scatter",
    "dataset_buffer",
    "evaluate_representation",
    "filter_embeddings",
    "filter_views",
    "fit_world_model",
    "model_buffer",
    "model_images",
    "prior_metrics",
    "trajectory_buffer",
]


def _check_views(dataset: PairedDataset, views: Sequence[str]) -> tuple[str, ...]:
    views = tuple(views)
    missing = [view for view in views if view not in dataset.observations]
    if not views or missing:
        raise ValueError(f"views must name views of the dataset, which has {dataset.views}; got {views}")
    return views


def model_images(model: DBD, images: np.ndarray) -> np.ndarray:
    """
    ``(N, H, W, 3)`` images in the layout of ``model``'s observation space: as they are, or channels first
    ``(N, 3, H, W)`` where SB3 transposed the env's images (``VecTransposeImage``).

    :raises ValueError: the images fit neither layout
    """
    shape = tuple(model.observation_space.shape or ())
    if shape == images.shape[1:]:
        return images
    if shape == (images.shape[3], *images.shape[1:3]):
        return np.ascontiguousarray(images.transpose(0, 3, 1, 2))
    raise ValueError(
        f"The model observes {shape} but the dataset's images are {images.shape[1:]}: build the model on an env "
        "of the dataset's image size"
    )


def trajectory_buffer(
    observations: np.ndarray,
    observation_space: spaces.Box,
    actions: np.ndarray,
    rewards: np.ndarray,
    is_first: np.ndarray,
    *,
    sequence_length: int,
    device: th.device | str = "cpu",
) -> SequenceReplayBuffer:
    """
    A replay buffer holding one trajectory once per stream, each stream in its own env, added transition by transition
    as :meth:`DBD.collect_rollouts` adds them. Episode ends are stored as time limits (the DeepMind Control tasks have
    no terminal states). Entry ``t`` holds ``o_t`` and what led to it, as in :class:`~sb3_dbd.datasets.PairedDataset`.

    :param observations: ``(N, V, *obs_shape)``: the observations of the ``V`` streams (e.g. renders under ``V`` videos)
    :param observation_space: the space of one observation
    :param actions: ``(N, action_dim)`` ``a_{t-1}``, shared by the streams
    :param rewards: ``(N,)`` ``r_{t-1}``
    :param is_first: ``(N,)`` bool, the first entry of each episode
    :param sequence_length: length of the sampled windows
    :param device: device of the sampled tensors
    :return: the filled buffer; ``buffer.sample(batch_size)`` draws ``(batch_size, sequence_length)`` windows
    """
    n_streams = observations.shape[1]
    buffer = SequenceReplayBuffer(
        len(is_first) * n_streams,
        observation_space,
        spaces.Box(-1.0, 1.0, actions.shape[1:], np.float32),
        device=device,
        n_envs=n_streams,
        sequence_length=sequence_length,
    )
    is_last = np.append(is_first[1:], True)
    for t in range(1, len(is_first)):
        if is_first[t]:
            continue
        done = bool(is_last[t])
        buffer.add(
            observations[t - 1],
            observations[t],
            np.repeat(actions[t][None], n_streams, axis=0),
            np.full(n_streams, rewards[t]),
            np.full(n_streams, done),
            [{"TimeLimit.truncated": done} for _ in range(n_streams)],
        )
    return buffer


def dataset_buffer(
    dataset: PairedDataset,
    views: Sequence[str] = TRAINING_VIEWS,
    *,
    sequence_length: int,
    device: th.device | str = "cpu",
    channels_first: bool = False,
) -> SequenceReplayBuffer:
    """
    :func:`trajectory_buffer` of the dataset's renders, one stream per view.

    :param dataset: the paired dataset
    :param views: the views to store, e.g. the training videos ``("A", "B")``
    :param sequence_length: length of the sampled windows
    :param device: device of the sampled tensors
    :param channels_first: store the images as ``(3, H, W)``, as SB3 hands them to a ``CnnPolicy``
    :return: the filled buffer; ``buffer.sample(batch_size)`` draws ``(batch_size, sequence_length)`` windows
    """
    views = _check_views(dataset, views)
    images = np.stack([dataset.observations[view] for view in views], axis=1)  # [N, V, H, W, 3]
    if channels_first:
        images = np.ascontiguousarray(images.transpose(0, 1, 4, 2, 3))  # [N, V, 3, H, W]
    space = spaces.Box(0, 255, images.shape[2:], np.uint8)
    return trajectory_buffer(
        images, space, dataset.actions, dataset.rewards, dataset.is_first, sequence_length=sequence_length, device=device
    )


def model_buffer(model: DBD, dataset: PairedDataset, views: Sequence[str], sequence_length: int) -> SequenceReplayBuffer:
    """:func:`dataset_buffer` of ``views`` with the images laid out as ``model`` takes them, on its device."""
    images = dataset.observations[views[0]][:1]
    channels_first = model_images(model, images).shape != images.shape
    return dataset_buffer(dataset, views, sequence_length=sequence_length, device=model.device, channels_first=channels_first)


def fit_world_model(
    model: DBD,
    dataset: PairedDataset,
    gradient_steps: int,
    *,
    views: Sequence[str] = TRAINING_VIEWS,
    batch_size: int | None = None,
    progress_bar: bool = False,
) -> dict[str, np.ndarray]:
    """
    Fit the world model of ``model`` on the dataset's renders for ``gradient_steps`` updates of
    :meth:`DBD._world_model_step`, at the model's current learning rate; the actor and critic are not touched.

    :param model: a set-up :class:`~sb3_dbd.DBD` or :class:`~sb3_dbd.Dreamer` whose observation space matches the
        dataset's images
    :param dataset: the paired dataset
    :param gradient_steps: number of updates ``K``, ``>= 1``
    :param views: the views trained on (default: the two training videos)
    :param batch_size: windows per update (default ``model.batch_size``)
    :param progress_bar: show a progress bar of the updates
    :return: every logged metric of each update (``world_model_loss``, ``reward_loss``, ...), arrays of shape ``(K,)``
    """
    if not isinstance(gradient_steps, int | np.integer) or gradient_steps < 1:
        raise ValueError(f"gradient_steps must be an integer >= 1, got {gradient_steps!r}")
    buffer = model_buffer(model, dataset, views, model.sequence_length)
    model.policy.set_training_mode(True)
    update_learning_rate(model.world_model.optimizer, model.lr_schedule(model._current_progress_remaining))
    history: dict[str, list[th.Tensor]] = defaultdict(list)
    try:
        for _ in trange(gradient_steps, desc="world-model updates", disable=not progress_bar):
            metrics, _ = model._world_model_step(buffer.sample(batch_size or model.batch_size))
            for name, value in metrics.items():
                history[name].append(value)
    finally:
        model.policy.set_training_mode(False)
    return {name: th.stack(values).float().cpu().numpy() for name, values in history.items()}


@th.no_grad()
def _embed(model: DBD, images: np.ndarray, chunk_size: int = 256) -> th.Tensor:
    """Encoder embeddings of ``(N, H, W, 3)`` uint8 images, ``(N, embed_dim)``."""
    chunks = []
    for start in range(0, len(images), chunk_size):
        chunk = model_images(model, images[start : start + chunk_size])
        observations = model.policy.preprocess(th.as_tensor(chunk, device=model.device))
        chunks.append(model.world_model.embed(observations[None])[0])
    return th.cat(chunks)


@th.no_grad()
def filter_embeddings(model: DBD, embeds: th.Tensor, actions: np.ndarray, is_first: np.ndarray) -> RSSMState:
    """
    Filter ``V`` streams of one trajectory from its first entry, with posterior means (no sampling), resetting the
    state at each episode start as acting does.

    :param model: the model
    :param embeds: the encoder's embeddings of each stream's observations, ``(N, V, embed_dim)``
    :param actions: ``(N, action_dim)`` ``a_{t-1}``, shared by the streams
    :param is_first: ``(N,)`` bool, the first entry of each episode
    :return: the posterior states, fields of shape ``(N, V, ·)``
    """
    model.policy.set_training_mode(False)
    rssm = model.world_model.rssm
    n_streams = embeds.shape[1]
    actions = th.as_tensor(actions, device=model.device)
    keep = th.as_tensor(~is_first, dtype=th.float32, device=model.device)
    deter, stoch = rssm.initial(n_streams, model.device)
    states: list[RSSMState] = []
    for t in range(len(is_first)):
        action = (actions[t] * keep[t]).expand(n_streams, -1)
        state = rssm.filter_step(deter * keep[t], stoch * keep[t], action, embeds[t], deterministic=True)
        deter, stoch = state.deter, state.stoch
        states.append(state)
    return RSSMState(*(th.stack(field) for field in zip(*states, strict=True)))


@th.no_grad()
def filter_views(model: DBD, dataset: PairedDataset, views: Sequence[str]) -> dict[str, tuple[RSSMState, th.Tensor]]:
    """
    :func:`filter_embeddings` of every view of the dataset.

    :return: view -> ``(posterior, embed)``: the posterior states, fields of shape ``(N, ·)``, and the embeddings
        ``(N, embed_dim)``
    """
    views = _check_views(dataset, views)
    model.policy.set_training_mode(False)
    embeds = th.stack([_embed(model, dataset.observations[view]) for view in views], dim=1)  # [N, V, E]
    stacked = filter_embeddings(model, embeds, dataset.actions, dataset.is_first)  # [N, V, ·]
    return {view: (RSSMState(*(field[:, index] for field in stacked)), embeds[:, index]) for index, view in enumerate(views)}


def _features(state: RSSMState) -> np.ndarray:
    return WorldModel.features(state).cpu().numpy().astype(np.float64)


@th.no_grad()
def evaluate_representation(
    model: DBD,
    fit_dataset: PairedDataset,
    eval_dataset: PairedDataset,
    *,
    n_rank_samples: int = 300,
    seed: int = 0,
) -> dict[str, float]:
    """
    The benchmark's metrics of a model on ``eval_dataset`` (a trajectory it was not fitted on). Latents are the
    deterministic filter's ``[μ, h]``; physical targets are :func:`~sb3_dbd.representation_metrics.state_targets`.

    - ``invariance_ratio`` (``background_shift``, ``state_sensitivity``): from ``h_t`` of the filter on video A, the
      posterior means for ``o_A(t)``, ``o_C(t)`` and ``o_A(t')``, ``t'`` a random other step.
    - ``trajectory_invariance_ratio`` (``trajectory_background_shift``, ``trajectory_state_sensitivity``): ``[μ, h]``
      of the filters on A and on C, run separately.
    - ``probe_r2_transfer``: ridge probe fitted on ``fit_dataset``'s video-A latents, scored on ``eval_dataset``'s
      video-C latents; ``probe_r2_train_video`` scores the same probe on ``eval_dataset``'s video-A latents.
    - ``reward_error_heldout``: the reward head on the video-C latents, RMS error over the rewards' std.
    - ``order_distance``, ``rank_correlation``: :mod:`sb3_dbd.metrics` on ``n_rank_samples`` evenly spaced video-C
      latents against the standardised targets.
    - The dynamics imagination rolls forward (:func:`prior_metrics`): ``open_loop_reward_error_5`` and
      ``open_loop_reward_error_15``, and ``prior_kl``.

    :param model: the (fitted or untrained) model
    :param fit_dataset: the dataset the probe is fitted on (the model's training data)
    :param eval_dataset: the dataset scored
    :param n_rank_samples: steps used by the O(n²) rank metrics
    :param seed: seed of the ``t'`` pairing
    :return: metric name -> value
    """
    anchor_view = TRAINING_VIEWS[0]
    fitted = filter_views(model, fit_dataset, [anchor_view])[anchor_view][0]
    scored = filter_views(model, eval_dataset, [anchor_view, HELDOUT_VIEW])
    (state_a, embed_a), (state_c, embed_c) = scored[anchor_view], scored[HELDOUT_VIEW]
    rssm = model.world_model.rssm
    others = th.as_tensor(other_indices(len(eval_dataset), np.random.default_rng(seed)), device=model.device)
    mean_c, _ = rssm.posterior(state_a.deter, rssm.posterior_embed(embed_c))
    mean_other, _ = rssm.posterior(state_a.deter, rssm.posterior_embed(embed_a[others]))
    step = invariance_ratio(state_a.mean.cpu().numpy(), mean_c.cpu().numpy(), mean_other.cpu().numpy())
    features_a, features_c = _features(state_a), _features(state_c)
    trajectory = invariance_ratio(features_a, features_c, features_a[others.cpu().numpy()])

    train_targets = state_targets(fit_dataset.states, fit_dataset.angle_columns)
    targets = state_targets(eval_dataset.states, eval_dataset.angle_columns)
    valid = ~eval_dataset.is_first
    predicted = model.world_model.reward(WorldModel.features(state_c)).cpu().numpy()
    ranked = np.linspace(0, len(eval_dataset) - 1, min(n_rank_samples, len(eval_dataset))).astype(int)
    scale = np.where(train_targets.std(axis=0) > 0, train_targets.std(axis=0), 1.0)
    return {
        "invariance_ratio": step.ratio,
        "background_shift": step.background_shift,
        "state_sensitivity": step.state_sensitivity,
        "trajectory_invariance_ratio": trajectory.ratio,
        "trajectory_background_shift": trajectory.background_shift,
        "trajectory_state_sensitivity": trajectory.state_sensitivity,
        "probe_r2_transfer": probe_r2_transfer(_features(fitted), train_targets, features_c, targets),
        "probe_r2_train_video": probe_r2_transfer(_features(fitted), train_targets, features_a, targets),
        "reward_error_heldout": reward_error_heldout(predicted[valid], eval_dataset.rewards[valid]),
        "order_distance": order_distance(features_c[ranked], targets[ranked] / scale),
        "rank_correlation": rank_correlation(features_c[ranked], targets[ranked] / scale),
        "prior_kl": float(kl_loss(state_c.mean, state_c.std, *rssm.prior(state_c.deter), free_nats=0.0)[1]),
        **prior_metrics(model, eval_dataset),
    }


#: Open-loop steps at which :func:`prior_metrics` scores the prior.
OPEN_LOOP_STEPS = (5, 15)


@th.no_grad()
def prior_metrics(model: DBD, dataset: PairedDataset, n_windows: int = 512, context: int = 5) -> dict[str, float]:
    """
    How well the prior, which imagination rolls forward, follows the held-out video: :func:`~sb3_dbd.open_loop.open_loop_error`
    on ``n_windows`` windows of the held-out view (``context`` filtered observations, then the prior's samples rolled
    forward under the recorded actions), as ``open_loop_reward_error_<k>`` for ``k`` in :data:`OPEN_LOOP_STEPS`: the
    reward error over steps ``1 … k`` relative to the best constant's, the median reward (1 or more: chance).
    The windows are drawn from the current random states, which are restored afterwards.

    :param model: the (fitted or untrained) model
    :param dataset: the dataset scored
    :param n_windows: windows drawn
    :param context: observations filtered before each rollout
    :return: metric name -> value
    """
    buffer = model_buffer(model, dataset, [HELDOUT_VIEW], context + max(OPEN_LOOP_STEPS))
    errors = open_loop_error(model, n_windows, context, max(OPEN_LOOP_STEPS), buffer=buffer)
    return {f"open_loop_reward_error_{k}": errors.relative_reward_error(k) for k in OPEN_LOOP_STEPS}


@th.no_grad()
def bisimulation_scatter(
    model: DBD,
    dataset: PairedDataset,
    *,
    view: str = HELDOUT_VIEW,
    n_pairs: int = 1000,
    horizon: int = 30,
    gamma: float = 0.9,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """
    Pairs of steps: the L1 distance of their posterior means under ``view`` against
    :func:`~sb3_dbd.representation_metrics.discounted_reward_distance` of the ``horizon`` rewards recorded after each
    (only steps whose next ``horizon`` rewards lie in their episode are drawn).

    :return: ``(latent_distance, bisimulation_distance)``, each ``(n_pairs,)``
    """
    state, _ = filter_views(model, dataset, [view])[view]
    episode = np.cumsum(dataset.is_first)
    starts = np.arange(len(dataset) - horizon)
    starts = starts[episode[starts] == episode[starts + horizon]]
    if len(starts) < 2:
        raise ValueError(f"The dataset has no two steps followed by {horizon} rewards in their episode: lower horizon")
    rng = np.random.default_rng(seed)
    first, second = rng.choice(starts, n_pairs), rng.choice(starts, n_pairs)
    windows = np.arange(1, horizon + 1)
    rewards = dataset.rewards.astype(np.float64)
    bisim = discounted_reward_distance(rewards[first[:, None] + windows], rewards[second[:, None] + windows], gamma)
    mean = state.mean.cpu().numpy().astype(np.float64)
    return np.abs(mean[first] - mean[second]).sum(axis=1), bisim
