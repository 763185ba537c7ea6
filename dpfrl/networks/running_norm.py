"""A running observation normaliser kept inside the model, so checkpoints, evaluation and ``predict`` see the
statistics the policy was trained with.

:class:`RunningNorm` holds the running mean and variance of every observation entry (float64 buffers) and maps
``x -> clip((x - mean) / sqrt(var + eps), -clip, clip)``, as Stable-Baselines3's ``VecNormalize`` does for
observations (the same ``count = 1e-4`` start, ``eps = 1e-8`` and clip 10). The statistics change only through
:meth:`RunningNorm.update`, which the trainer calls with a rollout's observations *after* that rollout's update,
so the update re-runs the rollout with exactly the statistics it was collected with.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["RunningNorm", "fold_moments"]


def fold_moments(mean, var, count, batch_mean, batch_var, n: int):
    """The running ``(mean, var, count)`` with a batch of ``n`` values of mean ``batch_mean`` and (population)
    variance ``batch_var`` folded in (Chan et al.'s parallel update); numbers or tensors alike."""
    total = count + n
    delta = batch_mean - mean
    m2 = var * count + batch_var * n + delta * delta * count * n / total
    return mean + delta * n / total, m2 / total, total


class RunningNorm(nn.Module):
    """Running mean/variance normalisation of observations of shape ``shape``."""

    mean: torch.Tensor
    var: torch.Tensor
    count: torch.Tensor

    def __init__(self, shape: tuple[int, ...], clip: float = 10.0, eps: float = 1e-8):
        super().__init__()
        self.shape, self.clip, self.eps = tuple(int(v) for v in shape), float(clip), float(eps)
        self.register_buffer("mean", torch.zeros(self.shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(self.shape, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = (obs.to(torch.float64) - self.mean) / torch.sqrt(self.var + self.eps)
        return out.clamp(-self.clip, self.clip).to(torch.float32)

    @torch.no_grad()
    def update(self, obs: torch.Tensor) -> None:
        """Fold a batch ``[N, *shape]`` into the statistics (the parallel mean/variance update of Chan et al.)."""
        batch = obs.reshape(-1, *self.shape).to(device=self.mean.device, dtype=torch.float64)
        n = batch.shape[0]
        if n == 0:
            return
        mean, var, count = fold_moments(self.mean, self.var, self.count, batch.mean(0), batch.var(0, unbiased=False), n)
        self.mean.copy_(mean)
        self.var.copy_(var)
        self.count.copy_(count)
