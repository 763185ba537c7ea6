"""Discriminative compatibility function f_obs (paper Eq. 4, Appendix "PF-GRU").

``log f_obs(h, o) = W_o [h, enc(o)] + b_o``: one linear layer, read as the log of an unnormalised,
non-negative compatibility. It is added to the previous log-weights and the sum is renormalised in log
space. Nothing normalises it over observations: that is what makes it discriminative.

The input is ``enc(o_t)`` as the paper states; the authors' later code also feeds the action encoding,
which callers get by passing ``[enc(o_t), enc(a_{t-1})]`` as ``x`` with a matching ``input_size``.
"""

from __future__ import annotations

import torch
from torch import nn

from dpfrl.belief import ParticleBelief, normalise_log_weights

__all__ = ["CompatibilityFunction"]


class CompatibilityFunction(nn.Module):
    """One linear layer on ``[h_t^i, x_t]`` giving log f_obs, ``[B, K]``."""

    def __init__(self, hidden_size: int, input_size: int):
        super().__init__()
        self.h_proj = nn.Linear(hidden_size, 1, bias=False)
        self.x_proj = nn.Linear(input_size, 1)  # holds b_o

    def log_compatibility(self, hidden: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """log f_obs for hidden ``[B, K, H]`` and per-env input ``x [B, D]``; the x part is shared over K."""
        return self.h_proj(hidden).squeeze(-1) + self.x_proj(x)

    def forward(self, belief: ParticleBelief, hidden: torch.Tensor, x: torch.Tensor) -> ParticleBelief:
        """Reweight: log w_t = normalise(log w_{t-1} + log f_obs(h_t, x_t))."""
        log_w = normalise_log_weights(belief.log_weights + self.log_compatibility(hidden, x))
        return ParticleBelief(belief.particles, log_w)
