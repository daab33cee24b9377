"""World-model-only study on a state task: why one world-model objective gives imagination more to work with than another.

Every model of a command is fitted on the same replayed data, a fixed behaviour of the task's state id, by the update
``DBD.train`` takes (:meth:`DBD._world_model_step`, no actor or critic), and scored at checkpoints on held-out episodes:

- ``open_loop_reward_error_5`` / ``_15``: the reward error of the prior's samples rolled forward under the recorded
  actions over steps 1…k, relative to the best constant's (the median reward): 1 or more is chance
  (:func:`sb3_dbd.open_loop.open_loop_error`);
- ``probe_r2_posterior``: held-out R² of a ridge probe from the deterministic filter's ``[s, h]`` to the physical state
  (angles as cosine and sine), fitted on the training episodes;
- ``probe_r2_prior_5`` / ``_15``: held-out R² of a ridge probe from the model state the prior reaches after k sampled
  open-loop steps (from each filtered state, under the recorded actions) to the state the episode reached, fitted on
  the training episodes' rollouts: how much of the state imagination still knows after k steps;
- ``probe_r2_distractors`` (ids with distractor dimensions): the same probe's R² for the distractor dimensions of the
  observation: how much of them the state holds;
- ``prior_kl``: KL(filtered posterior ‖ prior) on the held-out episodes; ``latent_l1_norm`` (posterior means),
  ``posterior_std`` (mean σ), ``latent_signal_to_noise``;
- ``grad_share_<loss>``: the norm of each weighted world-model loss's gradient over the world model's parameters, as a
  share of their sum, on 4 training batches.

The behaviour: on cartpole tasks the scripted swing-up controller of :mod:`sb3_dbd.datasets` in segments with uniform
random actions (:class:`~sb3_dbd.datasets.BehaviourMixture`), elsewhere uniform random actions.

Models: ``dbd``, ``reward-only`` (``bisim_coef=0``), ``dreamer``, with the keyword arguments of the id's block in
``zoo_configs/dbd_cpu.yml`` (Dreamer: ``dreamer_cpu.yml``), and ``--variant NAME=BASE:JSON`` for a base model with
keyword arguments over its block, e.g. ``--variant 'dbd-w0.05=dbd:{"bisim_coef": 0.05}'``.

Usage::

    python scripts/study_state_model.py sb3_dbd/cartpole-swingup-state-v0 --models dbd reward-only dreamer \
        --updates 3000 --checkpoints 1000 3000 --out docs/lab/data/state-model.json
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces

import sb3_dbd  # noqa: F401  (registers the sb3_dbd/... ids)
from sb3_dbd import DBD, Dreamer
from sb3_dbd.buffers import SequenceReplayBuffer
from sb3_dbd.datasets import BehaviourMixture, _hinge_angle_columns, cartpole_controller
from sb3_dbd.envs.distractors import DistractorDims
from sb3_dbd.losses import kl_loss
from sb3_dbd.open_loop import open_loop_error, preserved_random_state
from sb3_dbd.representation import filter_embeddings, trajectory_buffer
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
OPEN_LOOP_STEPS = (5, 15)


@dataclass
class StateEpisodes:
    """
    Episodes of a state task, entry ``t`` holding ``o_t`` and what led to it, ``N`` entries.

    :param observations: ``(N, obs_dim)`` float32
    :param states: ``(N, state_dim)`` the physical state at each observation (``info["state"]``)
    :param actions: ``(N, action_dim)`` ``a_{t-1}``, zero where ``is_first``
    :param rewards: ``(N,)`` ``r_{t-1}``, zero where ``is_first``
    :param is_first: ``(N,)`` bool
    :param angle_columns: ``(state_dim,)`` bool, the hinge angles among the state's columns
    :param distractor_dims: how many distractor dimensions end each observation (0: none)
    """

    observations: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    is_first: np.ndarray
    angle_columns: np.ndarray
    distractor_dims: int = 0


def collect(env_id: str, env_kwargs: dict, n_episodes: int, seed: int) -> StateEpisodes:
    """``n_episodes`` episodes of the behaviour (see the module docstring), seeded ``seed``."""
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
    return StateEpisodes(
        observations=np.asarray(rows["observations"], dtype=np.float32),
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


def episodes_buffer(data: StateEpisodes, sequence_length: int, device: th.device) -> SequenceReplayBuffer:
    """The episodes as one stream of :func:`~sb3_dbd.representation.trajectory_buffer`."""
    space = spaces.Box(-np.inf, np.inf, data.observations.shape[1:], np.float32)
    return trajectory_buffer(
        data.observations[:, None], space, data.actions, data.rewards, data.is_first,
        sequence_length=sequence_length, device=device,
    )  # fmt: skip


@th.no_grad()
def filtered(model: DBD, data: StateEpisodes):
    """The deterministic filter (posterior means) over the episodes: ``(deter, mean, std)``, each ``(N, ·)``."""
    observations = model.policy.preprocess(th.as_tensor(data.observations, device=model.device))
    embeds = model.world_model.embed(observations[None])[0]  # [N, E]
    state = filter_embeddings(model, embeds[:, None], data.actions, data.is_first)  # [N, 1, ·]
    return state.deter[:, 0], state.mean[:, 0], state.std[:, 0]


def rollout_starts(is_first: np.ndarray, steps: int) -> np.ndarray:
    """Entries ``t`` whose episode goes on for ``steps`` more entries (no start in ``(t, t + steps]``)."""
    starts = np.cumsum(is_first)
    n = len(is_first)
    t = np.arange(n - steps)
    return t[starts[t + steps] == starts[t]]


def reached_states(model: DBD, data: StateEpisodes, deter: th.Tensor, mean: th.Tensor, steps: int):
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
def metrics(model: DBD, train: StateEpisodes, test: StateEpisodes, test_buffer: SequenceReplayBuffer) -> dict:
    """The study's metrics of ``model`` (see the module docstring)."""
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
            train_features, train.observations[:, noise], features, test.observations[:, noise]
        )
    with preserved_random_state(model.device):
        th.manual_seed(0)
        for k in OPEN_LOOP_STEPS:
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


def make_model(name: str, env_id: str, variants: dict[str, tuple[str, dict]], seed: int) -> DBD:
    base, overrides = variants.get(name, (name, {}))
    if base not in BASES:
        raise ValueError(f"unknown model {name!r}: use one of {sorted(BASES)} or define it with --variant")
    algo_class, config, own = BASES[base]
    kwargs, experiment = zoo_block(config, env_id)
    env = gym.make(env_id, **experiment.get("env_kwargs", {}))
    return algo_class("MlpPolicy", env, seed=seed, **{**kwargs, **own, **overrides})


def study(args: argparse.Namespace) -> dict:
    variants = dict(parse_variant(text) for text in args.variant)
    env_kwargs = zoo_block(DBD_CPU_CONFIG, args.env_id)[1].get("env_kwargs", {})
    train = collect(args.env_id, env_kwargs, args.train_episodes, seed=args.seed)
    test = collect(args.env_id, env_kwargs, args.test_episodes, seed=args.seed + 1)
    results: dict[str, dict] = {}
    for name in args.models:
        th.manual_seed(args.seed)
        model = make_model(name, args.env_id, variants, args.seed)
        train_buffer = episodes_buffer(train, model.sequence_length, model.device)
        test_buffer = episodes_buffer(test, 5 + max(OPEN_LOOP_STEPS), model.device)
        rows, start, done = [], time.perf_counter(), 0
        for checkpoint in sorted(args.checkpoints):
            model.policy.set_training_mode(True)
            for _ in range(checkpoint - done):
                model._world_model_step(train_buffer.sample(model.batch_size))
            done = checkpoint
            row = {"updates": checkpoint, "seconds": time.perf_counter() - start}
            row.update(metrics(model, train, test, test_buffer))
            row.update(gradient_shares(model, train_buffer))
            rows.append(row)
            print(name, json.dumps({key: round(value, 4) for key, value in row.items()}), flush=True)
        results[name] = {"base": variants.get(name, (name, {}))[0], "overrides": variants.get(name, ("", {}))[1], "rows": rows}
    return results


def parse_variant(text: str) -> tuple[str, tuple[str, dict]]:
    try:
        name, rest = text.split("=", 1)
        base, overrides = rest.split(":", 1)
        return name, (base, json.loads(overrides))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"--variant takes NAME=BASE:JSON, got {text!r} ({error})") from error


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("env_id", help="a state id with a block in zoo_configs/dbd_cpu.yml")
    parser.add_argument("--models", nargs="+", default=["dbd", "reward-only", "dreamer"])
    parser.add_argument("--variant", action="append", default=[], help="NAME=BASE:JSON (repeatable)")
    parser.add_argument("--updates", type=int, default=3000, help="the last checkpoint (default 3000)")
    parser.add_argument("--checkpoints", type=int, nargs="*", default=[], help="updates at which to score")
    parser.add_argument("--train-episodes", type=int, default=60)
    parser.add_argument("--test-episodes", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=pathlib.Path, help="write the results as JSON here")
    args = parser.parse_args(argv)
    args.checkpoints = sorted({*args.checkpoints, args.updates})
    if args.checkpoints[0] < 1:
        parser.error("--checkpoints and --updates must be >= 1")
    for text in args.variant:
        try:
            parse_variant(text)
        except argparse.ArgumentTypeError as error:
            parser.error(str(error))
    started, commit = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), git_commit()
    results = study(args)
    summary = {
        "env_id": args.env_id,
        "train_episodes": args.train_episodes,
        "test_episodes": args.test_episodes,
        "seed": args.seed,
        "models": results,
        "command": " ".join(["python", "scripts/study_state_model.py", *(argv if argv is not None else sys.argv[1:])]),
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
