"""Can the world model's CNN read the pole's lean from one 64×64 frame when it is asked to?

``scripts/probe_cartpole.py`` finds that the decoder-free pixel models do not hold which way the pole leans near
upright. This separates perception from the training objective: the same encoder (:class:`sb3_dbd.torch_layers.
ConvEncoder`, ``--cnn-depth``) with a linear head is trained directly to regress ``sin θ`` from single frames of
distracted cartpole-balance near upright (``cos θ > 0.7``), with Adam at the world model's learning rate. It prints
the held-out R² (frames of held-out episodes) after each number of updates in ``--updates``. The baseline, measured
in the same run, is a ridge-regularised linear probe of the *untrained* encoder's features on the same frames.

Usage::

    python scripts/benchmark_lean_perception.py --steps 6000 --updates 250 500 1000 2000
"""

import argparse
import time

import gymnasium as gym
import numpy as np
import torch as th

import sb3_dbd  # noqa: F401  (registers the pixel env ids)
from probe_cartpole import UPRIGHT_COS  # the same "near upright" as the probes of trained models
from sb3_dbd.torch_layers import ConvEncoder


def collect_upright_frames(env_id: str, steps: int, action_repeat: int, seed: int):
    """:return: ``(frames (N, 3, 64, 64) uint8, sin θ (N,), episode index (N,))`` of the frames near upright."""
    env = gym.make(env_id, action_repeat=action_repeat)
    env.action_space.seed(seed)
    observation, info = env.reset(seed=seed)
    frames, leans, episodes, episode = [], [], [], 0
    for _ in range(steps):
        theta = info["state"][1]
        if np.cos(theta) > UPRIGHT_COS:
            frames.append(observation.transpose(2, 0, 1))
            leans.append(np.sin(theta))
            episodes.append(episode)
        observation, _, terminated, truncated, info = env.step(env.action_space.sample())
        if terminated or truncated:
            observation, info = env.reset()
            episode += 1
    return np.stack(frames), np.array(leans, dtype=np.float32), np.array(episodes)


def held_out_r2(prediction: np.ndarray, target: np.ndarray) -> float:
    """``1 − MSE / Var`` of the held-out targets."""
    return float(1.0 - np.mean((prediction - target) ** 2) / np.var(target))


def ridge_r2(train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray) -> float:
    """Held-out R² of an affine ridge fit, with penalty ``1e-3·trace(XᵀX)/d`` on the centred features."""
    mean_x, mean_y = train_x.mean(axis=0), train_y.mean()
    x = train_x - mean_x
    gram = x.T @ x
    penalty = 1e-3 * np.trace(gram) / len(gram)
    weights = np.linalg.solve(gram + penalty * np.eye(len(gram)), x.T @ (train_y - mean_y))
    return held_out_r2((test_x - mean_x) @ weights + mean_y, test_y)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="sb3_dbd/cartpole-balance-video-train-v0")
    parser.add_argument("--steps", type=int, default=6000, help="agent steps of uniformly random actions")
    parser.add_argument("--action-repeat", type=int, default=8)
    parser.add_argument("--cnn-depth", type=int, default=16)
    parser.add_argument("--learning-rate", type=float, default=6e-4)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--updates", type=int, nargs="+", default=[250, 500, 1000, 2000])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    th.manual_seed(args.seed)

    frames, leans, episodes = collect_upright_frames(args.env, args.steps, args.action_repeat, args.seed)
    test = episodes >= np.quantile(episodes, 0.8)  # the last fifth of the episodes is held out
    images = th.as_tensor(frames, dtype=th.float32) / 255.0
    target = th.as_tensor(leans)[:, None]
    print(
        f"{args.env}: {len(frames)} frames near upright (cos θ > {UPRIGHT_COS}) from {args.steps} random steps, "
        f"{int(test.sum())} of them in held-out episodes; sin θ std {leans.std():.3f}"
    )

    space = gym.spaces.Box(0, 255, frames.shape[1:], np.uint8)
    encoder = ConvEncoder(space, cnn_depth=args.cnn_depth)
    head = th.nn.Linear(encoder.features_dim, 1)
    with th.no_grad():
        features = encoder(images).numpy()
    untrained = ridge_r2(features[~test], leans[~test], features[test], leans[test])
    print(f"baseline: ridge probe of the untrained encoder, held-out R² {untrained:.3f}")

    optimizer = th.optim.Adam([*encoder.parameters(), *head.parameters()], lr=args.learning_rate)
    train_rows = np.flatnonzero(~test)
    rng = np.random.default_rng(args.seed)
    start, done = time.perf_counter(), 0
    for checkpoint in sorted(args.updates):
        for _ in range(checkpoint - done):
            rows = th.as_tensor(rng.choice(train_rows, size=args.batch_size))
            loss = (head(encoder(images[rows])) - target[rows]).pow(2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        done = checkpoint
        seconds = time.perf_counter() - start
        with th.no_grad():
            r2 = held_out_r2(head(encoder(images[test])).squeeze(-1).numpy(), leans[test])
            seen = train_rows[: int(test.sum())]
            fit = held_out_r2(head(encoder(images[seen])).squeeze(-1).numpy(), leans[seen])
        print(
            f"trained on sin θ: {checkpoint:>5} updates of {args.batch_size} frames, held-out R² {r2:.3f}, "
            f"on training frames {fit:.3f} ({seconds:.0f} s)"
        )


if __name__ == "__main__":
    main()
