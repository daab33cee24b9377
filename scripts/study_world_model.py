"""World-model-only study: which world-model objective and size gives imagination something to work with, from states,
clean pixels and pixels behind video.

Every model of a command is fitted on the same replayed data, a fixed behaviour of the task, by the update
``DBD.train`` takes (:meth:`DBD._world_model_step`, no actor or critic), and scored at checkpoints on held-out episodes:

- ``open_loop_reward_error_1`` / ``_5`` / ``_15``: the reward error of the prior's samples rolled forward under the
  recorded actions over steps 1…k, relative to the best constant's (the median reward): 1 or more is chance
  (:func:`sb3_dbd.open_loop.open_loop_error`);
- ``posterior_reward_error``: the same error of the reward head on the filtered posterior (``k = 0``);
- ``probe_r2_posterior``: held-out R² of a ridge probe from the deterministic filter's ``[s, h]`` to the physical state
  (angles as cosine and sine), fitted on the training episodes;
- ``probe_r2_prior_5`` / ``_15``: held-out R² of a ridge probe from the model state the prior reaches after k sampled
  open-loop steps (from each filtered state, under the recorded actions) to the state the episode reached, fitted on
  the training episodes' rollouts: how much of the state imagination still knows after k steps;
- ``probe_r2_distractors`` (state ids with distractor dimensions): the same probe's R² for the distractor dimensions of
  the observation: how much of them the state holds;
- ``prior_kl``: KL(filtered posterior ‖ prior) on the held-out episodes; ``latent_l1_norm`` (posterior means),
  ``posterior_std`` (mean σ), ``latent_signal_to_noise``;
- ``grad_share_<loss>``: the norm of each weighted world-model loss's gradient over the world model's parameters, as a
  share of their sum, on 4 training batches;
- ``seconds_per_update``: wall-clock seconds of one update, on the study's torch threads (``--threads``, default 1);
- ``prior_grad_norm`` and ``kl_below_floor``: the prior network's gradient norm and the fraction of updates whose KL
  sat at ``kl_free_nats``, averaged over the updates since the last checkpoint (whether the prior trained).

Two kinds of data:

- **A state id** (``sb3_dbd/cartpole-swingup-state-v0``, with or without distractor dimensions): episodes of the id's
  env; every model observes the state vector (render ``state``).
- **A pixel task** (``cartpole-swingup`` or any of its pixel ids): one physical trajectory
  (:func:`sb3_dbd.datasets.collect_paired`, cached under ``--cache``) rendered three ways from the same physics: the
  task's state vector (render ``state``), the clean scene (``clean``) and two training-split videos (``video``, two
  streams of the same trajectory, as ``-video-train-v0`` renders it). Models of ``--renders`` fit each render; the
  held-out episodes are scored clean, on the state vector, and, for ``video``, under a **held-out** video
  (``-video-test-v0``'s split) with two controls: the clean render (``control_clean``) and a training-split video
  (``control_video-train-split``). Before any fit, the recorded
  actions are replayed on a fresh task: the physics and rewards of every render must be those of the replay.

The behaviour: on cartpole tasks the scripted swing-up controller of :mod:`sb3_dbd.datasets` in segments with uniform
random actions (:class:`~sb3_dbd.datasets.BehaviourMixture`), elsewhere uniform random actions.

Models: ``dbd``, ``reward-only`` (``bisim_coef=0``), ``dreamer``, with the keyword arguments of the id's block in
``zoo_configs/dbd_cpu.yml`` (Dreamer: ``dreamer_cpu.yml``; the pixel renders take the ``-video-train-v0`` block, the
state render the ``-state-v0`` block), and ``--variant NAME=BASE:JSON`` for a base model with keyword arguments over
its block, e.g. ``--variant 'dbd-w0.05=dbd:{"bisim_coef": 0.05}'`` (``policy_kwargs`` merge into the block's).

Usage::

    python scripts/study_world_model.py sb3_dbd/cartpole-swingup-state-v0 --models dbd reward-only dreamer \
        --updates 3000 --checkpoints 1000 3000 --out docs/lab/data/state-model.json
    python scripts/study_world_model.py cartpole-swingup --renders video clean --models dbd reward-only \
        --updates 3000 --out docs/lab/data/pixel-model.json --cache runs/study-data
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from dataclasses import dataclass, replace

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces

import sb3_dbd  # noqa: F401  (registers the sb3_dbd/... ids)
from sb3_dbd import DBD, Dreamer
from sb3_dbd.buffers import SequenceReplayBuffer
from sb3_dbd.datasets import (
    HELDOUT_VIEW,
    TRAINING_VIEWS,
    BehaviourMixture,
    PairedDataset,
    _hinge_angle_columns,
    cartpole_controller,
    collect_paired,
    parse_env_id,
)
from sb3_dbd.envs.distractors import DistractorDims
from sb3_dbd.envs.dmc import DMCTask
from sb3_dbd.losses import kl_loss
from sb3_dbd.open_loop import open_loop_error, preserved_random_state
from sb3_dbd.representation import _embed, filter_embeddings, model_images, trajectory_buffer
from sb3_dbd.representation_metrics import probe_r2_transfer, state_targets

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from benchmark_learning import DBD_CPU_CONFIG, DREAMER_CPU_CONFIG, zoo_block
from benchmark_timing import cpu_description, git_commit, load_average

#: The base models and their configs.
BASES = {
    "dbd": (DBD, DBD_CPU_CONFIG, {}),
    "reward-only": (DBD, DBD_CPU_CONFIG, {"bisim_coef": 0.0}),
    "dreamer": (Dreamer, DREAMER_CPU_CONFIG, {}),
}
OPEN_LOOP_STEPS = (1, 5, 15)
PROBE_STEPS = (5, 15)
RENDERS = ("state", "clean", "video")


@dataclass
class Episodes:
    """
    Episodes of one render, entry ``t`` holding ``o_t`` and what led to it, ``N`` entries, ``V`` streams (renders of
    the same trajectory, e.g. under two training videos).

    :param observations: ``(N, V, *obs_shape)``: float32 state vectors or uint8 images ``(H, W, 3)``
    :param states: ``(N, state_dim)`` the physical state at each observation
    :param actions: ``(N, action_dim)`` ``a_{t-1}``, zero where ``is_first``
    :param rewards: ``(N,)`` ``r_{t-1}``, zero where ``is_first``
    :param is_first: ``(N,)`` bool
    :param angle_columns: ``(state_dim,)`` bool, the hinge angles among the state's columns
    :param distractor_dims: how many distractor dimensions end each state observation (0: none)
    """

    observations: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    is_first: np.ndarray
    angle_columns: np.ndarray
    distractor_dims: int = 0

    @property
    def first_stream(self) -> np.ndarray:
        """``(N, *obs_shape)``: the observations of the first stream."""
        return self.observations[:, 0]


def collect(env_id: str, env_kwargs: dict, n_episodes: int, seed: int) -> Episodes:
    """``n_episodes`` episodes of a state id under the behaviour (see the module docstring), seeded ``seed``."""
    env = gym.make(env_id, **env_kwargs)
    rng = np.random.default_rng(seed)
    action_dim = env.action_space.shape[0]
    if "cartpole" in env_id:
        behaviour = BehaviourMixture(cartpole_controller, action_dim)
    else:
        behaviour = lambda _state, generator: generator.uniform(-1.0, 1.0, action_dim)  # noqa: E731
    rows: dict[str, list] = {"observations": [], "states": [], "actions": [], "rewards": [], "is_first": []}
    for episode in range(n_episodes):
        observation, info = env.reset(seed=seed * 10_000 + episode)
        action, reward, first, done = np.zeros(action_dim), 0.0, True, False
        while True:
            for key, value in zip(rows, (observation, info["state"], action, reward, first), strict=True):
                rows[key].append(value)
            if done:
                break
            action = np.asarray(behaviour(np.asarray(info["state"]), rng), dtype=np.float32)
            observation, reward, terminated, truncated, info = env.step(action)
            first, done = False, terminated or truncated
    physics = env.unwrapped.physics
    angle_columns = _hinge_angle_columns(physics.model, len(rows["states"][0]))
    distractors = next((wrapper for wrapper in wrappers(env) if isinstance(wrapper, DistractorDims)), None)
    env.close()
    return Episodes(
        observations=np.asarray(rows["observations"], dtype=np.float32)[:, None],
        states=np.asarray(rows["states"], dtype=np.float64),
        actions=np.asarray(rows["actions"], dtype=np.float32),
        rewards=np.asarray(rows["rewards"], dtype=np.float32),
        is_first=np.asarray(rows["is_first"], dtype=bool),
        angle_columns=angle_columns,
        distractor_dims=0 if distractors is None else distractors.dims,
    )


def wrappers(env: gym.Env):
    """``env`` and every env it wraps, outermost first."""
    while True:
        yield env
        if not isinstance(env, gym.Wrapper):
            return
        env = env.env


def is_state_id(env_id: str) -> bool:
    """Whether ``env_id`` names a state-vector id (``...-state[-<distractor>]-v0``) rather than a pixel task."""
    return "-state" in env_id


def paired_renders(task: str, n_episodes: int, seed: int, action_repeat: int, cache: pathlib.Path | None) -> PairedDataset:
    """
    ``n_episodes`` episodes of ``task`` under the behaviour, rendered clean, under two training videos and one held-out
    video, with the state vector (:func:`~sb3_dbd.datasets.collect_paired`); read from ``cache`` when collected
    before with the same arguments.
    """
    domain, task_name = parse_env_id(task)
    episode_entries = -(-1000 // action_repeat) + 1  # the suite's 1,000 environment steps, and the first entry
    n_steps = n_episodes * episode_entries
    path = None if cache is None else cache / f"{domain}-{task_name}-ar{action_repeat}-seed{seed}-{n_steps}.npz"
    if path is not None and path.is_file():
        return PairedDataset.load(path)
    dataset = collect_paired(
        f"{domain}-{task_name}", n_steps, seed=seed, action_repeat=action_repeat, include_clean=True, include_state=True
    )
    if path is not None:
        dataset.save(path)
    return dataset


def check_same_physics(dataset: PairedDataset) -> dict[str, float]:
    """
    Replay the dataset's recorded actions on a fresh task seeded as the collection was, and compare: every render of
    an entry shares its physics and reward, so each must equal the replay's.

    :return: the largest absolute differences of the rewards, physical states and state vectors (all 0.0)
    :raises ValueError: if any differs
    """
    domain, task_name = parse_env_id(dataset.env_id)
    task = DMCTask(domain, task_name, action_repeat=dataset.action_repeat, seed=dataset.seed)
    rewards, states, vectors = (np.zeros_like(a) for a in (dataset.rewards, dataset.states, dataset.state_observations))
    for t in range(len(dataset)):
        if dataset.is_first[t]:
            task.reset()
        else:
            rewards[t] = task.step(dataset.actions[t]).reward
        states[t], vectors[t] = task.state(), task.flat_observation()
    differences = {
        "reward": float(np.abs(rewards - dataset.rewards).max()),
        "state": float(np.abs(states - dataset.states).max()),
        "state_vector": float(np.abs(vectors - dataset.state_observations).max()),
    }
    if any(differences.values()):
        raise ValueError(f"the renders' physics or rewards differ from a replay of their actions: {differences}")
    return differences


def render_episodes(dataset: PairedDataset, render: str) -> Episodes:
    """
    The dataset as one render: ``"state"`` (the state vector), ``"clean"``, ``"video"`` (the two training videos, two
    streams), ``"video-heldout"`` (the held-out video) or ``"video-train-split"`` (the first training video).
    """
    streams = {
        "state": None,
        "clean": ("clean",),
        "video": TRAINING_VIEWS,
        "video-heldout": (HELDOUT_VIEW,),
        "video-train-split": TRAINING_VIEWS[:1],
    }[render]
    if streams is None:
        observations = dataset.state_observations[:, None]
    else:
        observations = np.stack([dataset.observations[view] for view in streams], axis=1)
    return Episodes(
        observations=observations,
        states=dataset.states,
        actions=dataset.actions,
        rewards=dataset.rewards,
        is_first=dataset.is_first,
        angle_columns=dataset.angle_columns,
    )


#: What a model fitted on each render is scored on: the primary held-out render first, then the controls (for the
#: video render: the held-out episodes clean, and under videos of the training split, which tells a model that does not
#: see the state from one that does not carry it to videos it never saw).
SCORED_ON = {"state": ("state",), "clean": ("clean",), "video": ("video-heldout", "clean", "video-train-split")}


def in_model_layout(model: DBD, data: Episodes) -> Episodes:
    """``data`` with its images laid out as ``model`` takes them (channels first under SB3's ``VecTransposeImage``)."""
    if data.observations.ndim != 5:
        return data
    streams = [model_images(model, data.observations[:, v]) for v in range(data.observations.shape[1])]
    return replace(data, observations=np.stack(streams, axis=1))


def episodes_buffer(model: DBD, data: Episodes, sequence_length: int) -> SequenceReplayBuffer:
    """The episodes (in the model's layout) as a :func:`~sb3_dbd.representation.trajectory_buffer`, one env per stream."""
    observations = data.observations
    if observations.dtype == np.uint8:
        space = spaces.Box(0, 255, observations.shape[2:], np.uint8)
    else:
        space = spaces.Box(-np.inf, np.inf, observations.shape[2:], np.float32)
    return trajectory_buffer(
        observations, space, data.actions, data.rewards, data.is_first, sequence_length=sequence_length, device=model.device
    )


@th.no_grad()
def filtered(model: DBD, data: Episodes):
    """The deterministic filter (posterior means) over the first stream: ``(deter, mean, std)``, each ``(N, ·)``."""
    embeds = _embed(model, data.first_stream)  # [N, E]
    state = filter_embeddings(model, embeds[:, None], data.actions, data.is_first)  # [N, 1, ·]
    return state.deter[:, 0], state.mean[:, 0], state.std[:, 0]


def rollout_starts(is_first: np.ndarray, steps: int) -> np.ndarray:
    """Entries ``t`` whose episode goes on for ``steps`` more entries (no start in ``(t, t + steps]``)."""
    starts = np.cumsum(is_first)
    n = len(is_first)
    t = np.arange(n - steps)
    return t[starts[t + steps] == starts[t]]


def reached_states(model: DBD, data: Episodes, deter: th.Tensor, mean: th.Tensor, steps: int):
    """
    The model states the prior reaches after ``steps`` sampled open-loop steps from each filtered state under the
    recorded actions, ``(M, feature_dim)``, and the probe targets of the states the episodes reached, ``(M, ·)``.
    """
    starts = rollout_starts(data.is_first, steps)
    actions = th.as_tensor(data.actions, device=model.device)
    plan = th.stack([actions[starts + j] for j in range(1, steps + 1)])  # a_t … a_{t+k-1}, stored with o_{t+1} …
    reached = model.world_model.rssm.rollout(deter[starts], mean[starts], plan)[-1]
    targets = state_targets(data.states, data.angle_columns)[starts + steps]
    return reached.cpu().numpy().astype(np.float64), targets


@th.no_grad()
def posterior_reward_error(model: DBD, data: Episodes, deter: th.Tensor, mean: th.Tensor) -> float:
    """The reward head's error on the filtered states (``r_{t-1}`` from the state at ``t``) ÷ the median's, as
    :func:`~sb3_dbd.open_loop.open_loop_error` scores its steps."""
    keep = ~data.is_first
    predicted = model.world_model.reward(th.cat([mean, deter], -1)).cpu().numpy()[keep]
    rewards = data.rewards[keep]
    spread = np.abs(rewards - np.median(rewards)).mean()
    return float(np.abs(predicted - rewards).mean() / spread) if spread > 0 else float("nan")


@th.no_grad()
def metrics(model: DBD, train: Episodes, test: Episodes, test_buffer: SequenceReplayBuffer) -> dict:
    """The study's metrics of ``model`` (see the module docstring); ``train`` fits the probes, ``test`` scores."""
    model.policy.set_training_mode(False)
    rssm = model.world_model.rssm
    train_deter, train_mean, _ = filtered(model, train)
    deter, mean, std = filtered(model, test)
    train_features = th.cat([train_mean, train_deter], -1).cpu().numpy().astype(np.float64)
    features = th.cat([mean, deter], -1).cpu().numpy().astype(np.float64)
    train_targets = state_targets(train.states, train.angle_columns)
    targets = state_targets(test.states, test.angle_columns)
    result = {"probe_r2_posterior": probe_r2_transfer(train_features, train_targets, features, targets)}
    if test.distractor_dims:  # how much of the distractor dimensions the filter's state holds (0: none)
        noise = slice(-test.distractor_dims, None)
        result["probe_r2_distractors"] = probe_r2_transfer(
            train_features, train.first_stream[:, noise], features, test.first_stream[:, noise]
        )
    result["posterior_reward_error"] = posterior_reward_error(model, test, deter, mean)
    with preserved_random_state(model.device):
        th.manual_seed(0)
        for k in PROBE_STEPS:
            fitted, fitted_targets = reached_states(model, train, train_deter, train_mean, k)
            reached, reached_targets = reached_states(model, test, deter, mean, k)
            result[f"probe_r2_prior_{k}"] = probe_r2_transfer(fitted, fitted_targets, reached, reached_targets)
        errors = open_loop_error(model, 512, 5, max(OPEN_LOOP_STEPS), buffer=test_buffer)
    result.update({f"open_loop_reward_error_{k}": errors.relative_reward_error(k) for k in OPEN_LOOP_STEPS})
    prior_mean, prior_std = rssm.prior(deter)
    result["prior_kl"] = float(kl_loss(mean, std, prior_mean, prior_std, free_nats=0.0)[1])
    result["latent_l1_norm"] = float(mean.abs().sum(-1).mean())
    result["posterior_std"] = float(std.mean())
    result["latent_signal_to_noise"] = errors.latent_signal_to_noise
    return result


def gradient_shares(model: DBD, buffer: SequenceReplayBuffer, n_batches: int = 4) -> dict[str, float]:
    """Each weighted world-model loss's gradient norm over the world model's parameters, as a share of their sum."""
    parameters = [p for p in model.world_model.parameters() if p.requires_grad]
    norms: dict[str, float] = {}
    with preserved_random_state(model.device):
        for _ in range(n_batches):
            losses, _ = model._world_model_losses(buffer.sample(model.batch_size))
            for name, loss in model._weighted_world_model_terms(losses).items():
                grads = th.autograd.grad(loss, parameters, retain_graph=True, allow_unused=True)
                norm = th.sqrt(sum(g.pow(2).sum() for g in grads if g is not None) + 0.0)
                norms[name] = norms.get(name, 0.0) + float(norm) / n_batches
    total = max(sum(norms.values()), 1e-12)
    return {f"grad_share_{name.removesuffix('_clamped')}": norm / total for name, norm in norms.items()}


def block_id(env_id: str, render: str) -> str:
    """The zoo block a model of ``render`` takes: the state id's own, else the task's ``-video-train-v0`` block."""
    if is_state_id(env_id):
        return env_id
    domain, task_name = parse_env_id(env_id)
    return f"sb3_dbd/{domain}-{task_name}-state-v0" if render == "state" else f"sb3_dbd/{domain}-{task_name}-video-train-v0"


def make_model(name: str, env_id: str, render: str, variants: dict, seed: int, action_repeat: int | None) -> DBD:
    base, overrides = variants.get(name, (name, {}))
    if base not in BASES:
        raise ValueError(f"unknown model {name!r}: use one of {sorted(BASES)} or define it with --variant")
    algo_class, config, own = BASES[base]
    block = block_id(env_id, render)
    kwargs, experiment = zoo_block(config, block)
    env_kwargs = dict(experiment.get("env_kwargs", {}))
    if action_repeat is not None:
        env_kwargs["action_repeat"] = action_repeat
    if is_state_id(env_id):
        env = gym.make(env_id, **env_kwargs)
    else:
        domain, task_name = parse_env_id(env_id)
        env = gym.make(block if render == "state" else f"sb3_dbd/{domain}-{task_name}-v0", **env_kwargs)
    policy_kwargs = {**kwargs.get("policy_kwargs", {}), **overrides.get("policy_kwargs", {})}
    kwargs = {**kwargs, **own, **overrides, "policy_kwargs": policy_kwargs}
    policy = "MlpPolicy" if is_state_id(env_id) or render == "state" else "CnnPolicy"
    return algo_class(policy, env, seed=seed, **kwargs)


def fit_and_score(model: DBD, train: Episodes, scored: dict[str, Episodes], checkpoints: list[int], label: str) -> list[dict]:
    """Fit ``model`` on ``train`` to each checkpoint; score it there on each held-out render of ``scored``."""
    train = in_model_layout(model, train)
    scored = {render: in_model_layout(model, data) for render, data in scored.items()}
    train_buffer = episodes_buffer(model, train, model.sequence_length)
    test_buffers = {render: episodes_buffer(model, data, 5 + max(OPEN_LOOP_STEPS)) for render, data in scored.items()}
    rows, fitting, done = [], 0.0, 0
    for checkpoint in checkpoints:
        model.policy.set_training_mode(True)
        start, trained = time.perf_counter(), []
        for _ in range(checkpoint - done):
            step, _ = model._world_model_step(train_buffer.sample(model.batch_size))
            trained.append(th.stack([step["prior_grad_norm"], step["kl_below_floor"]]))
        fitting += time.perf_counter() - start
        done = checkpoint
        row: dict = {"updates": checkpoint, "seconds": fitting, "seconds_per_update": fitting / checkpoint}
        # Whether the prior trained since the last checkpoint: its gradient norm, and how often the KL sat at its floor.
        row["prior_grad_norm"], row["kl_below_floor"] = (float(value) for value in th.stack(trained).mean(0))
        primary, *controls = scored
        row.update(metrics(model, train, scored[primary], test_buffers[primary]))
        for render in controls:
            row[f"control_{render}"] = metrics(model, train, scored[render], test_buffers[render])
        row.update(gradient_shares(model, train_buffer))
        rows.append(row)
        flat = {key: round(value, 4) for key, value in row.items() if isinstance(value, float | int)}
        print(label, json.dumps(flat), flush=True)
    return rows


def study(args: argparse.Namespace) -> tuple[dict, dict]:
    """Fit and score every model on every render and seed; :return: ``(results, data facts)``."""
    variants = dict(parse_variant(text) for text in args.variant)
    if is_state_id(args.env_id):
        env_kwargs = zoo_block(DBD_CPU_CONFIG, args.env_id)[1].get("env_kwargs", {})
        if args.action_repeat is not None:
            env_kwargs = {**env_kwargs, "action_repeat": args.action_repeat}
        train = collect(args.env_id, env_kwargs, args.train_episodes, seed=args.data_seed)
        test = collect(args.env_id, env_kwargs, args.test_episodes, seed=args.data_seed + 1)
        data = {"state": (train, {"state": test})}
        facts = {"entries": {"train": len(train.is_first), "test": len(test.is_first)}}
    else:
        repeat = args.action_repeat or 8
        train_set = paired_renders(args.env_id, args.train_episodes, args.data_seed, repeat, args.cache)
        test_set = paired_renders(args.env_id, args.test_episodes, args.data_seed + 1, repeat, args.cache)
        facts = {
            "entries": {"train": len(train_set), "test": len(test_set)},
            "action_repeat": repeat,
            "replay_max_difference": {"train": check_same_physics(train_set), "test": check_same_physics(test_set)},
            "videos": {
                "train": sorted({*train_set.videos["A"], *train_set.videos["B"]}),
                "heldout": sorted({*test_set.videos["C"]}),
            },
        }
        data = {
            render: (
                render_episodes(train_set, render),
                {scored: render_episodes(test_set, scored) for scored in SCORED_ON[render]},
            )
            for render in args.renders
        }
    results: dict[str, dict] = {}
    for name in args.models:
        for render, (train, scored) in data.items():
            key = name if is_state_id(args.env_id) or len(data) == 1 else f"{name}@{render}"
            per_seed = {}
            for seed in args.seeds:
                th.manual_seed(seed)
                model = make_model(name, args.env_id, render, variants, seed, args.action_repeat)
                per_seed[str(seed)] = fit_and_score(model, train, scored, args.checkpoints, f"{key} seed {seed}")
            base, overrides = variants.get(name, (name, {}))
            results[key] = {
                "base": base,
                "overrides": overrides,
                "render": render,
                "scored_on": list(scored),
                "seeds": per_seed,
            }
            results[key]["rows"] = per_seed[str(args.seeds[0])]
    return results, facts


def parse_variant(text: str) -> tuple[str, tuple[str, dict]]:
    try:
        name, rest = text.split("=", 1)
        base, overrides = rest.split(":", 1)
        return name, (base, json.loads(overrides))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"--variant takes NAME=BASE:JSON, got {text!r} ({error})") from error


#: The figures of the summary, per model and seed, with the rule's bounds (docs/results/pixel-world-model).
SUMMARY_METRICS = ("open_loop_reward_error_15", "probe_r2_posterior", "open_loop_reward_error_5", "probe_r2_prior_15")
RULE = {"open_loop_reward_error_15": 0.45, "probe_r2_posterior": 0.8}


def summarise(runs: list[dict], chosen: str | None) -> dict:
    """
    One summary of several study outputs of the same data (``runs``, e.g. one per model and seed): per model, its
    render, settings, the last checkpoint's figures per seed (merged over the runs) and the mean seconds per update;
    ``chosen`` names the pixel default.

    :raises ValueError: if the runs disagree on their updates or data, or ``chosen`` is none of their models
    """
    facts = {json.dumps(run["data"]["entries"]) + str(run["data_seed"]) for run in runs}
    updates = {row["updates"] for run in runs for model in run["models"].values() for row in model["rows"][-1:]}
    if len(facts) != 1 or len(updates) != 1:
        raise ValueError(f"the runs must share their data and last checkpoint; got data {facts}, updates {updates}")
    lasts: dict[str, dict[int, dict]] = {}  # per model, the last row of each seed, from every run that fitted it
    described: dict[str, dict] = {}
    for run in runs:
        for name, model in run["models"].items():
            settings = {"base": model["base"], **model["overrides"]}
            if name in described and described[name]["settings"] != settings:
                raise ValueError(
                    f"{name!r} has other settings in another run: {settings} against {described[name]['settings']}"
                )
            described[name] = {
                "render": "video-heldout" if model["render"] == "video" else model["render"],
                "settings": settings,
            }
            lasts.setdefault(name, {}).update({int(seed): rows[-1] for seed, rows in model["seeds"].items()})
    models: dict[str, dict] = {}
    for name, by_seed in lasts.items():
        seeds = sorted(by_seed)
        models[name] = {
            **described[name],
            **{metric: [by_seed[seed][metric] for seed in seeds] for metric in SUMMARY_METRICS},
            "seconds_per_update": float(np.mean([row["seconds_per_update"] for row in by_seed.values()])),
            "seeds": seeds,
        }
    if chosen is not None and chosen not in models:
        raise ValueError(f"--chosen {chosen!r} is none of the models: {sorted(models)}")
    seeds = sorted({seed for model in models.values() for seed in model["seeds"]})
    return {"updates": updates.pop(), "seeds": seeds, "models": models, "chosen": chosen, "rule": RULE}


def summary_table(summary: dict) -> str:
    """The summary as a Markdown table: per model, each figure's seeds and the rule's verdict."""
    lines = [
        "| model | render | OL15 per seed | P per seed | OL5 per seed | prior probe 15 per seed | s / update | meets the rule"
        " |",
        "| --- | --- | --- | --- | --- | --- | ---: | --- |",
    ]
    for name, model in summary["models"].items():
        cells = [" / ".join(f"{value:.2f}" for value in model[metric]) for metric in SUMMARY_METRICS]
        meets = sum(
            error <= RULE["open_loop_reward_error_15"] and probe >= RULE["probe_r2_posterior"]
            for error, probe in zip(model["open_loop_reward_error_15"], model["probe_r2_posterior"], strict=True)
        )
        lines.append(
            f"| {name}{' (chosen)' if name == summary['chosen'] else ''} | {model['render']} | {' | '.join(cells)} | "
            f"{model['seconds_per_update']:.3f} | {meets} of {len(model['seeds'])} seeds |"
        )
    return "\n".join(lines) + "\n"


def summary_main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="study_world_model.py summary", description=summarise.__doc__.split("\n\n")[0])
    parser.add_argument("out", type=pathlib.Path, help="summary.json to write (its table is printed)")
    parser.add_argument("runs", type=pathlib.Path, nargs="+", help="study outputs (--out) of the same data")
    parser.add_argument("--chosen", help="the model chosen as the pixel default")
    args = parser.parse_args(argv)
    runs = [json.loads(path.read_text()) for path in args.runs]
    summary = summarise(runs, args.chosen)
    summary.update(
        command=" ".join(["python", "scripts/study_world_model.py", "summary", *argv]),
        run_commands=[run["command"] for run in runs],
        commit=sorted({run["commit"] for run in runs}),
        machine=sorted({run["machine"] for run in runs}),
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=1) + "\n")
    print(summary_table(summary), end="")


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["summary"]:
        summary_main(argv[1:])
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("env_id", help="a state id with a block in zoo_configs/dbd_cpu.yml, or a pixel task")
    parser.add_argument("--models", nargs="+", default=["dbd", "reward-only", "dreamer"])
    parser.add_argument("--variant", action="append", default=[], help="NAME=BASE:JSON (repeatable)")
    parser.add_argument("--renders", nargs="+", choices=RENDERS, default=["video"], help="pixel tasks: the renders fitted")
    parser.add_argument("--updates", type=int, default=3000, help="the last checkpoint (default 3000)")
    parser.add_argument("--checkpoints", type=int, nargs="*", default=[], help="updates at which to score")
    parser.add_argument("--train-episodes", type=int, default=60)
    parser.add_argument("--test-episodes", type=int, default=8)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="model seeds (default 0)")
    parser.add_argument("--data-seed", type=int, default=0, help="seed of the training data (the held-out: +1)")
    parser.add_argument("--action-repeat", type=int, help="default: the state block's, 8 for pixel tasks")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--cache", type=pathlib.Path, help="pixel tasks: keep the rendered datasets here")
    parser.add_argument("--out", type=pathlib.Path, help="write the results as JSON here")
    args = parser.parse_args(argv)
    args.checkpoints = sorted({*args.checkpoints, args.updates})
    if args.checkpoints[0] < 1:
        parser.error("--checkpoints and --updates must be >= 1")
    if args.threads < 1:
        parser.error("--threads must be >= 1")
    for text in args.variant:
        try:
            parse_variant(text)
        except argparse.ArgumentTypeError as error:
            parser.error(str(error))
    if not is_state_id(args.env_id):
        try:
            parse_env_id(args.env_id)
        except ValueError as error:
            parser.error(str(error))
    th.set_num_threads(args.threads)
    started, commit = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), git_commit()
    results, facts = study(args)
    summary = {
        "env_id": args.env_id,
        "train_episodes": args.train_episodes,
        "test_episodes": args.test_episodes,
        "data_seed": args.data_seed,
        "seeds": args.seeds,
        "data": facts,
        "models": results,
        "command": " ".join(["python", "scripts/study_world_model.py", *argv]),
        "commit": commit,
        "machine": f"{cpu_description()}, {th.get_num_threads()} torch threads, {load_average()}",
        "started": started,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(summary, indent=1) + "\n")


if __name__ == "__main__":
    main()
