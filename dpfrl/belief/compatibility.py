"""Observation updates of the particle weights: the discriminative f_obs (paper Eq. 4) in its registered forms,
and its generative counterpart (the DPFRL-generative ablation, paper Sec. 4.5).

**Discriminative** (``compatibility="discriminative"``, the paper's default): ``log f_obs(h, x)`` with
``x = enc(o_t)``, read as the log of an unnormalised, non-negative compatibility. It is added to the previous
log-weights and the sum is renormalised in log space. Nothing normalises it over observations: that is what
makes it discriminative. Its form is a registry entry (:data:`FOBS_FORMS`, ``model.belief.fobs``):

* ``linear`` (the paper): ``log f = w_h . h + w_x . x + b``, one linear layer on ``[h, x]``. It is additive in
  h and x, so the observation's term is the same for every particle and cancels in the normalisation: the
  ratio of two particles' weights, ``exp(w_h . (h_i - h_j))``, does not depend on the observation.
* ``mlp`` (``fobs_hidden = N > 0``): ``log f = w_2 . ReLU(W_1 [h, x] + b_1) + b_2``, one hidden ReLU layer
  of N units, in which h and x interact (beyond the paper, which leaves "more complex architectures" to
  future work).
* ``bilinear``: ``log f = h^T W x + w_h . h + w_x . x + b`` (``W [H, D]``). The linear terms are the paper's
  layer, so ``W = 0`` is the linear f_obs; the bilinear term is the smallest one in which the observation
  can move one particle's weight against another's: ``log w_i - log w_j`` changes by ``(h_i - h_j)^T W x``.
  ``W x`` is computed once per env and dotted with the K particles.

Every form has ``log_compatibility(hidden [B, K, H], x [B, D]) -> [B, K]`` and
``pairwise_log_compatibility(hidden [N, K, H], x [N, M, D]) -> [N, M, K]``, which scores each particle set
against M candidate inputs of its own (the contrastive loss, :mod:`dpfrl.belief.contrastive`).

The input is ``enc(o_t)`` as the paper states; the authors' later code also feeds the action encoding,
which callers get by passing ``[enc(o_t), enc(a_{t-1})]`` as ``x`` with a matching ``input_size``.

**Generative** (``GenerativeCompatibility``): ``log p(o_t | h_t^i)``, a normalised density of the raw
observation under independent per-pixel (or per-feature) Gaussians whose mean and variance a decoder
computes from the particle (:class:`dpfrl.networks.decoders.GaussianDecoder`: transposed convs for images, an MLP
for vectors). Everything else is DPFRL's: the density takes f_obs's place in the same weight update, and
it is trained end to end by the RL loss only, with no reconstruction loss (paper Sec. 4.5).

Both share ``forward(belief, hidden, x, obs) -> belief``; the discriminative forms ignore ``obs``, the
generative one ignores ``x``. The two are the registry :data:`COMPATIBILITIES` (:func:`register_compatibility`);
each entry, like each f_obs form, declares the belief options it reads beside its code (:mod:`dpfrl.belief.options`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import torch
from torch import nn

from dpfrl.belief.options import DeclaresOptions, register_in, unused_in
from dpfrl.belief.particles import ParticleBelief, normalise_log_weights
from dpfrl.checks import check_choice, check_int
from dpfrl.networks.decoders import GaussianDecoder
from dpfrl.perf.deferred_grad import DeferredGradLinear

__all__ = ["COMPATIBILITIES", "CONTRASTIVE_OPTIONS", "CONTRASTIVE_REASON", "FOBS_FORMS", "FOBS_MODELS",
           "BilinearCompatibility", "CompatibilityFunction", "GenerativeCompatibility", "MLPCompatibility",
           "ObservationUpdate", "make_compatibility", "register_compatibility", "register_fobs"]

FOBS_MODELS = ("dpfrl", "dpfrl-p1", "dpfrl-mean", "dpfrl-grumerge", "dpfrl-pflstm")
"""The named models (``dpfrl models``) with a discriminative f_obs, those the contrastive loss applies to."""
CONTRASTIVE_OPTIONS = ("contrastive_coef", "contrastive_detach_particles")
"""The options of the contrastive loss on f_obs (dpfrl.belief.contrastive)."""
CONTRASTIVE_REASON = f"the contrastive loss trains a discriminative f_obs, which models {', '.join(FOBS_MODELS)} have"
"""Why the contrastive options do not apply where there is no discriminative f_obs."""

COMPATIBILITIES: dict[str, type[ObservationUpdate]] = {}
"""The registry of observation updates (``model.belief.compatibility``): one entry per :func:`register_compatibility`;
the discriminative one takes a form of :data:`FOBS_FORMS`."""


def register_compatibility(name: str):
    """Class decorator: make ``model.belief.compatibility = name`` build this update (via its ``from_options``)."""
    return register_in(COMPATIBILITIES, "compatibility", name)


class ObservationUpdate(DeclaresOptions, nn.Module):
    """An observation update of the particle weights, ``forward(belief, hidden, x, obs) -> belief``."""

    @classmethod
    def from_options(cls, hidden_size: int, input_size: int, obs_shape: tuple[int, ...] | None,
                     decoder_hidden: tuple[int, ...], hidden_units: int, form: str | None) -> ObservationUpdate:
        """The update for the belief options (:func:`make_compatibility` names them)."""
        raise NotImplementedError

    def project(self, x: torch.Tensor) -> torch.Tensor | None:
        """The part of the update that depends on the per-env input alone, ``[..., P]`` (a sequence computes it for
        all its steps in one matmul and passes it to ``forward`` as ``projected``); None for an update without one."""
        return None


@register_compatibility("discriminative")
class _Discriminative(ObservationUpdate):
    """The shared weight update of the discriminative forms."""

    options: ClassVar[Mapping[str, str]] = {
        **{f: f"{f} applies to compatibility 'discriminative' only" for f in ("fobs_input", "fobs_hidden", "fobs")},
        **{f: CONTRASTIVE_REASON for f in CONTRASTIVE_OPTIONS}}

    @classmethod
    def from_options(cls, hidden_size: int, input_size: int, obs_shape: tuple[int, ...] | None,
                     decoder_hidden: tuple[int, ...], hidden_units: int, form: str | None) -> ObservationUpdate:
        form = form or ("mlp" if hidden_units else "linear")
        check_choice("fobs", form, FOBS_FORMS, error=ValueError)
        return FOBS_FORMS[form](hidden_size, input_size, hidden_units)

    @classmethod
    def unused_options(cls, config: Any) -> dict[str, str]:
        """Those of the f_obs forms that ``config.fobs`` does not read; contrastive_detach_particles without the
        contrastive loss."""
        out = unused_in(FOBS_FORMS, config.fobs, config)
        if config.contrastive_coef == 0:
            out["contrastive_detach_particles"] = "contrastive_detach_particles applies with contrastive_coef > 0"
        return out

    def log_compatibility(self, hidden: torch.Tensor, x: torch.Tensor,
                          projected: torch.Tensor | None = None) -> torch.Tensor:
        """log f_obs ``[B, K]`` of hidden ``[B, K, H]`` and the per-env input ``x [B, D]`` (or its
        ``projected = project(x)``, computed ahead)."""
        raise NotImplementedError

    def pairwise_log_compatibility(self, hidden: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, belief: ParticleBelief, hidden: torch.Tensor, x: torch.Tensor,
                obs: torch.Tensor | None = None, projected: torch.Tensor | None = None) -> ParticleBelief:
        """Reweight: log w_t = normalise(log w_{t-1} + log f_obs(h_t, x_t))."""
        log_w = normalise_log_weights(belief.log_weights + self.log_compatibility(hidden, x, projected))
        return ParticleBelief(belief.particles, log_w)


def _at_least_fp32(t: torch.Tensor) -> torch.Tensor:
    """``t`` in fp32 when autocast made it half precision (fp64 stays fp64)."""
    return t.to(torch.promote_types(t.dtype, torch.float32))


class _FObsForm(_Discriminative):
    """A form of the discriminative f_obs (:data:`FOBS_FORMS`); its ``options`` are among the forms'."""

    options: ClassVar[Mapping[str, str]] = {}

    @classmethod
    def unused_options(cls, config: Any) -> dict[str, str]:
        return {}


FOBS_FORMS: dict[str, type[_FObsForm]] = {}
"""The registry of discriminative f_obs forms (``model.belief.fobs``): one entry per :func:`register_fobs`."""


def register_fobs(name: str):
    """Class decorator: make ``model.belief.fobs = name`` build this form, as ``cls(hidden_size, input_size,
    hidden_units)``."""
    return register_in(FOBS_FORMS, "f_obs form", name)


@register_fobs("linear")
class CompatibilityFunction(_FObsForm):
    """log f_obs on ``[h_t^i, x_t]``, ``[B, K]``: one linear layer (``hidden_units=0``, the paper's ``linear``)
    or an MLP with one ReLU layer of ``hidden_units`` units (``mlp``)."""

    def __init__(self, hidden_size: int, input_size: int, hidden_units: int = 0):
        super().__init__()
        check_int("hidden_units", hidden_units, 0, error=ValueError)
        self.hidden_units = hidden_units
        width = hidden_units or 1
        # the first layer, split into its h part and its x part (with the bias), the latter shared over K
        self.h_proj = nn.Linear(hidden_size, width, bias=False)
        self.x_proj = DeferredGradLinear(input_size, width)  # gradients batched like the transition's
        self.out = nn.Linear(hidden_units, 1) if hidden_units else None

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """The first layer's x part with its bias, ``[..., width]``."""
        return self.x_proj(x)

    def log_compatibility(self, hidden: torch.Tensor, x: torch.Tensor,
                          projected: torch.Tensor | None = None) -> torch.Tensor:
        """log f_obs for hidden ``[B, K, H]`` and per-env input ``x [B, D]``; the x part is shared over K."""
        pre = self.h_proj(hidden) + (self.project(x) if projected is None else projected)[:, None, :]
        if self.out is None:
            return _at_least_fp32(pre.squeeze(-1))  # log-weights stay fp32 under autocast
        return _at_least_fp32(self.out(torch.relu(pre)).squeeze(-1))

    def pairwise_log_compatibility(self, hidden: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """log f_obs of every particle set ``hidden [N, K, H]`` with each of its candidates ``x [N, M, D]``,
        ``[N, M, K]``."""
        pre = self.h_proj(hidden)[:, None] + self.x_proj(x)[:, :, None]  # [N, M, K, width]
        if self.out is None:
            return pre.squeeze(-1)
        return self.out(torch.relu(pre)).squeeze(-1)


@register_fobs("mlp")
class MLPCompatibility(CompatibilityFunction):
    """The ``mlp`` f_obs: :class:`CompatibilityFunction` with ``hidden_units`` > 0 (one hidden ReLU layer)."""

    options = {"fobs_hidden": "fobs_hidden applies to fobs 'mlp' only, not {fobs!r}"}


@register_fobs("bilinear")
class BilinearCompatibility(_FObsForm):
    """log f_obs = ``h^T W x + w_h . h + w_x . x + b``, ``[B, K]`` (module docstring)."""

    def __init__(self, hidden_size: int, input_size: int, hidden_units: int = 0):
        super().__init__()
        if hidden_units:
            raise ValueError(f"hidden_units: the bilinear f_obs has none (fobs_hidden applies to 'mlp'), got {hidden_units}")
        # every use of x goes through deferred layers, as the transition's does (a plain op on x would free the
        # encoder's graph before the deferred input gradients reach it; dpfrl.perf.deferred_grad)
        self.x_map = DeferredGradLinear(input_size, hidden_size, bias=False)  # its weight is W [H, D]
        nn.init.uniform_(self.x_map.weight, -1.0 / math.sqrt(hidden_size), 1.0 / math.sqrt(hidden_size))
        self.h_proj = nn.Linear(hidden_size, 1, bias=False)
        self.x_proj = DeferredGradLinear(input_size, 1)

    @property
    def weight(self) -> torch.Tensor:
        """W ``[H, D]`` of the bilinear term."""
        return self.x_map.weight

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """``[W x, w_x . x + b]``, ``[..., H + 1]``."""
        return torch.cat([self.x_map(x), self.x_proj(x)], dim=-1)

    def log_compatibility(self, hidden: torch.Tensor, x: torch.Tensor,
                          projected: torch.Tensor | None = None) -> torch.Tensor:
        """log f_obs for hidden ``[B, K, H]`` and per-env input ``x [B, D]``; ``W x`` is computed once per env."""
        wx, bx = (self.project(x) if projected is None else projected).split([hidden.shape[-1], 1], dim=-1)
        return _at_least_fp32(torch.einsum("bkh,bh->bk", hidden, wx) + self.h_proj(hidden).squeeze(-1) + bx)

    def pairwise_log_compatibility(self, hidden: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """log f_obs of every particle set ``hidden [N, K, H]`` with each of its candidates ``x [N, M, D]``,
        ``[N, M, K]``."""
        return (torch.einsum("nkh,nmh->nmk", hidden, self.x_map(x)) + self.h_proj(hidden).squeeze(-1)[:, None, :]
                + self.x_proj(x))


@register_compatibility("generative")
class GenerativeCompatibility(ObservationUpdate):
    """log p(o_t | h_t^i) under a pixel-wise (feature-wise) Gaussian decoded from h, ``[B, K]``."""

    @classmethod
    def from_options(cls, hidden_size: int, input_size: int, obs_shape: tuple[int, ...] | None,
                     decoder_hidden: tuple[int, ...], hidden_units: int, form: str | None) -> ObservationUpdate:
        if obs_shape is None:
            raise ValueError("compatibility 'generative': needs the observation shape (obs_shape)")
        return cls(hidden_size, obs_shape, decoder_hidden)

    def __init__(self, hidden_size: int, obs_shape: tuple[int, ...], decoder_hidden: tuple[int, ...] = (64, 64),
                 min_variance: float = 1e-6):
        super().__init__()
        self.decoder = GaussianDecoder(obs_shape, hidden_size, decoder_hidden, min_variance=min_variance)

    def log_compatibility(self, hidden: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """log p(obs | h) for hidden ``[B, K, H]`` and the raw observation ``obs [B, *obs_shape]``."""
        return self.decoder.log_likelihood(hidden, obs)

    def forward(self, belief: ParticleBelief, hidden: torch.Tensor, x: torch.Tensor | None = None,
                obs: torch.Tensor | None = None, projected: torch.Tensor | None = None) -> ParticleBelief:
        """Reweight: log w_t = normalise(log w_{t-1} + log p(o_t | h_t))."""
        if obs is None:
            raise ValueError("obs: the generative observation model needs the raw observation, got None")
        log_w = normalise_log_weights(belief.log_weights + self.log_compatibility(hidden, obs))
        return ParticleBelief(belief.particles, log_w)


def make_compatibility(kind: str, hidden_size: int, input_size: int, obs_shape: tuple[int, ...] | None = None,
                       decoder_hidden: tuple[int, ...] = (64, 64), hidden_units: int = 0,
                       form: str | None = None) -> ObservationUpdate:
    """The observation update registered as ``kind``: 'discriminative' (f_obs on ``x`` of the registered ``form``;
    None: 'mlp' with ``hidden_units`` > 0, else 'linear') or 'generative' (p(o | h))."""
    check_choice("compatibility", kind, COMPATIBILITIES, error=ValueError)
    return COMPATIBILITIES[kind].from_options(hidden_size, input_size, obs_shape, decoder_hidden, hidden_units, form)
