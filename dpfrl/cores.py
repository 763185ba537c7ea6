"""Memory cores: what turns encoded observations and actions into policy features, with explicit state.

A core has ``initial_state(B)``, ``reset(state, mask)``, ``draw_noise(B, like, generator)`` and
``step(state, obs_code, action_code, noise, obs) -> CoreOutput(state, features, ess, encoding_loss)``;
``obs`` is the raw observation (generative models score it), ``encoding_loss [B]`` is a model-learning
loss of the step (DVRL's negative ELBO term) or None. The cores are configurations of the same
policy: the DPFRL particle filter (state: ``ParticleBelief``), the GRU baseline (state: ``[B, H]``), a
memoryless feed-forward policy (state: an empty ``[B, 0]`` tensor) and DVRL (:mod:`dpfrl.dvrl`, state: a
``ParticleBelief`` of its deterministic states h).

``draw_noise`` returns the random numbers one step consumes, or None; every core that draws any returns a
:class:`~dpfrl.particle_filter.StepNoise` (``.at(t)``, ``.index_envs(idx)``), which is how rollouts and
checkpoints store noise.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import torch
from torch import nn

from dpfrl.belief import ParticleBelief, reset_belief
from dpfrl.particle_filter import BeliefConfig, ParticleFilter, StepNoise

__all__ = ["Core", "CoreOutput", "FeedForwardCore", "GRUCore", "ParticleCore", "cat_envs", "select_envs", "state_to_tensors",
           "tensors_to_state"]


class CoreOutput(NamedTuple):
    state: Any
    features: torch.Tensor
    ess: torch.Tensor
    encoding_loss: torch.Tensor | None = None


class Core(nn.Module):
    feature_size: int
    uses_action: bool = True

    def draw_noise(self, num_envs: int, like: torch.Tensor, generator: torch.Generator | None) -> StepNoise | None:
        return None


class ParticleCore(Core):
    """The DPFRL belief (paper Algorithm 1) as a policy core."""

    def __init__(self, config: BeliefConfig, obs_size: int, action_size: int,
                 obs_shape: tuple[int, ...] | None = None, decoder_hidden: tuple[int, ...] = (64, 64)):
        super().__init__()
        self.filter = ParticleFilter(config, obs_size, action_size, obs_shape=obs_shape, decoder_hidden=decoder_hidden)
        self.feature_size = self.filter.feature_size

    def initial_state(self, num_envs: int) -> ParticleBelief:
        return self.filter.initial_belief(num_envs)

    def reset(self, state: ParticleBelief, mask: torch.Tensor) -> ParticleBelief:
        return reset_belief(state, mask)

    def draw_noise(self, num_envs, like, generator):
        return self.filter.draw_noise(num_envs, like, generator)

    def step(self, state, obs_code, action_code, noise, obs=None) -> CoreOutput:
        belief, features = self.filter.step(state, obs_code, action_code, noise=noise, obs=obs)
        return CoreOutput(belief, features, belief.effective_sample_size())


class GRUCore(Core):
    """The GRU policy baseline: ``h_t = GRUCell([enc(o_t), enc(a_{t-1})], h_{t-1})``."""

    def __init__(self, hidden_size: int, obs_size: int, action_size: int):
        super().__init__()
        self.cell = nn.GRUCell(obs_size + action_size, hidden_size)
        self.hidden_size = self.feature_size = hidden_size

    def initial_state(self, num_envs: int) -> torch.Tensor:
        ref = self.cell.weight_ih
        return torch.zeros(num_envs, self.hidden_size, device=ref.device, dtype=ref.dtype)

    def reset(self, state: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return state * (~mask.to(torch.bool)).to(state.dtype)[:, None]

    def step(self, state, obs_code, action_code, noise, obs=None) -> CoreOutput:
        h = self.cell(torch.cat([obs_code, action_code], dim=-1), state)
        return CoreOutput(h, h, torch.ones(h.shape[0], device=h.device, dtype=h.dtype))


class FeedForwardCore(Core):
    """A memoryless policy: features are the current observation encoding only."""

    uses_action = False

    def __init__(self, obs_size: int):
        super().__init__()
        self.feature_size = obs_size
        self.register_buffer("_ref", torch.zeros(()))

    def initial_state(self, num_envs: int) -> torch.Tensor:
        return torch.zeros(num_envs, 0, device=self._ref.device, dtype=self._ref.dtype)

    def reset(self, state, mask):
        return state

    def step(self, state, obs_code, action_code, noise, obs=None) -> CoreOutput:
        return CoreOutput(state, obs_code, torch.ones(obs_code.shape[0], device=obs_code.device, dtype=obs_code.dtype))


def select_envs(state: Any, index) -> Any:
    """The state of a subset of envs (works for beliefs, tensors and namedtuples of them)."""
    if isinstance(state, ParticleBelief):
        return state.index_envs(index)
    if isinstance(state, torch.Tensor):
        return state[index]
    if isinstance(state, tuple):
        return type(state)(*(select_envs(s, index) for s in state))
    raise TypeError(f"unsupported state type {type(state)}")


def cat_envs(states: list[Any]) -> Any:
    """The states of consecutive env groups joined on the env axis (the inverse of :func:`select_envs`)."""
    first = states[0]
    if len(states) == 1:
        return first
    if isinstance(first, ParticleBelief):
        return ParticleBelief(torch.cat([s.particles for s in states]), torch.cat([s.log_weights for s in states]))
    if isinstance(first, torch.Tensor):
        return torch.cat(states)
    if isinstance(first, tuple):
        return type(first)(*(cat_envs(list(parts)) for parts in zip(*states, strict=True)))
    raise TypeError(f"unsupported state type {type(first)}")


def detach_state(state: Any) -> Any:
    if isinstance(state, ParticleBelief):
        return state.detach()
    if isinstance(state, torch.Tensor):
        return state.detach()
    return type(state)(*(detach_state(s) for s in state))


def state_to_tensors(state: Any) -> dict[str, torch.Tensor]:
    """Flatten a state into named tensors (checkpoints load with ``weights_only=True``)."""
    if isinstance(state, ParticleBelief):
        return {"particles": state.particles, "log_weights": state.log_weights}
    if isinstance(state, torch.Tensor):
        return {"tensor": state}
    out = {}
    for name, value in zip(state._fields, state, strict=True):
        out.update({f"{name}.{k}": v for k, v in state_to_tensors(value).items()})
    return out


def tensors_to_state(template: Any, tensors: dict[str, torch.Tensor]) -> Any:
    """Inverse of :func:`state_to_tensors`, shaped like ``template``."""
    if isinstance(template, ParticleBelief):
        return ParticleBelief(tensors["particles"], tensors["log_weights"])
    if isinstance(template, torch.Tensor):
        return tensors["tensor"]
    parts = []
    for name, value in zip(template._fields, template, strict=True):
        sub = {k[len(name) + 1 :]: v for k, v in tensors.items() if k.startswith(name + ".")}
        parts.append(tensors_to_state(value, sub))
    return type(template)(*parts)


def replace_hidden(config: BeliefConfig, hidden_size: int) -> BeliefConfig:
    return dataclasses.replace(config, hidden_size=hidden_size)
