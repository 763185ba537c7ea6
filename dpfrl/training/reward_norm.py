"""Reward normalisation by the running spread of the discounted return, as Stable-Baselines3's ``VecNormalize``
does for rewards (``algo.normalize_reward``).

Each env keeps a discounted return ``R <- gamma * R + r``; every step folds the envs' ``R`` into a running
variance (the parallel update of :class:`~dpfrl.networks.running_norm.RunningNorm`, with the same
``count = 1e-4`` start, kept as float64 numbers so that a step costs no tensor operators) and the training reward
becomes ``clip(r / sqrt(var + 1e-8), -10, 10)``; ``R`` restarts at 0 after a step that ends the env's episode
(terminated or truncated). Only the rewards the returns are built from change: episode returns and
scores are the env's own. The statistics travel in checkpoints, so a resumed run continues them exactly.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from dpfrl.networks.running_norm import RunningNorm, fold_moments

__all__ = ["RewardNormalizer"]


class RewardNormalizer:
    """Divides the rewards of ``num_envs`` envs by the running standard deviation of their discounted returns."""

    def __init__(self, num_envs: int, gamma: float, clip: float = 10.0, eps: float = 1e-8):
        self.gamma, self.clip, self.eps = float(gamma), float(clip), float(eps)
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4  # RunningNorm's start
        self.returns = np.zeros(num_envs, np.float64)

    def __call__(self, reward: np.ndarray, done: np.ndarray) -> np.ndarray:
        """The normalised rewards ``[num_envs]`` of one step; ``done`` marks the envs whose episode it ended."""
        reward = np.asarray(reward, np.float64)
        self.returns = self.returns * self.gamma + reward
        self.mean, self.var, self.count = fold_moments(self.mean, self.var, self.count, float(self.returns.mean()),
                                                       float(self.returns.var()), self.returns.size)
        scale = math.sqrt(self.var + self.eps)
        out = np.clip(reward / scale, -self.clip, self.clip)
        self.returns[np.asarray(done, bool)] = 0.0
        return out

    def state_dict(self) -> dict[str, Any]:
        stats = {k: torch.tensor(v, dtype=torch.float64) for k, v in
                 (("mean", self.mean), ("var", self.var), ("count", self.count))}
        return {"stats": stats, "returns": torch.from_numpy(self.returns.copy())}

    def load_state_dict(self, data: dict[str, Any]) -> None:
        returns = torch.as_tensor(data["returns"], dtype=torch.float64).numpy()
        if returns.shape != self.returns.shape:
            raise ValueError(f"reward normaliser: {returns.shape[0]} envs' returns saved, {self.returns.shape[0]} envs now")
        stats = RunningNorm(())
        stats.load_state_dict(data["stats"])  # checks the names and shapes
        self.mean, self.var, self.count = (float(getattr(stats, k)) for k in ("mean", "var", "count"))
        self.returns = returns.copy()
