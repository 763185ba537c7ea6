"""benchmarks/cartpole_failure.py: why a CartPoleNoVel-v1 episode ended, read from the CartPole state."""

from __future__ import annotations

import math

import numpy as np

import dpfrl
from tests.helpers import load_benchmark


def _load():
    return load_benchmark("cartpole_failure")


def test_end_causes():
    tool = _load()
    theta_limit = 12 * 2 * math.pi / 360
    assert tool.end_cause(np.array([2.41, 0.0, 0.0, 0.0]), truncated=False) == "cart"
    assert tool.end_cause(np.array([-2.41, 0.0, 0.0, 0.0]), truncated=False) == "cart"
    assert tool.end_cause(np.array([0.0, 0.0, -theta_limit - 1e-3, 0.0]), truncated=False) == "pole"
    assert tool.end_cause(np.array([2.39, 0.0, theta_limit - 1e-3, 0.0]), truncated=True) == "time"


def test_every_episode_gets_one_cause(tmp_path):
    tool = _load()
    run = dpfrl.train("CartPoleNoVel-v1", model="gru", total_steps=256, run_dir=tmp_path / "run",
                      **{"torch_threads": 1, "eval_episodes": 0})
    for deterministic in (True, False):
        result = tool.play(run.policy, episodes=3, seed=5, deterministic=deterministic)
        assert sum(result["ends"].values()) == 3 and result["ends"]["unknown"] == 0
        assert 1 <= result["length_mean"] <= 500
        assert result == tool.play(run.policy, episodes=3, seed=5, deterministic=deterministic)  # repeatable
