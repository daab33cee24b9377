"""Paired-render datasets: one physical trajectory rendered under several backgrounds.

:func:`collect_paired` steps a DeepMind Control task once and renders every step under two training-split videos
(views ``"A"`` and ``"B"``) and one held-out-split video (view ``"C"``), optionally also the clean scene
(``"clean"``). Frames are composed as :class:`~sb3_dbd.envs.pixel_env.DMCPixelEnv` composes them (one colour and
segmentation render, :class:`~sb3_dbd.envs.rendering.AgentMask`, :func:`~sb3_dbd.envs.compositing.composite`), so the
agent's pixels are identical across the views and only the background differs.

Entries follow the replay buffer's layout (:class:`~sb3_dbd.buffers.SequenceReplayBuffer`): entry ``t`` holds the
observation ``o_t``, the action ``a_{t-1}`` and reward ``r_{t-1}`` that led to it (zero where ``is_first``), and the
ground-truth physical state at ``o_t``.

The behaviour policy for cartpole (``policy="mixture"``, :class:`BehaviourMixture`) alternates segments of uniform
random actions with segments of a noisy energy-based swing-up and balance controller (:func:`cartpole_controller`),
so that the data holds the pole hanging, swinging, upright and falling.
"""

from __future__ import annotations

import json
import pathlib
import re
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "HELDOUT_VIEW",
    "TRAINING_VIEWS",
    "BehaviourMixture",
    "PairedDataset",
    "cartpole_controller",
    "collect_paired",
    "parse_env_id",
]

#: The two views rendered under different training-split videos.
TRAINING_VIEWS = ("A", "B")
#: The view rendered under a held-out-split video.
HELDOUT_VIEW = "C"
_FORMAT = 1
_ENV_ID = re.compile(r"^(?:sb3_dbd/)?(?P<domain>[a-z_]+)-(?P<task>[a-z_]+)(?:-video-(?:train|test))?(?:-v\d+)?$")

#: Behaviour policy: maps the physical state and a random generator to an action in ``[-1, 1]``.
Policy = Callable[[np.ndarray, np.random.Generator], np.ndarray]

# dm_control cartpole (cartpole.xml): a pole of mass 0.1 and length 1 on a hinge, its centre of mass 0.5 above it.
_POLE_MASS, _POLE_HALF_LENGTH, _GRAVITY = 0.1, 0.5, 9.81
_POLE_INERTIA = _POLE_MASS * (2 * _POLE_HALF_LENGTH) ** 2 / 3  # about the hinge


def parse_env_id(env_id: str) -> tuple[str, str]:
    """
    The dm_control ``(domain, task)`` of ``"cartpole-swingup"`` or an ``sb3_dbd/cartpole-swingup[-video-<split>]-v0`` id.

    :param env_id: short name or gymnasium id of a pixel task
    :return: ``(domain, task)``
    :raises ValueError: the id has neither form
    """
    match = _ENV_ID.match(env_id)
    if match is None:
        raise ValueError(
            f"env_id must name a DeepMind Control task as 'domain-task' (e.g. 'cartpole-swingup') or an "
            f"'sb3_dbd/domain-task-v0' id, got {env_id!r}"
        )
    return match["domain"], match["task"]


def cartpole_controller(
    state: np.ndarray, *, upright_cos: float = 0.85, energy_gain: float = 20.0, centring_gain: float = 0.5
) -> np.ndarray:
    """
    Scripted swing-up and balance controller for dm_control cartpole, a pure function of the physical state.

    Away from upright (``cos θ <= upright_cos``) it pumps energy into the pole (Åström & Furuta 2000):
    ``u = k_E·E·sign(ω cos θ) − k_x·(x + ẋ)``, with ``E = ½Iω² + m g l (cos θ − 1)`` the pole's energy relative to
    upright (negative below it). Near upright it balances with a fixed linear feedback
    ``u = 20 sin θ + 3ω + x + 1.5ẋ``. Without noise it swings the pole up and holds it (returns of about 600 on
    swingup and 800 on balance at action repeat 8).

    :param state: ``[x, θ, ẋ, ω]`` (``θ = 0`` upright, positive leaning towards ``+x``), shape ``(4,)``
    :param upright_cos: ``cos θ`` above which the balance law is used
    :param energy_gain: gain ``k_E`` of the energy pump
    :param centring_gain: gain ``k_x`` that keeps the cart away from the rail ends while swinging
    :return: the force command in ``[-1, 1]``, shape ``(1,)``
    """
    x, angle, x_dot, omega = np.asarray(state, dtype=np.float64)
    cos, sin = np.cos(angle), np.sin(angle)
    if cos > upright_cos:
        force = 20.0 * sin + 3.0 * omega + 1.0 * x + 1.5 * x_dot
    else:
        energy = 0.5 * _POLE_INERTIA * omega**2 + _POLE_MASS * _GRAVITY * _POLE_HALF_LENGTH * (cos - 1.0)
        force = energy_gain * energy * np.sign(omega * cos + 1e-6) - centring_gain * (x + x_dot)
    return np.clip(np.array([force]), -1.0, 1.0)


class BehaviourMixture:
    """
    A mixture of uniform random actions and a noisy scripted controller, in segments.

    Steps come in segments of geometric length (mean ``segment_steps``); each segment is random with probability
    ``random_fraction`` (uniform actions in ``[-1, 1]``), else it follows ``controller`` plus Gaussian noise of std
    ``noise_std``, clipped. Random segments knock the pole out of balance and off its swing; controller segments
    bring it back up, so the trajectory visits hanging, swinging, upright and falling states.

    :param controller: pure function of the physical state to an action in ``[-1, 1]``
    :param action_dim: action dimension
    :param random_fraction: probability that a segment is random, in ``[0, 1]``
    :param segment_steps: mean segment length in agent steps, ``>= 1``
    :param noise_std: std of the Gaussian noise on the controller's actions, ``>= 0``
    """

    def __init__(
        self,
        controller: Callable[[np.ndarray], np.ndarray],
        action_dim: int,
        *,
        random_fraction: float = 0.3,
        segment_steps: float = 10.0,
        noise_std: float = 0.3,
    ) -> None:
        if not 0.0 <= random_fraction <= 1.0:
            raise ValueError(f"random_fraction must be in [0, 1], got {random_fraction}")
        if not segment_steps >= 1.0:
            raise ValueError(f"segment_steps must be >= 1 (a mean length in agent steps), got {segment_steps}")
        if not noise_std >= 0.0:
            raise ValueError(f"noise_std must be >= 0, got {noise_std}")
        self.controller = controller
        self.action_dim = action_dim
        self.random_fraction = random_fraction
        self.segment_steps = segment_steps
        self.noise_std = noise_std
        self._random_segment = False

    def __call__(self, state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if rng.random() < 1.0 / self.segment_steps:  # a new segment starts
            self._random_segment = bool(rng.random() < self.random_fraction)
        if self._random_segment:
            return rng.uniform(-1.0, 1.0, self.action_dim)
        action = np.asarray(self.controller(state), dtype=np.float64)
        return np.clip(action + self.noise_std * rng.standard_normal(self.action_dim), -1.0, 1.0)


@dataclass
class PairedDataset:
    """
    One physical trajectory rendered under several backgrounds (see :func:`collect_paired`). ``N`` entries.

    :param env_id: the task, ``"domain-task"``
    :param action_repeat: environment steps per agent step
    :param seed: seed of the collection
    :param observations: view name -> ``(N, H, W, 3)`` uint8 images; ``"A"`` and ``"B"`` under two different
        training-split videos, ``"C"`` under a held-out-split video, optionally ``"clean"``
    :param agent_masks: ``(N, H, W)`` bool, the agent pixels (identical in every view)
    :param states: ``(N, state_dim)`` float64 ground-truth ``[qpos, qvel, act]`` at each observation
    :param state_names: one name per state column (``qpos:<joint>``, ...)
    :param angle_columns: ``(state_dim,)`` bool, the columns that are hinge angles (wrapping)
    :param actions: ``(N, action_dim)`` float32 ``a_{t-1}`` in ``[-1, 1]``, zero where ``is_first``
    :param rewards: ``(N,)`` float32 ``r_{t-1}``, zero where ``is_first``
    :param is_first: ``(N,)`` bool, the first observation of each episode
    :param videos: view name -> ``(N,)`` names of the background video at each entry
    :param state_observations: ``(N, obs_dim)`` float32, the task's own observation at each entry, as
        :meth:`~sb3_dbd.envs.dmc.DMCTask.flat_observation` flattens it (``None``: not recorded)
    """

    env_id: str
    action_repeat: int
    seed: int
    observations: dict[str, np.ndarray]
    agent_masks: np.ndarray
    states: np.ndarray
    state_names: tuple[str, ...]
    angle_columns: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    is_first: np.ndarray
    videos: dict[str, np.ndarray] = field(default_factory=dict)
    state_observations: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.is_first)

    @property
    def views(self) -> tuple[str, ...]:
        """The rendered views, e.g. ``("A", "B", "C")``."""
        return tuple(self.observations)

    @property
    def is_last(self) -> np.ndarray:
        """``(N,)`` bool, the last entry of each episode."""
        return np.append(self.is_first[1:], True)

    def save(self, path: str | pathlib.Path) -> pathlib.Path:
        """
        Write the dataset as one compressed ``.npz`` (images stay uint8), atomically.

        :param path: file path; ``.npz`` is appended if missing
        :return: the path written
        """
        path = pathlib.Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"format": _FORMAT, "env_id": self.env_id, "action_repeat": self.action_repeat, "seed": self.seed}
        meta.update(state_names=list(self.state_names), views=list(self.views), video_views=list(self.videos))
        arrays = {f"obs_{view}": images for view, images in self.observations.items()}
        arrays.update({f"video_{view}": names.astype(str) for view, names in self.videos.items()})
        arrays.update(
            agent_masks=self.agent_masks,
            states=self.states,
            angle_columns=self.angle_columns,
            actions=self.actions,
            rewards=self.rewards,
            is_first=self.is_first,
        )
        if self.state_observations is not None:
            arrays["state_observations"] = self.state_observations
        temporary = path.with_name(f".{path.name}.tmp.npz")
        np.savez_compressed(temporary, meta=np.array(json.dumps(meta)), **arrays)
        temporary.replace(path)
        return path

    @classmethod
    def load(cls, path: str | pathlib.Path) -> PairedDataset:
        """
        Read a dataset written by :meth:`save`.

        :param path: the ``.npz`` file
        :raises FileNotFoundError: no such file
        :raises ValueError: the file is not a paired dataset, or is corrupt or truncated
        """
        path = pathlib.Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"No paired dataset at {path}: collect one with collect_paired(...).save(path)")
        try:
            with np.load(path, allow_pickle=False) as file:
                meta = json.loads(str(file["meta"]))
                if meta.get("format") != _FORMAT:
                    raise ValueError(f"format {meta.get('format')!r}, expected {_FORMAT}")
                dataset = cls(
                    env_id=meta["env_id"],
                    action_repeat=int(meta["action_repeat"]),
                    seed=int(meta["seed"]),
                    observations={view: file[f"obs_{view}"] for view in meta["views"]},
                    agent_masks=file["agent_masks"],
                    states=file["states"],
                    state_names=tuple(meta["state_names"]),
                    angle_columns=file["angle_columns"],
                    actions=file["actions"],
                    rewards=file["rewards"],
                    is_first=file["is_first"],
                    videos={view: file[f"video_{view}"] for view in meta["video_views"]},
                    state_observations=file["state_observations"] if "state_observations" in file.files else None,
                )
        except (OSError, EOFError, KeyError, ValueError, TypeError, zipfile.BadZipFile) as error:
            raise ValueError(
                f"{path} is not a readable paired dataset ({type(error).__name__}: {error}); the file is corrupt, "
                "truncated or was not written by PairedDataset.save: delete it and collect it again"
            ) from error
        dataset.check()
        return dataset

    def check(self) -> None:
        """
        :raises ValueError: arrays of the wrong dtype, shape or length, or fewer than three views
        """
        n = len(self.is_first)
        expected = {
            "is_first": (self.is_first, np.bool_, (n,)),
            "rewards": (self.rewards, np.float32, (n,)),
            "agent_masks": (self.agent_masks, np.bool_, (n, *self.agent_masks.shape[1:3])),
            "states": (self.states, np.float64, (n, len(self.state_names))),
            "angle_columns": (self.angle_columns, np.bool_, (len(self.state_names),)),
            "actions": (self.actions, np.float32, (n, *self.actions.shape[1:2])),
        }
        if self.state_observations is not None:
            expected["state_observations"] = (self.state_observations, np.float32, (n, *self.state_observations.shape[1:2]))
        for view, images in self.observations.items():
            expected[f"observations[{view!r}]"] = (images, np.uint8, (n, *self.agent_masks.shape[1:3], 3))
        for name, (array, dtype, shape) in expected.items():
            if array.dtype != dtype or array.shape != shape:
                raise ValueError(f"{name} must be {np.dtype(dtype)} of shape {shape}, got {array.dtype} {array.shape}")
        missing = [view for view in (*TRAINING_VIEWS, HELDOUT_VIEW) if view not in self.observations]
        if missing:
            raise ValueError(f"the dataset lacks the views {missing}: it has {self.views}")
        if n == 0 or not self.is_first[0]:
            raise ValueError("the dataset must start with the first observation of an episode (is_first[0] = True)")


def _make_policy(policy: str | Policy, domain: str, action_dim: int, mixture_kwargs: dict) -> Policy:
    if callable(policy):
        return policy
    if policy == "random":
        return lambda _state, rng: rng.uniform(-1.0, 1.0, action_dim)
    if policy == "mixture":
        if domain != "cartpole":
            raise ValueError(
                f"policy='mixture' scripts cartpole only, got domain {domain!r}: pass policy='random' or a callable "
                "policy(state, rng) -> action"
            )
        return BehaviourMixture(cartpole_controller, action_dim, **mixture_kwargs)
    raise ValueError(f"policy must be 'mixture', 'random' or a callable policy(state, rng) -> action, got {policy!r}")


def _hinge_angle_columns(model, n_state: int) -> np.ndarray:
    import mujoco

    columns = np.zeros(n_state, dtype=bool)
    hinges = np.flatnonzero(model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
    columns[model.jnt_qposadr[hinges]] = True
    return columns


def collect_paired(
    env_id: str,
    n_steps: int,
    *,
    seed: int,
    action_repeat: int,
    policy: str | Policy = "mixture",
    size: int = 64,
    camera_id: int = 0,
    include_clean: bool = False,
    include_state: bool = False,
    video_dir: str | pathlib.Path | None = None,
    grayscale_background: bool = True,
    max_episode_steps: int | None = None,
    mixture_kwargs: dict | None = None,
) -> PairedDataset:
    """
    Record one physical trajectory of ``n_steps`` entries and render every entry under three backgrounds.

    Each episode plays a different pair of training videos (A, B) and a held-out video (C), each from a random
    frame and one frame per agent step, as the distracted environments play them. The videos are those of
    :func:`~sb3_dbd.envs.make_video_source` (a Kinetics-style ``video_dir`` or ``$SB3_DBD_VIDEO_DIR``, else the
    built-in videos). ``seed`` fixes the task's initial states, the policy's randomness and the video choice.

    :param env_id: ``"cartpole-swingup"`` or ``"sb3_dbd/cartpole-swingup-video-train-v0"`` (any background suffix)
    :param n_steps: number of entries (observations, episode starts included), ``>= 2``
    :param seed: seed of the collection
    :param action_repeat: environment steps per agent step
    :param policy: ``"mixture"`` (cartpole: :class:`BehaviourMixture` of random actions and
        :func:`cartpole_controller`), ``"random"`` (uniform actions) or a callable ``policy(state, rng) -> action``
    :param size: image height and width
    :param camera_id: model camera
    :param include_clean: also store the clean dm_control render as view ``"clean"``
    :param include_state: also store the task's own observation vector as ``state_observations``
    :param video_dir: Kinetics-style video folder (see :func:`~sb3_dbd.envs.make_video_source`)
    :param grayscale_background: gray backgrounds (the paper) or colour
    :param max_episode_steps: end episodes after this many agent steps (default: the task's 1000 environment steps)
    :param mixture_kwargs: keyword arguments of :class:`BehaviourMixture`
    :return: the dataset
    """
    from sb3_dbd.envs.compositing import VideoBackground, composite
    from sb3_dbd.envs.dmc import DMCTask
    from sb3_dbd.envs.pixel_env import make_video_source
    from sb3_dbd.envs.rendering import AgentMask, SceneRenderer

    domain, task_name = parse_env_id(env_id)
    if not isinstance(n_steps, int | np.integer) or n_steps < 2:
        raise ValueError(f"n_steps must be an integer >= 2 (entries of the dataset), got {n_steps!r}")
    if max_episode_steps is not None and max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be >= 1 or None, got {max_episode_steps}")
    task = DMCTask(domain, task_name, action_repeat=action_repeat, seed=seed)
    behaviour = _make_policy(policy, domain, int(np.prod(task.action_shape)), mixture_kwargs or {})
    sources = {
        split: make_video_source(split, video_dir=video_dir, size=size, grayscale=grayscale_background, progress_bar=False)
        for split in ("train", "test")
    }
    if len(sources["train"]) < 2:
        raise ValueError(f"Views A and B need two different training videos; the training split has {len(sources['train'])}")
    backgrounds = {"A": VideoBackground(sources["train"]), "B": VideoBackground(sources["train"])}
    backgrounds[HELDOUT_VIEW] = VideoBackground(sources["test"])
    renderer = SceneRenderer(task.model, height=size, width=size, camera_id=camera_id, skybox=False)
    clean_renderer = SceneRenderer(task.model, height=size, width=size, camera_id=camera_id) if include_clean else None
    agent_mask = AgentMask(task.model, task.domain)
    rng = np.random.default_rng(seed)

    views = [*backgrounds, *(["clean"] if include_clean else [])]
    observations = {view: np.empty((n_steps, size, size, 3), dtype=np.uint8) for view in views}
    videos = {view: [] for view in backgrounds}
    masks = np.empty((n_steps, size, size), dtype=bool)
    states = np.empty((n_steps, len(task.state_names)), dtype=np.float64)
    actions = np.zeros((n_steps, *task.action_shape), dtype=np.float32)
    rewards = np.zeros(n_steps, dtype=np.float32)
    is_first = np.zeros(n_steps, dtype=bool)
    state_observations = np.empty((n_steps, _observation_size(task)), dtype=np.float32) if include_state else None
    episode_over, episode_steps = True, 0
    try:
        for t in range(n_steps):
            if episode_over:
                task.reset()
                _reset_backgrounds(backgrounds, rng)
                is_first[t], episode_over, episode_steps = True, False, 0
            else:
                action = np.clip(np.asarray(behaviour(states[t - 1], rng), dtype=np.float32), -1.0, 1.0)
                result = task.step(action)
                for background in backgrounds.values():
                    background.advance()
                actions[t], rewards[t] = action.reshape(task.action_shape), result.reward
                episode_steps += 1
                episode_over = result.terminated or result.truncated or episode_steps == max_episode_steps
            states[t] = task.state()
            if state_observations is not None:
                state_observations[t] = task.flat_observation()
            rgb, segmentation = renderer.render_with_segmentation(task.data)
            masks[t] = agent_mask(segmentation)
            for view, background in backgrounds.items():
                observations[view][t] = composite(rgb, masks[t], background.frame(size))
                videos[view].append(background.video_name)
            if clean_renderer is not None:
                observations["clean"][t] = clean_renderer.render(task.data)
    finally:
        renderer.close()
        if clean_renderer is not None:
            clean_renderer.close()
    dataset = PairedDataset(
        env_id=f"{domain}-{task_name}",
        action_repeat=action_repeat,
        seed=seed,
        observations=observations,
        agent_masks=masks,
        states=states,
        state_names=tuple(task.state_names),
        angle_columns=_hinge_angle_columns(task.model, len(task.state_names)),
        actions=actions,
        rewards=rewards,
        is_first=is_first,
        videos={view: np.array(names) for view, names in videos.items()},
        state_observations=state_observations,
    )
    dataset.check()
    return dataset


def _observation_size(task) -> int:
    return sum(int(np.prod(spec.shape)) for spec in task.observation_spec().values())


def _reset_backgrounds(backgrounds: dict, rng: np.random.Generator) -> None:
    """New videos for an episode: A, B from the training split and different from each other; C held out."""
    for background in backgrounds.values():
        background.reset(rng)
    while backgrounds["B"].video_index == backgrounds["A"].video_index:
        backgrounds["B"].reset(rng)
