"""Observation-conditioned stochastic transition f_trans (paper Eq. 3, Appendix "PF-GRU").

Both cells update every particle of every env in one batched call: particles ``[B, K, S]`` and the
per-env input ``x_t = [enc(o_t), enc(a_{t-1})]`` of shape ``[B, D]``. The input-dependent half of every
affine map is computed once per env and broadcast over the K particles, which is exact and saves a factor
K of input matmuls. Its weight gradient over all the steps of a backward pass is one matmul
(:class:`dpfrl.perf.deferred_grad.DeferredGradLinear`).

PF-GRU (Ma et al. 2020, as DPFRL's appendix states it):

    z = sigmoid(W_z [h, x] + b_z),   r = sigmoid(W_r [h, x] + b_r)
    sigma = softplus(W_s [h, x] + b_s) + min_std
    n = W_n [r * h, x] + b_n + eps,  eps ~ N(0, sigma^2)     (reparameterised: eps = sigma * N(0, 1))
    h' = (1 - z) * act(n) + z * h

with ``act = tanh`` as in the paper's GRU (the authors' code uses ReLU after a BatchNorm over particle
slots; ``activation="relu"`` offers the ReLU without the BatchNorm quirk).

The authors' PF-GRU (``cell="pfgru-authors"``, :class:`AuthorsPFGRUCell`, the cell of the authors' code):

    z = sigmoid(W_z [h, x] + b_z),   r = sigmoid(W_r [h, x] + b_r)
    [mu, s] = W_n [r * h, x] + b_n                         (one layer, 2H outputs)
    n = mu + (softplus(s) + min_std) * N(0, 1)
    h' = (1 - z) * ReLU(BN_K(n)) + z * h

where BN_K is a BatchNorm whose channels are the K particle slots: slot k is normalised with the mean and
variance of n over the envs of the step and the H units (``BatchNorm1d(K)`` on ``[B, K, H]``), with a learned
scale and shift per slot, always with batch statistics (the authors' code never leaves train mode; no running
statistics are kept). Unlike the paper's cell, the std comes from the r-gated layer, as in that code.
Starting from h = 0 the particles stay non-negative.

PF-LSTM (the LSTM counterpart of PF-RNNs): a particle holds ``[h, c]`` (S = 2H); the candidate memory
gets the same learned Gaussian noise: g = W_g [h, x] + b_g + eps, c' = f*c + i*tanh(g), h' = o*tanh(c').

The cells are the registry :data:`CELLS` (:func:`register_cell`); each builds itself from the belief options with
``from_options`` and declares the options it reads beside its code (:mod:`dpfrl.belief.options`).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from dpfrl.belief.options import DeclaresOptions, register_in
from dpfrl.checks import check_choice
from dpfrl.perf.deferred_grad import DeferredGradLinear

__all__ = ["CELLS", "AuthorsPFGRUCell", "PFGRUCell", "PFLSTMCell", "TransitionCell", "make_transition", "register_cell"]

CELLS: dict[str, type[TransitionCell]] = {}
"""The registry of transition cells (``model.belief.cell``): one entry per :func:`register_cell`."""

_ACTIVATIONS = {"tanh": torch.tanh, "relu": torch.relu}


def _projection(cell: PFGRUCell | AuthorsPFGRUCell | PFLSTMCell, x: torch.Tensor,
                projected: torch.Tensor | None) -> torch.Tensor:
    """``projected`` (or ``cell.x_proj(x)``) as ``[B, 1, P]``, broadcast over the particles."""
    return (cell.x_proj(x) if projected is None else projected)[:, None, :]


def _noise(like: torch.Tensor, generator: torch.Generator | None, noise: torch.Tensor | None) -> torch.Tensor:
    if noise is not None:
        return noise
    return torch.randn(like.shape, generator=generator, device=like.device, dtype=like.dtype)


def register_cell(name: str):
    """Class decorator: make ``model.belief.cell = name`` build this cell (via its ``from_options``)."""
    return register_in(CELLS, "cell", name)


class TransitionCell(DeclaresOptions, nn.Module):
    """Common interface: ``forward(particles [B,K,S], x [B,D], generator, noise) -> particles [B,K,S]``.

    ``noise`` (optional) is the standard normal draw ``[B, K, H]`` of the step; without it one is drawn
    from ``generator``. ``return_std=True`` returns ``(particles, std)`` with the step's transition std
    ``[B, K, H]`` (sigma, the scale of the Gaussian noise). ``projected`` (instead of ``x``) is
    ``project(x)``, the input's half of the cell's affine maps: a sequence computes it for all its steps in
    one matmul.
    """

    hidden_size: int
    state_size: int

    @classmethod
    def from_options(cls, input_size: int, hidden_size: int, min_std: float, activation: str = "tanh",
                     num_particles: int | None = None) -> TransitionCell:
        """The cell for the belief options (``activation`` and ``num_particles`` where it reads them)."""
        raise NotImplementedError

    def project(self, x: torch.Tensor) -> torch.Tensor | None:
        """The input-dependent half of the cell's affine maps (with the biases), ``[..., P]``; None for a cell
        without one (its ``forward`` then takes no ``projected``)."""
        x_proj = getattr(self, "x_proj", None)
        return x_proj(x) if isinstance(x_proj, nn.Module) else None

    def hidden(self, particles: torch.Tensor) -> torch.Tensor:
        """The part of a particle the belief summary reads (h), ``[B, K, H]``."""
        return particles[..., : self.hidden_size]


class PFGRUCell(TransitionCell):
    """Stochastic GRU cell over particles (PF-GRU)."""

    options = {"activation": "activation applies to cell 'pfgru' only"}

    @classmethod
    def from_options(cls, input_size: int, hidden_size: int, min_std: float, activation: str = "tanh",
                     num_particles: int | None = None) -> TransitionCell:
        return cls(input_size, hidden_size, min_std=min_std, activation=activation)

    def __init__(self, input_size: int, hidden_size: int, min_std: float = 1e-3, activation: str = "tanh"):
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation: expected one of {sorted(_ACTIVATIONS)}, got {activation!r}")
        if min_std < 0:
            raise ValueError(f"min_std: expected >= 0, got {min_std}")
        self.hidden_size = self.state_size = hidden_size
        self.min_std = min_std
        self.activation = activation
        # z, r, sigma, n parts from x (with biases); one weight-gradient matmul per backward pass over all steps
        self.x_proj = DeferredGradLinear(input_size, 4 * hidden_size)
        self.h_proj = nn.Linear(hidden_size, 3 * hidden_size, bias=False)  # z, r, sigma parts from h
        self.n_proj = nn.Linear(hidden_size, hidden_size, bias=False)  # n part from r * h

    def forward(
        self,
        particles: torch.Tensor,
        x: torch.Tensor,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
        return_std: bool = False,
        projected: torch.Tensor | None = None,
    ):
        h = particles
        xz, xr, xs, xn = _projection(self, x, projected).chunk(4, dim=-1)
        hz, hr, hs = self.h_proj(h).chunk(3, dim=-1)
        z = torch.sigmoid(xz + hz)
        r = torch.sigmoid(xr + hr)
        std = F.softplus(xs + hs) + self.min_std
        n = self.n_proj(r * h) + xn + std * _noise(h, generator, noise)
        out = (1.0 - z) * _ACTIVATIONS[self.activation](n) + z * h
        return (out, std) if return_std else out


class AuthorsPFGRUCell(TransitionCell):
    """The authors' code's PF-GRU: std from the r-gated layer, BatchNorm over particle slots, then ReLU."""

    reasons = {"activation": "activation applies to cell 'pfgru' only (pfgru-authors has ReLU after its BatchNorm "
                             "over particle slots)"}

    @classmethod
    def from_options(cls, input_size: int, hidden_size: int, min_std: float, activation: str = "tanh",
                     num_particles: int | None = None) -> TransitionCell:
        if num_particles is None:
            raise ValueError("cell 'pfgru-authors': needs num_particles (its BatchNorm is over the particle slots)")
        return cls(input_size, hidden_size, num_particles, min_std=min_std)

    def __init__(self, input_size: int, hidden_size: int, num_particles: int, min_std: float = 1e-3):
        super().__init__()
        if min_std < 0:
            raise ValueError(f"min_std: expected >= 0, got {min_std}")
        if num_particles < 1:
            raise ValueError(f"num_particles: expected K >= 1, got {num_particles}")
        self.hidden_size = self.state_size = hidden_size
        self.num_particles, self.min_std = num_particles, min_std
        # z, r, mu, s parts from x (with the biases of W_z, W_r, W_n); gradients batched over the steps
        self.x_proj = DeferredGradLinear(input_size, 4 * hidden_size)
        self.h_proj = nn.Linear(hidden_size, 2 * hidden_size, bias=False)  # z, r parts from h
        self.n_proj = nn.Linear(hidden_size, 2 * hidden_size, bias=False)  # mu, s parts from r * h
        self.slot_norm = nn.BatchNorm1d(num_particles, track_running_stats=False)  # channels = particle slots

    def forward(
        self,
        particles: torch.Tensor,
        x: torch.Tensor,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
        return_std: bool = False,
        projected: torch.Tensor | None = None,
    ):
        h = particles
        xz, xr, xm, xs = _projection(self, x, projected).chunk(4, dim=-1)
        hz, hr = self.h_proj(h).chunk(2, dim=-1)
        z = torch.sigmoid(xz + hz)
        r = torch.sigmoid(xr + hr)
        nm, ns = self.n_proj(r * h).chunk(2, dim=-1)
        std = F.softplus(ns + xs) + self.min_std
        n = nm + xm + std * _noise(h, generator, noise)
        out = (1.0 - z) * torch.relu(self.slot_norm(n)) + z * h
        return (out, std) if return_std else out


class PFLSTMCell(TransitionCell):
    """Stochastic LSTM cell over particles (PF-LSTM); a particle is ``[h, c]``."""

    @classmethod
    def from_options(cls, input_size: int, hidden_size: int, min_std: float, activation: str = "tanh",
                     num_particles: int | None = None) -> TransitionCell:
        if activation != "tanh":
            raise ValueError(f"activation: PF-LSTM uses tanh only, got {activation!r}")
        return cls(input_size, hidden_size, min_std=min_std)

    def __init__(self, input_size: int, hidden_size: int, min_std: float = 1e-3):
        super().__init__()
        if min_std < 0:
            raise ValueError(f"min_std: expected >= 0, got {min_std}")
        self.hidden_size = hidden_size
        self.state_size = 2 * hidden_size
        self.min_std = min_std
        self.x_proj = DeferredGradLinear(input_size, 5 * hidden_size)  # i, f, o, g, sigma from x
        self.h_proj = nn.Linear(hidden_size, 5 * hidden_size, bias=False)

    def forward(
        self,
        particles: torch.Tensor,
        x: torch.Tensor,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
        return_std: bool = False,
        projected: torch.Tensor | None = None,
    ):
        h, c = particles.chunk(2, dim=-1)
        gates = _projection(self, x, projected) + self.h_proj(h)
        i, f, o, g, s = gates.chunk(5, dim=-1)
        std = F.softplus(s) + self.min_std
        g = g + std * _noise(h, generator, noise)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        out = torch.cat([h, c], dim=-1)
        return (out, std) if return_std else out


register_cell("pfgru")(PFGRUCell)
register_cell("pflstm")(PFLSTMCell)
register_cell("pfgru-authors")(AuthorsPFGRUCell)


def make_transition(
    cell: str, input_size: int, hidden_size: int, min_std: float, activation: str = "tanh",
    num_particles: int | None = None,
) -> TransitionCell:
    """Build the transition cell registered as ``cell`` (:data:`CELLS`: "pfgru", "pflstm" or "pfgru-authors",
    which needs ``num_particles``)."""
    check_choice("cell", cell, CELLS, error=ValueError)
    return CELLS[cell].from_options(input_size, hidden_size, min_std, activation, num_particles=num_particles)
