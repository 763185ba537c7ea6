"""Why a trained CartPoleNoVel-v1 policy's episodes end: the cart leaves the track, the pole falls, or time runs out.

    python benchmarks/cartpole_failure.py RUN_DIR [--episodes 20] [--seed 12345]

Loads a run (``dpfrl.load``), plays ``--episodes`` episodes with deterministic actions and as many with sampled
ones, each from a fresh belief on envs seeded ``seed, seed + 1, ...``, and prints one JSON line per mode: the
mean and std of the episode length, how many episodes ended by each cause, and the mean cart position at the
end. The cause is read from the underlying CartPole state (``|x| > 2.4``: cart; ``|theta| > 12 degrees``: pole;
neither, at the 500-step limit: time).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import dpfrl.envs  # noqa: F401  (registers CartPoleNoVel-v1)
from dpfrl.experiments.api import load

X_LIMIT, THETA_LIMIT = 2.4, 12 * 2 * math.pi / 360


def end_cause(state: np.ndarray, truncated: bool) -> str:
    """'cart', 'pole' or 'time' for the CartPole state ``(x, x_dot, theta, theta_dot)`` at the episode's end."""
    if abs(state[0]) > X_LIMIT:
        return "cart"
    if abs(state[2]) > THETA_LIMIT:
        return "pole"
    return "time" if truncated else "unknown"


def play(policy, episodes: int, seed: int, deterministic: bool) -> dict:
    env = gym.make("CartPoleNoVel-v1")
    lengths, causes, final_x = [], {"cart": 0, "pole": 0, "time": 0, "unknown": 0}, []
    for i in range(episodes):
        policy.seed(seed + i)
        obs, _ = env.reset(seed=seed + i)
        state, start, steps = None, np.ones(1, dtype=bool), 0
        while True:
            action, state = policy.predict(obs[None], state, start, deterministic=deterministic)
            obs, _, terminated, truncated, _ = env.step(int(action[0]))
            start, steps = np.zeros(1, dtype=bool), steps + 1
            if terminated or truncated:
                break
        cart = np.asarray(env.unwrapped.state, dtype=np.float64)
        lengths.append(steps)
        causes[end_cause(cart, truncated and not terminated)] += 1
        final_x.append(float(cart[0]))
    env.close()
    return {"deterministic": deterministic, "episodes": episodes, "length_mean": float(np.mean(lengths)),
            "length_std": float(np.std(lengths)), "ends": causes, "final_x_mean": float(np.mean(final_x))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=12345)
    args = parser.parse_args(argv)
    policy = load(args.run_dir).policy
    for deterministic in (True, False):
        print(json.dumps({"run_dir": str(args.run_dir), **play(policy, args.episodes, args.seed, deterministic)}),
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
