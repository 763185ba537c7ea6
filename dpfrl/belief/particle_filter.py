"""The DPFRL belief update: one differentiable particle-filter step (paper Algorithm 1).

``ParticleFilter.step(belief, obs_code, action_code) -> (belief, features)`` runs, in the order of
Algorithm 1: transition update h_t^i ~ f_trans(h_{t-1}^i, [enc(o_t), enc(a_{t-1})]); observation update
w_t^i ∝ f_obs(h_t^i, enc(o_t)) w_{t-1}^i (in log space); soft-resampling; then the belief summary
(mean + MGF features by default). With ``compatibility="generative"`` (the DPFRL-generative ablation) the
observation update uses log p(o_t | h_t^i) of the raw observation ``obs`` instead of f_obs.

``unroll`` runs the same step over a sequence, resetting the belief of the envs whose episode starts at a
step *before* that step's update, so a step-by-step loop and one ``unroll`` call give identical results
given the same generator state.

``step_with_aux`` also returns the step's belief diagnostics (:func:`belief_diagnostics`), computed
from tensors the step has anyway (no extra forward pass), detached, one value per env ``[B]``:

* ``ess_before_resampling``: 1 / sum_i w_i^2 of the weights after the f_obs update, before soft-resampling;
* ``particle_spread``: the standard deviation of h across the K particles (after the transition, before
  resampling; population std, unweighted), averaged over the H units;
* ``transition_std``: the transition std sigma of the step (``softplus(.) + min_std``), averaged over K and H;
* ``logweight_spread``: the standard deviation across particles of the f_obs log-weight increments
  log f_obs(h_t^i, o_t) of the step (population std; a per-env constant does not change it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from dpfrl.belief.compatibility import COMPATIBILITIES, FOBS_FORMS, FOBS_MODELS, make_compatibility
from dpfrl.belief.filter_scan import filter_scan, scan_applies
from dpfrl.belief.noise import StepNoise
from dpfrl.belief.options import unused_in
from dpfrl.belief.particles import (
    ParticleBelief,
    check_alpha,
    draw_uniforms,
    effective_sample_size,
    initial_belief,
    reset_belief,
    soft_resample,
)
from dpfrl.belief.summary import SUMMARIES, BeliefSummary
from dpfrl.belief.transition import CELLS, make_transition
from dpfrl.checks import check_choice, check_int, check_number
from dpfrl.errors import ConfigError, NonFiniteValueError
from dpfrl.perf.compiled import BELIEF_COMPILE, compile_function, compile_refusal, compiler_missing

__all__ = ["DIAGNOSTICS", "BeliefConfig", "ParticleFilter", "belief_diagnostics", "unused_options"]

DIAGNOSTICS = ("ess_before_resampling", "particle_spread", "transition_std", "logweight_spread")
"""The names of the belief diagnostics every particle core reports per step (see the module docstring)."""


@torch.no_grad()
def belief_diagnostics(hidden: torch.Tensor, log_weights: torch.Tensor, log_increments: torch.Tensor,
                       std: torch.Tensor) -> dict[str, torch.Tensor]:
    """The belief diagnostics ``[B]`` of one step from the particles ``hidden [B, K, H]`` and normalised
    ``log_weights [B, K]`` before resampling, the observation update's log-weight increments ``[B, K]`` and the
    transition std ``[B, K, Z]``; all detached."""
    hidden = hidden.detach()
    centred = hidden - hidden.mean(dim=1, keepdim=True)  # written out: torch.std over K is ~20x slower on CPU
    return {
        "ess_before_resampling": effective_sample_size(log_weights.detach()),
        "particle_spread": centred.pow(2).mean(dim=1).sqrt().mean(-1),
        "transition_std": std.detach().flatten(1).mean(-1),
        "logweight_spread": log_increments.detach().std(dim=-1, correction=0),
    }


@dataclass(frozen=True)
class BeliefConfig:
    """Configuration of the particle-filter belief (defaults: the paper's Atari settings)."""

    hidden_size: int = 256
    """H, the size of one latent particle h (paper: 128 Mountain Hike, 256 Atari/navigation)."""
    num_particles: int = 15
    """K, particles per env (paper: 30 Mountain Hike, 15 Atari/navigation; 1 is the DPFRL-P1 ablation)."""
    cell: str = "pfgru"
    """Transition cell: 'pfgru' (paper), 'pflstm' (PF-RNNs' LSTM counterpart) or 'pfgru-authors' (the authors'
    code's PF-GRU: std from the r-gated layer, BatchNorm over the particle slots with batch statistics, then
    ReLU; ``activation`` does not apply, ``min_std`` does; dpfrl.belief.transition.AuthorsPFGRUCell)."""
    activation: str = "tanh"
    """PF-GRU candidate activation: 'tanh' (paper's GRU) or 'relu' (the authors' code, here without its
    BatchNorm, so the candidate is unbounded)."""
    min_std: float = 1e-3
    """Added to the learned transition std, a noise floor (paper Sec. 3.1). It acts before the tanh, so a
    saturated cell can still collapse the particles."""
    resample: bool = True
    """Soft-resample at every step (paper and code do)."""
    alpha: float = 0.5
    """Soft-resampling trade-off: q = alpha*w + (1-alpha)/K (paper: 0.9 Mountain Hike, 0.5 Atari)."""
    fobs_input: str = "obs"
    """Input of f_obs besides h: 'obs' = enc(o_t) (paper) or 'obs_action' = [enc(o_t), enc(a)] (later code)."""
    fobs: str = "linear"
    """Form of the discriminative f_obs (dpfrl.belief.compatibility.FOBS_FORMS): 'linear' (paper; one layer on
    [h, enc(o)], whose weight ratios cannot depend on the observation), 'mlp' (one hidden ReLU layer of
    ``fobs_hidden`` units) or 'bilinear' (h^T W enc(o) plus the paper's linear terms). Beyond the paper."""
    fobs_hidden: int = 0
    """Hidden ReLU units of the 'mlp' f_obs. Setting it > 0 with fobs 'linear' selects 'mlp' (the option's
    meaning before ``fobs`` existed); 0 with 'linear' or 'bilinear'."""
    contrastive_coef: float = 0.0
    """Weight of the auxiliary InfoNCE loss on f_obs (dpfrl.belief.contrastive; 0 = paper, off). Needs the
    discriminative compatibility."""
    contrastive_detach_particles: bool = False
    """Stop the contrastive loss's gradient from reaching the particles and their prior weights (it then trains
    f_obs and the observation encoder only)."""
    compatibility: str = "discriminative"
    """Observation update: 'discriminative' f_obs (paper) or 'generative' log p(o | h) with a pixel-wise
    (feature-wise) Gaussian decoded from h (the DPFRL-generative ablation; trained by the RL loss only)."""
    summary: str = "mgf"
    """Belief summary: 'mgf' (mean + MGF, paper), 'mean' (DPFRL-mean), 'gru' (DPFRL-GRUmerge)."""
    num_mgf_features: int = 256
    """m, the number of learned MGF locations (authors' code: 256)."""
    mgf_activation: str = "exp"
    """'exp' (paper's MGF) or 'relu' (authors' generalised MGF)."""
    mgf_output: str = "log"
    """What the policy receives of M_j: 'log' (log M_j, overflow-free) or 'value' (M_j, clamped)."""
    mgf_batchnorm: bool = False
    """BatchNorm over MGF features before the ReLU (generalised MGF only)."""
    check_finite: bool = True
    """Raise ValueError on non-finite inputs to a belief step (costs one device sync per step)."""
    compile: str = "off"
    """Run each belief step compiled by ``torch.compile`` (dpfrl.perf.compiled): 'off' (eager), 'on' (a missing
    compiler is an error) or 'auto' (compiled where a compiler is found). The same function, rounded differently;
    the first steps of each shape pay the compile time. Beyond the paper."""
    compile_steps: int = 4
    """With ``compile``: belief steps per compiled graph in an update's re-run of a stored sequence (their
    operators fuse across steps; a longer chunk costs more compile time). 1: one graph per step, as in acting."""
    native: str = "auto"
    """An update's re-run of a stored sequence: 'auto' runs all its steps in one call of the C loops
    (dpfrl.belief.filter_scan) where they cover the configuration (PF-GRU, the linear f_obs, CPU float tensors
    outside autocast, no contrastive loss, a C compiler at hand), ahead of ``compile``; 'off' keeps the step of
    ``compile``. The same function, rounded differently. Beyond the paper."""

    def __post_init__(self) -> None:
        for name in ("hidden_size", "num_particles", "num_mgf_features", "compile_steps"):
            check_int(f"model.belief.{name}", getattr(self, name), 1, error=ValueError)
        check_int("model.belief.fobs_hidden", self.fobs_hidden, 0, expected="an integer >= 0 (0: the paper's linear f_obs)",
                  error=ValueError)
        if self.fobs == "linear" and self.fobs_hidden > 0 and self.compatibility == "discriminative":
            object.__setattr__(self, "fobs", "mlp")  # fobs_hidden = N alone keeps its old meaning
        check_choice("model.belief.fobs", self.fobs, FOBS_FORMS, error=ValueError)
        if self.fobs == "mlp" and self.fobs_hidden < 1:
            raise ValueError("model.belief.fobs='mlp': needs model.belief.fobs_hidden >= 1 hidden units, got 0")
        if self.fobs == "bilinear" and self.fobs_hidden:
            raise ValueError(f"model.belief.fobs_hidden={self.fobs_hidden}: applies to fobs 'mlp' only, not 'bilinear'; "
                             "drop it or set model.belief.fobs=mlp")
        coef = self.contrastive_coef
        check_number("model.belief.contrastive_coef", coef, lambda v: v >= 0,
                     expected="a finite number >= 0 (0: off, the paper)", error=ValueError)
        if self.compatibility != "discriminative":
            if self.fobs != "linear":
                raise ValueError(f"model.belief.fobs={self.fobs!r}: applies to compatibility 'discriminative' only, not "
                                 f"{self.compatibility!r}; drop one of the two")
            if coef > 0:
                raise ValueError(f"model.belief.contrastive_coef={coef!r}: the contrastive loss trains a discriminative "
                                 f"f_obs (models {', '.join(FOBS_MODELS)}), not compatibility "
                                 f"{self.compatibility!r}")
        if not (isinstance(self.min_std, (int, float)) and math.isfinite(self.min_std) and self.min_std >= 0):
            raise ValueError(f"model.belief.min_std: expected a finite number >= 0, got {self.min_std!r}")
        check_alpha(self.alpha)
        choices = {"cell": CELLS, "activation": ("tanh", "relu"), "fobs_input": ("obs", "obs_action"),
                   "summary": SUMMARIES, "mgf_activation": ("exp", "relu"), "mgf_output": ("log", "value"),
                   "compatibility": COMPATIBILITIES, "compile": BELIEF_COMPILE, "native": ("auto", "off")}
        for name, allowed in choices.items():
            check_choice(f"model.belief.{name}", getattr(self, name), allowed, error=ValueError)
        if self.compile == "on" and compiler_missing("cpu") and compiler_missing("cuda"):
            raise ValueError(compile_refusal("cpu"))
        if self.cell == "pflstm" and self.activation != "tanh":
            raise ValueError(f"activation: PF-LSTM uses tanh only, got {self.activation!r}")


def unused_options(config: BeliefConfig) -> dict[str, str]:
    """The ``BeliefConfig`` fields that ``config`` does not use, each with its reason (one short clause): what the
    picked summary, compatibility and cell (and their own choices) declare they leave unread, and alpha without
    resampling (dpfrl.belief.options)."""
    out = unused_in(SUMMARIES, config.summary, config)
    if not config.resample:
        out["alpha"] = "alpha applies with resample=true only"
    out.update(unused_in(COMPATIBILITIES, config.compatibility, config))
    out.update(unused_in(CELLS, config.cell, config))
    return out


class ParticleFilter(nn.Module):
    """f_trans + f_obs + soft-resampling + summary, batched over envs and particles.

    ``obs_shape`` (the raw observation's shape) and ``decoder_hidden`` (the vector decoder's layers) are used
    by the generative observation model only.
    """

    def __init__(self, config: BeliefConfig, obs_size: int, action_size: int,
                 obs_shape: tuple[int, ...] | None = None, decoder_hidden: tuple[int, ...] = (64, 64)):
        super().__init__()
        self.config = config
        self.obs_size, self.action_size = obs_size, action_size
        self.transition = make_transition(
            config.cell, obs_size + action_size, config.hidden_size, config.min_std, config.activation,
            num_particles=config.num_particles,
        )
        fobs_size = obs_size + (action_size if config.fobs_input == "obs_action" else 0)
        self.compatibility = make_compatibility(config.compatibility, config.hidden_size, fobs_size,
                                                obs_shape=obs_shape, decoder_hidden=decoder_hidden,
                                                hidden_units=config.fobs_hidden, form=config.fobs)
        self.summary = BeliefSummary(
            config.summary,
            config.hidden_size,
            num_features=config.num_mgf_features,
            mgf_activation=config.mgf_activation,
            mgf_output=config.mgf_output,
            mgf_batchnorm=config.mgf_batchnorm,
        )

    @property
    def feature_size(self) -> int:
        return self.summary.output_size

    @property
    def state_size(self) -> int:
        return self.transition.state_size

    def initial_belief(self, num_envs: int, device=None, dtype: torch.dtype | None = None) -> ParticleBelief:
        ref = next(self.parameters())
        return initial_belief(
            num_envs, self.config.num_particles, self.state_size,
            device=device or ref.device, dtype=dtype or ref.dtype,
        )

    def draw_noise(self, num_envs: int, like: torch.Tensor, generator: torch.Generator | None = None) -> StepNoise:
        """Draw the noise of one step (transition first, then resampling uniforms)."""
        k, h = self.config.num_particles, self.transition.hidden_size
        eps = torch.randn(num_envs, k, h, generator=generator, device=like.device, dtype=like.dtype)
        return StepNoise(eps, draw_uniforms(num_envs, k, like, generator))

    def step(
        self,
        belief: ParticleBelief,
        obs_code: torch.Tensor,
        action_code: torch.Tensor,
        generator: torch.Generator | None = None,
        noise: StepNoise | None = None,
        obs: torch.Tensor | None = None,
    ) -> tuple[ParticleBelief, torch.Tensor]:
        """One update b_{t-1} -> b_t with ``obs_code [B, Do]`` and ``action_code [B, Da]``.

        Random numbers come from ``noise`` when given, else they are drawn from ``generator``. ``obs`` is the
        raw observation ``[B, *obs_shape]`` (needed by the generative observation model only).
        """
        belief, features, _, _ = self.step_with_aux(belief, obs_code, action_code, generator, noise, obs)
        return belief, features

    def step_with_aux(
        self,
        belief: ParticleBelief,
        obs_code: torch.Tensor,
        action_code: torch.Tensor,
        generator: torch.Generator | None = None,
        noise: StepNoise | None = None,
        obs: torch.Tensor | None = None,
    ) -> tuple[ParticleBelief, torch.Tensor, dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """:meth:`step` plus the step's belief diagnostics (module docstring, ``{name: [B]}``, detached) and what
        the contrastive loss (dpfrl.belief.contrastive) reads of the
        step, attached to the graph: ``fobs_particles [B, K, H]`` (h after the transition), ``fobs_prior [B, K]``
        (the log-weights before the f_obs update) and ``fobs_input [B, D]`` (f_obs's x)."""
        self._check_inputs(belief, obs_code, action_code)
        if noise is None:
            noise = self.draw_noise(belief.num_envs, belief.particles, generator)
        x = torch.cat([obs_code, action_code], dim=-1)
        compiled = self._compiled_update(x.device)
        projected = None
        if compiled is not None:  # the deferred-gradient layers run outside the compiled graph
            projected = (self.transition.project(x), self.compatibility.project(self._fobs_input(x, obs_code)))
        update = compiled or self._update
        belief, features, diagnostics, aux = update(belief, x, obs_code, noise, obs, projected, True)
        assert diagnostics is not None
        return belief, features, diagnostics, aux

    def _compiled_update(self, device: torch.device):
        """:meth:`_update` compiled, when ``config.compile`` asks for it and a compiler is found (built at the
        first step); None for the eager step."""
        if self.config.compile == "off":
            return None
        if "_compiled" not in self.__dict__:
            missing = compiler_missing(device)
            if missing is not None and self.config.compile == "on":
                raise ConfigError(compile_refusal(device))
            self.__dict__["_compiled"] = None if missing is not None else compile_function(self._update)
        return self.__dict__["_compiled"]

    def _compiled_chunk(self, device: torch.device):
        """:meth:`_chunk` compiled, when ``config.compile`` asks for it, a compiler is found and
        ``config.compile_steps > 1`` (built at the first call)."""
        if self.config.compile_steps == 1 or self._compiled_update(device) is None:
            return None
        if "_compiled_chunk_fn" not in self.__dict__:
            self.__dict__["_compiled_chunk_fn"] = compile_function(self._chunk)
        return self.__dict__["_compiled_chunk_fn"]

    def _chunk(self, belief: ParticleBelief, xs, obs_steps, noises, obs, projected, starts, summarize: bool):
        """Consecutive steps of :meth:`sequence` (each after its episode resets, a no-op where none starts):
        the last belief and, per step, ``(particles, log_weights, features or None, aux)``."""
        outs = []
        for t in range(len(xs)):
            belief = reset_belief(belief, starts[t])
            belief, feat, _, aux = self._update(belief, xs[t], obs_steps[t], noises[t], obs[t], projected[t], False,
                                                summarize)
            outs.append((belief.particles, belief.log_weights, feat, aux))
        return belief, outs

    def _fobs_input(self, x: torch.Tensor, obs_code: torch.Tensor) -> torch.Tensor:
        return x if self.config.fobs_input == "obs_action" else obs_code

    def _update(self, belief: ParticleBelief, x: torch.Tensor, obs_code: torch.Tensor, noise: StepNoise,
                obs: torch.Tensor | None, projected: tuple[torch.Tensor | None, torch.Tensor | None] | None,
                diagnose: bool, summarize: bool = True):
        """Algorithm 1's step on ``x = [obs_code, action_code]`` (``projected``: the transition's and the
        observation update's projections of their inputs, when computed ahead); the diagnostics only when
        ``diagnose``, the summary features only when ``summarize`` (None otherwise)."""
        trans_ahead, fobs_ahead = (None, None) if projected is None else projected
        ahead = {} if trans_ahead is None else {"projected": trans_ahead}
        particles, std = self.transition(belief.particles, x, noise=noise.transition, return_std=True, **ahead)
        fobs_x = self._fobs_input(x, obs_code)
        hidden = self.transition.hidden(particles)
        prior_log_weights = belief.log_weights
        fobs_kw = {} if fobs_ahead is None else {"projected": fobs_ahead}
        belief = self.compatibility(ParticleBelief(particles, prior_log_weights), hidden, fobs_x, obs, **fobs_kw)
        diagnostics = None
        if diagnose:
            diagnostics = belief_diagnostics(hidden, belief.log_weights, belief.log_weights - prior_log_weights, std)
        if self.config.resample:
            belief = soft_resample(belief, self.config.alpha, uniforms=noise.uniforms)
        features = self.summary(self.transition.hidden(belief.particles), belief.log_weights) if summarize else None
        aux = {"fobs_particles": hidden, "fobs_prior": prior_log_weights, "fobs_input": fobs_x}
        return belief, features, diagnostics, aux

    def sequence(self, belief: ParticleBelief, obs_codes: torch.Tensor, action_codes: torch.Tensor,
                 episode_starts: torch.Tensor, noise: StepNoise, obs: torch.Tensor | None = None,
                 aux: bool = False) -> tuple[ParticleBelief, torch.Tensor, torch.Tensor, dict[str, torch.Tensor] | None]:
        """T steps of stored ``noise`` for an update's re-run: ``(final belief, features [T, B, F], ESS [T, B],
        aux {name: [T, ...]} or None)``. Equal to T calls of :meth:`step_with_aux` after
        :func:`~dpfrl.belief.particles.reset_belief`, with the work an update does not need left out: the
        transition's input projection of all steps is one matmul, the inputs are checked once, no diagnostics
        are computed, and the summary (which the recursion does not read) runs once over all steps, unless it
        normalises by batch statistics (``mgf_batchnorm`` in training), which are per step. Where ``config.native``
        and :func:`~dpfrl.belief.filter_scan.scan_applies` allow, the steps run as one scan in C."""
        self._check_inputs(belief, obs_codes[0], action_codes[0])
        if self.config.check_finite:
            for name, value in (("obs_code", obs_codes), ("action_code", action_codes)):
                if not bool(torch.isfinite(value).all()):
                    raise NonFiniteValueError(f"{name}: expected finite values, got NaN or inf")
        x = torch.cat([obs_codes, action_codes], dim=-1)
        trans_ahead, fobs_ahead = self.transition.project(x), self.compatibility.project(self._fobs_input(x, obs_codes))
        per_step = self.summary.batch_statistics
        if self.config.native == "auto" and not (aux or per_step) and scan_applies(self.transition, self.compatibility, x):
            return self._scan(belief, trans_ahead, fobs_ahead, episode_starts, noise)
        features: list[torch.Tensor] = []
        log_weights: list[torch.Tensor] = []
        steps_aux: list[dict[str, torch.Tensor]] = []
        # unbind, not x[t]: the backward of T unbound views is one stack, of T selects T full-size zero tensors
        steps = x.shape[0]
        xs, obs_steps = x.unbind(0), obs_codes.unbind(0)
        projected_steps = list(zip(*(p.unbind(0) if p is not None else (None,) * steps
                                     for p in (trans_ahead, fobs_ahead)), strict=True))
        update = self._compiled_update(x.device) or self._update
        particles: list[torch.Tensor] = []
        chunk, size = self._compiled_chunk(x.device), self.config.compile_steps
        outs: list[tuple] = []  # per step: (particles, log_weights, features or None, aux)
        if chunk is not None:  # compile_steps steps per compiled call; a shorter last chunk is its own graph
            obs_list = obs.unbind(0) if obs is not None else (None,) * steps
            noises, starts = [noise.at(t) for t in range(steps)], episode_starts.unbind(0)
            for c in range(0, steps, size):
                part = slice(c, c + size)
                belief, chunk_outs = chunk(belief, xs[part], obs_steps[part], noises[part], obs_list[part],
                                           projected_steps[part], starts[part], per_step)
                outs.extend(chunk_outs)
        else:
            resets = episode_starts.any(dim=1).tolist()  # one sync: the steps at which some env starts an episode
            for t in range(steps):
                if resets[t]:
                    belief = reset_belief(belief, episode_starts[t])
                obs_t = obs[t] if obs is not None else None
                belief, feat, _, step_aux = update(belief, xs[t], obs_steps[t], noise.at(t), obs_t,
                                                   projected_steps[t], False, per_step)
                outs.append((belief.particles, belief.log_weights, feat, step_aux))
        for step_particles, step_log_weights, feat, step_aux in outs:
            if per_step:
                features.append(feat)
            else:
                particles.append(step_particles)
            log_weights.append(step_log_weights)
            steps_aux.append(step_aux)
        stacked = {k: torch.stack([a[k] for a in steps_aux]) for k in steps_aux[0]} if aux else None
        all_log_weights = torch.stack(log_weights)
        if per_step:
            all_features = torch.stack(features)
        else:
            all_features = self._summarise_steps(torch.stack(particles), all_log_weights)
        return belief, all_features, effective_sample_size(all_log_weights), stacked

    def _summarise_steps(self, particles: torch.Tensor, log_weights: torch.Tensor) -> torch.Tensor:
        """One summary over the T x B beliefs ``particles [T, B, K, S]``, ``log_weights [T, B, K]``: ``[T, B, F]``."""
        hidden = self.transition.hidden(particles.flatten(0, 1))
        return self.summary(hidden, log_weights.flatten(0, 1)).unflatten(0, log_weights.shape[:2])

    def _scan(self, belief: ParticleBelief, trans_ahead, fobs_ahead, episode_starts: torch.Tensor, noise: StepNoise):
        """:meth:`sequence` as one scan in C (dpfrl.belief.filter_scan), then one summary over all steps."""
        keep = (~episode_starts.to(torch.bool)).to(trans_ahead.dtype)
        all_particles, all_log_weights = filter_scan(
            self.transition, self.compatibility, trans_ahead, fobs_ahead, noise, keep,  # type: ignore[arg-type]
            belief.particles, belief.log_weights, self.config.resample, self.config.alpha)
        all_features = self._summarise_steps(all_particles, all_log_weights)
        last = ParticleBelief(all_particles[-1], all_log_weights[-1])
        return last, all_features, effective_sample_size(all_log_weights), None

    def unroll(
        self,
        belief: ParticleBelief,
        obs_codes: torch.Tensor,
        action_codes: torch.Tensor,
        episode_starts: torch.Tensor,
        generator: torch.Generator | None = None,
        noise: StepNoise | None = None,
        obs: torch.Tensor | None = None,
    ) -> tuple[ParticleBelief, torch.Tensor, torch.Tensor]:
        """Run T steps; returns (final belief, features [T,B,F], log-weights [T,B,K]).

        ``episode_starts [T, B]`` resets the belief of those envs before step t's update; ``noise`` is an
        optional stored ``StepNoise`` sequence ``[T, ...]`` to replay; ``obs [T, B, ...]`` the raw
        observations (generative observation model only).
        """
        if obs_codes.dim() != 3 or episode_starts.shape != obs_codes.shape[:2]:
            raise ValueError(
                f"episode_starts: expected shape [T, B] = {tuple(obs_codes.shape[:2])}, "
                f"got {tuple(episode_starts.shape)}"
            )
        features, log_weights = [], []
        for t in range(obs_codes.shape[0]):
            belief = reset_belief(belief, episode_starts[t])
            step_noise = noise.at(t) if noise is not None else None
            belief, feat = self.step(belief, obs_codes[t], action_codes[t], generator, step_noise,
                                     obs[t] if obs is not None else None)
            features.append(feat)
            log_weights.append(belief.log_weights)
        return belief, torch.stack(features), torch.stack(log_weights)

    def _check_inputs(self, belief: ParticleBelief, obs_code: torch.Tensor, action_code: torch.Tensor) -> None:
        b = belief.num_envs
        if obs_code.shape != (b, self.obs_size):
            raise ValueError(f"obs_code: expected shape [B, Do] = ({b}, {self.obs_size}), got {tuple(obs_code.shape)}")
        if action_code.shape != (b, self.action_size):
            raise ValueError(
                f"action_code: expected shape [B, Da] = ({b}, {self.action_size}), got {tuple(action_code.shape)}"
            )
        if belief.num_particles != self.config.num_particles or belief.particles.shape[2] != self.state_size:
            raise ValueError(
                f"belief: expected particles [B, K, S] with K = {self.config.num_particles}, S = {self.state_size}, "
                f"got {tuple(belief.particles.shape)}"
            )
        if self.config.check_finite:
            for name, value in (("obs_code", obs_code), ("action_code", action_code)):
                if not bool(torch.isfinite(value).all()):
                    raise NonFiniteValueError(f"{name}: expected finite values, got NaN or inf")
