"""Belief summaries: what the actor and critic see of a particle belief (paper Sec. 3.4).

* ``mgf`` (paper default): ``[h_bar, M^{1:m}]`` with the mean particle ``h_bar = sum_i w_i h_i`` and MGF
  features ``M_j = sum_i w_i exp(v_j . h_i)`` at m learned locations v_j (rows of a bias-free linear
  layer). They are computed as ``log M_j = logsumexp_i(log w_i + v_j . h_i)``, which never overflows, and
  **the policy receives log M_j** (``mgf_output="log"``; a monotone reparameterisation of M_j that stays
  finite for any particle magnitude). ``mgf_output="value"`` gives M_j itself, with log M_j clamped at
  ``max_log_mgf`` before exp so it cannot overflow.
* ``mgf`` with ``mgf_activation="relu"``: the authors' "generalised MGF", ``sum_i w_i ReLU(v_j . h_i + c_j)``
  (optionally with BatchNorm over features before the ReLU, ``mgf_batchnorm``; the code's BatchNorm over
  particle slots is a quirk not copied).
* ``mean`` (ablation DPFRL-mean): the mean particle only.
* ``gru`` (ablation DPFRL-GRUmerge, and DVRL): a single-layer GRU run over the K particles as a sequence of
  ``[h_i, w_i]`` (normalised weights); its final hidden state (size H) is the summary. ``input_size`` sets
  the per-particle vector's size when it is not H: DVRL's particles give ``[h_i, enc(z_i)]`` (2H), so its
  GRU maps 2H + 1 -> H.

Each is a class in the registry :data:`SUMMARIES` (:func:`register_summary`), with the ``BeliefConfig`` options
it reads declared beside it (:mod:`dpfrl.belief.options`); ``BeliefSummary(kind, ...)`` builds the one named
``kind``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import nn

from dpfrl.belief.options import DeclaresOptions, register_in
from dpfrl.checks import check_choice

__all__ = ["SUMMARIES", "BeliefSummary", "GRUSummary", "MGFSummary", "MeanSummary", "register_summary"]

SUMMARIES: dict[str, type[BeliefSummary]] = {}
"""The registry of belief summaries (``model.belief.summary``): one entry per :func:`register_summary`."""

_MGF_OPTIONS = ("num_mgf_features", "mgf_activation", "mgf_output", "mgf_batchnorm")


def register_summary(name: str):
    """Class decorator: make ``model.belief.summary = name`` (and ``BeliefSummary(name, ...)``) build this summary."""
    return register_in(SUMMARIES, "summary", name)


class BeliefSummary(DeclaresOptions, nn.Module):
    """``forward(hidden [B,K,H], log_weights [B,K]) -> features [B, output_size]`` (``gru``: hidden
    ``[B, K, input_size]``). ``BeliefSummary(kind, ...)`` builds the summary registered as ``kind``."""

    kind: ClassVar[str]
    reads_input_size: ClassVar[bool] = False
    """Whether the per-particle vector may differ from h in size (``input_size``)."""

    def __new__(cls, *args: Any, **kwargs: Any):
        if cls is BeliefSummary:  # BeliefSummary(kind, ...): the registered class of that kind
            kind: Any = args[0] if args else kwargs.get("kind")
            check_choice("summary", kind, SUMMARIES, error=ValueError)
            cls = SUMMARIES[kind]
        return super().__new__(cls)

    def __init__(
        self,
        kind: str,
        hidden_size: int,
        num_features: int = 256,
        mgf_activation: str = "exp",
        mgf_output: str = "log",
        mgf_batchnorm: bool = False,
        max_log_mgf: float = 30.0,
        input_size: int | None = None,
    ):
        super().__init__()
        check_choice("summary", kind, (self.kind,), error=ValueError)
        check_choice("mgf_activation", mgf_activation, ("exp", "relu"), error=ValueError)
        check_choice("mgf_output", mgf_output, ("log", "value"), error=ValueError)
        self.check_num_features(num_features)
        if input_size is not None and input_size != hidden_size and not self.reads_input_size:
            raise ValueError(f"input_size: summary {kind!r} reads particles of size hidden_size={hidden_size}, got {input_size}")
        self.hidden_size = hidden_size
        self.input_size = hidden_size if input_size is None else input_size
        self.mgf_activation, self.mgf_output, self.max_log_mgf = mgf_activation, mgf_output, max_log_mgf
        self.num_features = 0
        self.build(num_features, mgf_batchnorm)

    def build(self, num_features: int, mgf_batchnorm: bool) -> None:
        """Create this summary's layers (called at the end of ``__init__``; the options it ignores are passed too)."""

    def check_num_features(self, num_features: int) -> None:
        """Raise ValueError if this summary cannot have ``num_features`` features (those it ignores pass)."""

    @property
    def batch_statistics(self) -> bool:
        """Whether the features depend on the batch they are computed in (BatchNorm in training mode), so that a
        sequence's steps must be summarised one by one."""
        return self.training and any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in self.modules())

    @property
    def output_size(self) -> int:
        return self.hidden_size + self.num_features

    def mean(self, hidden: torch.Tensor, log_weights: torch.Tensor) -> torch.Tensor:
        """The mean particle sum_i w_i h_i, ``[B, H]``."""
        return torch.einsum("bk,bkh->bh", log_weights.exp(), hidden)


@register_summary("mgf")
class MGFSummary(BeliefSummary):
    """``[h_bar, M^{1:m}]``: the mean particle and m MGF features (module docstring)."""

    kind = "mgf"
    options = {f: "MGF options apply to summary 'mgf' only, not {summary!r}" for f in _MGF_OPTIONS}

    def build(self, num_features: int, mgf_batchnorm: bool) -> None:
        self.num_features = num_features
        self.locations = nn.Linear(self.hidden_size, num_features, bias=self.mgf_activation == "relu")
        use_bn = mgf_batchnorm and self.mgf_activation == "relu"
        self.norm = nn.BatchNorm1d(num_features) if use_bn else nn.Identity()

    def check_num_features(self, num_features: int) -> None:
        if num_features < 1:
            raise ValueError(f"num_mgf_features: expected >= 1, got {num_features}")

    @classmethod
    def unused_options(cls, config: Any) -> dict[str, str]:
        """mgf_output without the exp activation, mgf_batchnorm without the ReLU."""
        if config.mgf_activation == "relu":
            return {"mgf_output": "mgf_output applies to mgf_activation 'exp' only"}
        return {"mgf_batchnorm": "mgf_batchnorm applies to mgf_activation 'relu' only"}

    def forward(self, hidden: torch.Tensor, log_weights: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.mean(hidden, log_weights), self.mgf_features(hidden, log_weights)], dim=-1)

    def log_mgf(self, hidden: torch.Tensor, log_weights: torch.Tensor) -> torch.Tensor:
        """log M_j = logsumexp_i(log w_i + v_j . h_i), ``[B, m]``; finite for any finite input."""
        return torch.logsumexp(log_weights[..., None] + self.locations(hidden), dim=1)

    def mgf_features(self, hidden: torch.Tensor, log_weights: torch.Tensor) -> torch.Tensor:
        """The m MGF features as the policy receives them (see module docstring)."""
        if self.mgf_activation == "relu":
            b, k, _ = hidden.shape
            proj = self.norm(self.locations(hidden).reshape(b * k, -1)).reshape(b, k, -1)
            return torch.einsum("bk,bkm->bm", log_weights.exp(), torch.relu(proj))
        log_m = self.log_mgf(hidden, log_weights)
        if self.mgf_output == "log":
            return log_m
        return log_m.clamp(max=self.max_log_mgf).exp()


@register_summary("mean")
class MeanSummary(BeliefSummary):
    """The mean particle only (DPFRL-mean)."""

    kind = "mean"

    def forward(self, hidden: torch.Tensor, log_weights: torch.Tensor) -> torch.Tensor:
        return self.mean(hidden, log_weights)


@register_summary("gru")
class GRUSummary(BeliefSummary):
    """A GRU over the particles ``[h_i, w_i]``; its final hidden state (DPFRL-GRUmerge, DVRL)."""

    kind = "gru"
    reads_input_size = True

    def build(self, num_features: int, mgf_batchnorm: bool) -> None:
        self.gru = nn.GRU(self.input_size + 1, self.hidden_size, batch_first=True)

    def forward(self, hidden: torch.Tensor, log_weights: torch.Tensor) -> torch.Tensor:
        seq = torch.cat([hidden, log_weights.exp()[..., None]], dim=-1)
        return self.gru(seq)[1][0]
