"""DVRL (Igl et al. 2018) as a policy core: variational sequential Monte Carlo with a generative model.

Each particle holds a deterministic state h and a stochastic latent z. One step, for every env, with the
previous particles ``h_{t-1}^i`` and their normalised weights ``w_{t-1}^i`` (``ParticleBelief`` of h):

1. **Resampling** (``resample=True``): systematic resampling of the previous particles by their previous
   weights (:func:`dpfrl.belief.particles.systematic_resample`, not differentiable); the weights become uniform.
2. **Proposal** q(z_t | h_{t-1}, enc(o_t), enc(a_{t-1})): ``Linear - ReLU`` then a linear mean and a
   softplus **variance** (the code reads the softplus output as a variance); z_t is reparameterised,
   ``z = mean + sqrt(var) * eps`` with stored N(0, 1) noise ``eps``.
3. **Prior** p(z_t | h_{t-1}, enc(a_{t-1})): the same form.
4. **Deterministic update** ``h_t = GRUCell([enc(o_t), enc(z_t), enc(a_{t-1})], h_{t-1})`` with
   ``enc(z) = ReLU(Linear(z))`` (size H).
5. **Emission** p(o_t | z_t, h_{t-1}, a_{t-1}) from ``[enc(z_t), h_{t-1}, enc(a_{t-1})]``: images use the
   transposed-conv decoder and a pseudo-Bernoulli on pixels scaled to [0, 1]; vectors an MLP decoder with
   a Gaussian (learned mean, softplus variance); see :mod:`dpfrl.networks.decoders`.
6. **Weights** ``log w_t^i = log p(z_t^i) + log p(o_t | .) - log q(z_t^i)``. As in the authors' code the
   previous weights are *not* added: they entered through the resampling of step 1 (with
   ``resample=False`` they are dropped, again as the code).
7. **Encoding loss** per env ``-(logsumexp_i log w_t^i - log K)``, the step's term of the negative ELBO;
   the A2C/PPO losses add ``algo.encoding_loss_coef`` (0.1) times its mean.
8. **Belief summary**: a GRU over the particles of ``[h_t^i, enc(z_t^i), w_t^i]`` (2H + 1 -> H,
   :class:`dpfrl.belief.summary.BeliefSummary` ``gru``), normalised weights. The code swaps in a Linear layer at
   K = 1; here the GRU is used for every K.

Noise storage: a step consumes a ``StepNoise`` whose ``transition`` is the reparameterisation noise of z
``[B, K, Z]`` and whose ``uniforms`` ``[B, K]`` hold the systematic offset in column 0 (the other columns are
drawn and stored but unused), so rollouts, PPO minibatches and checkpoints handle it like DPFRL's noise and
a recomputation reproduces the acting step exactly.

Belief diagnostics (:func:`dpfrl.belief.particle_filter.belief_diagnostics`): ``ess_before_resampling`` is
the ESS of the new weights, which the next step resamples by (so it equals ``ess``); ``particle_spread`` is
over the new h; ``transition_std`` is the proposal's std sqrt(var) that z is drawn with; ``logweight_spread``
is over the new log-weights (the previous weights are not added, so they are the step's increments).

Deviations, all documented options or numerical guards: ``min_variance`` (default 1e-6) is added to every
softplus variance (0 gives the code exactly); weights use PyTorch's default init, not the code's
orthogonal init; no BatchNorm (the code's default too).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from dpfrl.belief.noise import StepNoise
from dpfrl.belief.particle_filter import belief_diagnostics
from dpfrl.belief.particles import (
    ParticleBelief,
    draw_uniforms,
    initial_belief,
    normalise_log_weights,
    reset_belief,
    systematic_resample,
)
from dpfrl.belief.summary import BeliefSummary
from dpfrl.models.config import DVRLConfig
from dpfrl.models.cores import Core, CoreInputs, CoreOutput, register_core
from dpfrl.networks.decoders import BernoulliDecoder, GaussianDecoder, gaussian_log_likelihood, is_image

__all__ = ["DVRLConfig", "DVRLCore", "GaussianLatent"]


class GaussianLatent(nn.Module):
    """A diagonal Gaussian over z from per-particle ``h [B, K, H]`` and a per-env input ``x [B, D]``:
    ``u = ReLU(W_h h + W_x x + b)``, mean ``= Linear(u)``, variance ``= softplus(Linear(u)) + min_variance``."""

    def __init__(self, hidden_size: int, input_size: int, z_size: int, min_variance: float = 0.0):
        super().__init__()
        self.h_proj = nn.Linear(hidden_size, hidden_size)
        self.x_proj = nn.Linear(input_size, hidden_size, bias=False)  # shared over particles, computed once
        self.mean = nn.Linear(hidden_size, z_size)
        self.var = nn.Linear(hidden_size, z_size)
        self.min_variance = min_variance

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u = torch.relu(self.h_proj(h) + self.x_proj(x)[:, None, :])
        return self.mean(u), F.softplus(self.var(u)) + self.min_variance


@register_core("dvrl")
class DVRLCore(Core):
    """DVRL's belief update and particle summary (see the module docstring); state: ``ParticleBelief`` of h."""

    num_particles: int

    def __init__(self, config: DVRLConfig, hidden_size: int, obs_size: int, action_size: int,
                 obs_shape: tuple[int, ...], decoder_hidden: tuple[int, ...] = (64, 64)):
        super().__init__()
        self.config = config
        h, z = hidden_size, config.z_size or hidden_size
        self.hidden_size, self.z_size, self.num_particles = h, z, config.num_particles
        self.obs_size, self.action_size = obs_size, action_size
        self.proposal = GaussianLatent(h, obs_size + action_size, z, config.min_variance)
        self.prior = GaussianLatent(h, action_size, z, config.min_variance)
        self.z_encoder = nn.Linear(z, h)
        self.cell = nn.GRUCell(obs_size + h + action_size, h)
        emission_in = 2 * h + action_size
        if is_image(tuple(obs_shape)):  # obs_shape may be an ImageGoalShape: pass it on as it is
            self.emission: BernoulliDecoder | GaussianDecoder = BernoulliDecoder(tuple(obs_shape), emission_in)
        else:
            self.emission = GaussianDecoder(obs_shape, emission_in, decoder_hidden, config.min_variance)
        self.summary = BeliefSummary("gru", h, input_size=2 * h)
        self.feature_size = h

    belief_reason = "the belief options apply to the dpfrl models only; DVRL's own are model.dvrl.*"

    @classmethod
    def unused_options(cls, config) -> dict[str, str]:
        """Every belief option (DVRL has its own, ``model.dvrl.*``)."""
        return cls.unused_belief_options(config)

    @classmethod
    def from_config(cls, config, inputs: CoreInputs) -> DVRLCore:
        return cls(config.dvrl, config.hidden_size, inputs.obs_size, inputs.action_size, inputs.obs_shape,
                   inputs.decoder_hidden)

    def initial_state(self, num_envs: int) -> ParticleBelief:
        ref = self.cell.weight_ih
        return initial_belief(num_envs, self.num_particles, self.hidden_size, device=ref.device, dtype=ref.dtype)

    def reset(self, state: ParticleBelief, mask: torch.Tensor) -> ParticleBelief:
        return reset_belief(state, mask)

    def draw_noise(self, num_envs: int, like: torch.Tensor, generator: torch.Generator | None) -> StepNoise:
        """z's reparameterisation noise ``[B, K, Z]``, then the resampling uniforms ``[B, K]`` (column 0 used)."""
        eps = torch.randn(num_envs, self.num_particles, self.z_size, generator=generator, device=like.device,
                          dtype=like.dtype)
        return StepNoise(eps, draw_uniforms(num_envs, self.num_particles, like, generator))

    def step(self, state: ParticleBelief, obs_code: torch.Tensor, action_code: torch.Tensor,
             noise: StepNoise | None, obs: torch.Tensor | None = None) -> CoreOutput:
        if obs is None:
            raise ValueError("obs: DVRL's emission model scores the raw observation, got None")
        b, k, h = state.num_envs, self.num_particles, self.hidden_size
        if state.particles.shape != (b, k, h):
            raise ValueError(f"state: expected particles [B, K, H] with K = {k}, H = {h}, got {tuple(state.particles.shape)}")
        if noise is None:
            noise = self.draw_noise(b, state.particles, None)
        h_prev = state.particles
        if self.config.resample:
            ancestors = systematic_resample(state.log_weights, noise.uniforms[:, 0])
            h_prev = torch.gather(h_prev, 1, ancestors[:, :, None].expand(-1, -1, h))
        q_mean, q_var = self.proposal(h_prev, torch.cat([obs_code, action_code], dim=-1))
        z = q_mean + q_var.sqrt() * noise.transition
        p_mean, p_var = self.prior(h_prev, action_code)
        z_code = torch.relu(self.z_encoder(z))
        act = action_code[:, None, :].expand(b, k, -1)
        cell_in = torch.cat([obs_code[:, None, :].expand(b, k, -1), z_code, act], dim=-1)
        h_new = self.cell(cell_in.reshape(b * k, -1), h_prev.reshape(b * k, h)).reshape(b, k, h)
        log_obs = self.emission.log_likelihood(torch.cat([z_code, h_prev, act], dim=-1), obs)
        log_w = (gaussian_log_likelihood(z, p_mean, p_var, obs_ndim=1) + log_obs
                 - gaussian_log_likelihood(z, q_mean, q_var, obs_ndim=1))
        encoding_loss = -(torch.logsumexp(log_w, dim=-1) - math.log(k))
        belief = ParticleBelief(h_new, normalise_log_weights(log_w))
        features = self.summary(torch.cat([h_new, z_code], dim=-1), belief.log_weights)
        diagnostics = belief_diagnostics(h_new, belief.log_weights, log_w, q_var.sqrt())
        return CoreOutput(belief, features, belief.effective_sample_size(), encoding_loss, diagnostics)
