"""The actor-critic policy: encoders -> memory core (DPFRL belief, GRU or none) -> actor and critic heads.

Acting follows the familiar recurrent contract ``act(obs, state, episode_start) -> (action, state)``.
Training re-runs stored sequences with :meth:`ActorCritic.evaluate_sequence`, which computes what T calls of
the per-step function compute, so a recomputation with the stored noise reproduces the acting policy: the
encoders and heads run once over all T x B steps, the memory core's ``unroll`` runs the recurrence (one fused
kernel for the GRU and LSTM cores), and the distributions skip argument validation. Only a policy whose encoder
BatchNorm normalises each step's batch on its own runs the steps one by one.

Observations: any space :mod:`dpfrl.envs.spaces` supports; a non-Box space is seen as its flat
:class:`~dpfrl.envs.spaces.LayoutBox` (observations flattened by its layout). Actions: Discrete (Categorical),
MultiDiscrete (a product of Categoricals), MultiBinary (independent Bernoullis) and 1-D Box (Normal, or gSDE),
each through its :mod:`~dpfrl.models.action_heads` head. Discrete and MultiDiscrete actions are held as indices
from 0; :meth:`ActorCritic.env_action` adds the space's ``start``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from dpfrl.belief.noise import StepNoise
from dpfrl.envs.spaces import LayoutBox, flat_observation_space, observation_shape
from dpfrl.models.action_heads import make_action_head
from dpfrl.models.config import ModelConfig
from dpfrl.models.cores import CoreInputs, GRUCore, get_core
from dpfrl.networks.encoders import ActionEncoder, make_obs_encoder
from dpfrl.networks.init import authors_init
from dpfrl.networks.running_norm import RunningNorm

__all__ = ["ActorCritic", "ModelConfig", "PolicyState", "StepOutput"]


class PolicyState(NamedTuple):
    """Per-env recurrent state: the core's state, the previous action as the encoder reads it, and the
    critic's own memory (``[B, H]``; None when the critic reads the shared core)."""

    core: Any
    prev_action: torch.Tensor
    critic: torch.Tensor | None = None


class StepOutput(NamedTuple):
    state: PolicyState  # state after the core update, prev_action not yet replaced
    dist: torch.distributions.Distribution
    value: torch.Tensor
    ess: torch.Tensor
    encoding_loss: torch.Tensor | None = None  # [B] model-learning loss of the step (DVRL), else None
    diagnostics: dict[str, torch.Tensor] | None = None  # particle cores' belief diagnostics {name: [B]}, detached
    aux: dict[str, torch.Tensor] | None = None  # the core's tensors for an auxiliary loss (CoreOutput.aux), attached


class ActorCritic(nn.Module):
    """Encoders, memory core and heads; Discrete, MultiDiscrete, MultiBinary or 1-D Box actions."""

    def __init__(self, obs_space: gym.Space, action_space: gym.Space, config: ModelConfig):
        super().__init__()
        obs_space = flat_observation_space(obs_space)
        self.config, self.obs_space, self.action_space = config, obs_space, action_space
        self.obs_norm = RunningNorm(obs_space.shape) if config.normalize_obs and _normalizable(obs_space) else None
        self.obs_encoder = make_obs_encoder(obs_space, config.obs_hidden, config.image_size, config.encoder_batchnorm)
        self.action_encoder = ActionEncoder(action_space, config.action_encoding, config.encoder_batchnorm)
        obs_size, act_size = int(self.obs_encoder.output_size), config.action_encoding  # type: ignore[arg-type]
        obs_shape, decoder_hidden = observation_shape(obs_space), tuple(reversed(config.obs_hidden))
        self.core = get_core(config.kind).from_config(config, CoreInputs(obs_size, act_size, obs_shape, decoder_hidden))
        self.head = make_action_head(action_space, config)
        self.gaussian = self.head.continuous
        hidden = config.head_hidden or config.hidden_size
        self.actor = _head(self.core.feature_size, hidden, self.head.out_size, gain=0.01)
        self.critic_memory = CriticMemory(obs_space, action_space, config) if config.critic_core == "gru" else None
        critic_in = self.critic_memory.feature_size if self.critic_memory is not None else self.core.feature_size
        self.critic = _head(critic_in, hidden, 1, gain=1.0)
        log_std_shape = self.head.log_std_shape(hidden)
        if log_std_shape is not None:
            self.log_std = nn.Parameter(torch.full(log_std_shape, float(config.log_std_init)))
        if config.init == "authors":
            authors_init(self)
            if self.gaussian:  # the Gaussian mean layer
                with torch.no_grad():
                    self.actor[-1].weight.mul_(0.01)  # type: ignore[operator]  # a Linear's weight

    # ----- state -----
    def initial_state(self, num_envs: int) -> PolicyState:
        prev = torch.zeros(num_envs, self.action_encoder.input_size, device=self._device, dtype=self._dtype)
        critic = self.critic_memory.core.initial_state(num_envs) if self.critic_memory is not None else None
        return PolicyState(self.core.initial_state(num_envs), prev, critic)

    def reset_state(self, state: PolicyState, episode_start: torch.Tensor) -> PolicyState:
        """Initial belief, critic memory and a zero previous action for the envs whose episode starts (on a CPU,
        ``state`` itself when none does: the reset would multiply by one)."""
        mask = episode_start.to(device=self._device, dtype=torch.bool)
        if mask.device.type == "cpu" and not bool(mask.any()):
            return state
        prev = state.prev_action * (~mask).to(state.prev_action.dtype)[:, None]
        critic = self.critic_memory.core.reset(state.critic, mask) if self.critic_memory is not None else None  # type: ignore[arg-type]
        return PolicyState(self.core.reset(state.core, mask), prev, critic)

    def draw_noise(self, num_envs: int, generator: torch.Generator | None) -> StepNoise | None:
        return self.core.draw_noise(num_envs, self.log_std_ref, generator)

    # ----- one step -----
    def step(self, state: PolicyState, obs: torch.Tensor, episode_start: torch.Tensor, noise=None) -> StepOutput:
        """Reset at episode starts, update the core with o_t and a_{t-1}, and evaluate the heads."""
        state = self.reset_state(state, episode_start)
        if self.obs_norm is not None:
            obs = self.obs_norm(obs)
        obs_code = self.obs_encoder(obs)
        act_code = self.action_encoder(state.prev_action)
        core = self.core.step(state.core, obs_code, act_code, noise, obs)
        critic_state = None
        if self.critic_memory is not None:
            critic_state = self.critic_memory(state.critic, obs, state.prev_action)
            critic_input = critic_state
        else:
            critic_input = core.features.detach() if self.config.critic_gradient == "head" else core.features
        return StepOutput(PolicyState(core.state, state.prev_action, critic_state), self._dist(core.features),
                          self.critic(critic_input).squeeze(-1).float(), core.ess, core.encoding_loss, core.diagnostics,
                          core.aux)

    def critic_parameters(self) -> list[nn.Parameter]:
        """The parameters only the critic uses: its head, and its own memory with ``critic_core='gru'``."""
        memory = list(self.critic_memory.parameters()) if self.critic_memory is not None else []
        return [*self.critic.parameters(), *memory]

    def update_obs_norm(self, obs: torch.Tensor) -> None:
        """Fold observations ``[..., *obs_shape]`` into the running normaliser (no-op without one)."""
        if self.obs_norm is not None:
            self.obs_norm.update(obs)

    def with_action(self, state: PolicyState, action: torch.Tensor) -> PolicyState:
        return state._replace(prev_action=self.action_encoder.as_vector(action))

    def sample(self, dist, deterministic: bool, generator: torch.Generator | None = None,
               exploration: torch.Tensor | None = None) -> torch.Tensor:
        """Actions from ``dist`` (the mode when ``deterministic``); ``exploration``: the noise matrices of
        :meth:`draw_exploration` (gSDE), else the head draws fresh noise from ``generator``."""
        return self.head.sample(dist, deterministic, generator, exploration)

    def draw_exploration(self, num_envs: int, generator: torch.Generator | None) -> torch.Tensor | None:
        """Exploration noise that training holds across steps (gSDE's matrices ``[B, latent, actions]``), else None."""
        return self.head.draw_exploration(num_envs, self.actor[0].out_features, generator, self._device)  # type: ignore[arg-type]

    def env_action(self, action: torch.Tensor) -> np.ndarray:
        """The action as the env takes it (numpy; Discrete and MultiDiscrete indices shifted by the space's
        start, MultiBinary as int8, continuous actions mapped from [-1, 1] if scaling)."""
        return self.head.env_action(action)

    def log_prob(self, dist, action: torch.Tensor) -> torch.Tensor:
        return self.head.log_prob(dist, action)

    def entropy(self, dist) -> torch.Tensor:
        return self.head.entropy(dist)

    @torch.no_grad()
    def act(self, obs, state: PolicyState | None, episode_start, deterministic: bool = False,
            generator: torch.Generator | None = None) -> tuple[np.ndarray, PolicyState]:
        """Acting outside training: ``act(obs, state, episode_start) -> (action, state)``.

        ``state=None`` starts from the initial state; ``episode_start [B]`` marks envs whose episode
        begins with this observation. Dict / Tuple observations may come raw (batched); they are flattened
        by the space's layout.
        """
        if isinstance(self.obs_space, LayoutBox) and isinstance(obs, (dict, tuple)):
            obs = self.obs_space.layout.flatten(obs)
        obs_t = torch.as_tensor(np.asarray(obs), device=self._device)
        if state is None:
            state = self.initial_state(obs_t.shape[0])
        start = torch.as_tensor(np.asarray(episode_start), device=self._device)
        out = self.step(state, obs_t, start, self.draw_noise(obs_t.shape[0], generator))
        action = self.sample(out.dist, deterministic, generator)
        return action.cpu().numpy(), self.with_action(out.state, action)

    # ----- sequences -----
    def evaluate_sequence(self, state: PolicyState, obs, actions, episode_starts, noise=None) -> dict[str, Any]:
        """Re-run T steps from ``state``: log-probs, entropies, values, ESS ``[T, B]`` (plus the encoding
        loss when the core has one, and the core's auxiliary tensors ``[T, B, ...]``) and the final state. Equal
        to T calls of :meth:`step` up to float rounding (module docstring)."""
        if self.config.encoder_batchnorm != "none":  # batch statistics per step: the steps one by one
            return self.evaluate_steps(state, obs, actions, episode_starts, noise)
        t_len, b = obs.shape[:2]
        starts = episode_starts.to(device=self._device, dtype=torch.bool)
        flat_actions = actions.flatten(0, 1)
        taken = self.action_encoder.as_vector(flat_actions).unflatten(0, (t_len, b))
        prev = torch.cat([state.prev_action[None], taken[:-1]]) * (~starts)[..., None].to(taken.dtype)
        flat_obs = obs.flatten(0, 1)
        if self.obs_norm is not None:
            flat_obs = self.obs_norm(flat_obs)
        flat_prev = prev.flatten(0, 1)
        obs_code = self.obs_encoder(flat_obs).unflatten(0, (t_len, b))
        act_code = self.action_encoder(flat_prev).unflatten(0, (t_len, b))
        core = self.core.unroll(state.core, obs_code, act_code, starts, noise, flat_obs.unflatten(0, (t_len, b)))
        features = core.features.flatten(0, 1)
        critic_state = None
        if self.critic_memory is not None:
            assert state.critic is not None  # a policy with a critic memory always carries its state
            critic_state, critic_features = self.critic_memory.unroll(state.critic, flat_obs, flat_prev, starts)
            critic_input = critic_features.flatten(0, 1)
        else:
            critic_input = features.detach() if self.config.critic_gradient == "head" else features
        dist = self._dist(features, validate=False)
        result: dict[str, Any] = {
            "log_prob": self.log_prob(dist, flat_actions).unflatten(0, (t_len, b)),
            "entropy": self.entropy(dist).unflatten(0, (t_len, b)),
            "value": self.critic(critic_input).squeeze(-1).float().unflatten(0, (t_len, b)),
            "ess": core.ess,
        }
        if core.encoding_loss is not None:
            result["encoding_loss"] = core.encoding_loss
        result.update(core.aux or {})  # the contrastive loss's fobs_* tensors
        result["state"] = PolicyState(core.state, taken[-1], critic_state)
        return result

    def evaluate_steps(self, state: PolicyState, obs, actions, episode_starts, noise=None) -> dict[str, Any]:
        """:meth:`evaluate_sequence` as T calls of :meth:`step` (the reference it is tested against)."""
        out_seq: dict[str, list[torch.Tensor]] = {"log_prob": [], "entropy": [], "value": [], "ess": []}
        for t in range(obs.shape[0]):
            out = self.step(state, obs[t], episode_starts[t], noise.at(t) if noise is not None else None)
            record_step(out_seq, self, out, actions[t])
            state = self.with_action(out.state, actions[t])
        result: dict[str, Any] = {k: torch.stack(v) for k, v in out_seq.items()}
        result["state"] = state
        return result

    # ----- internals -----
    def _dist(self, features: torch.Tensor, validate: bool | None = None):
        """The action distribution of ``features``; ``validate=False`` skips torch's argument checks (the
        update's hot path, whose loss is checked for NaN/inf anyway)."""
        *trunk, last = self.actor  # (slicing an nn.Sequential would build a new module per call)
        latent = features
        for layer in trunk:
            latent = layer(latent)
        out = last(latent).float()  # fp32 logits / means under autocast
        return self.head.dist(out, latent, getattr(self, "log_std", None), validate)

    @property
    def log_std_ref(self) -> torch.Tensor:
        return self.critic[-1].weight  # type: ignore[return-value]  # a Linear's weight

    @property
    def _device(self) -> torch.device:
        return self.critic[-1].weight.device  # type: ignore[return-value]

    @property
    def _dtype(self) -> torch.dtype:
        return self.critic[-1].weight.dtype  # type: ignore[return-value]


class CriticMemory(nn.Module):
    """The critic's own memory (``model.critic_core='gru'``): observation and action encoders and a GRU core,
    sharing no parameter with the policy's. ``forward(h, obs, prev_action) -> h'`` (obs already normalised)."""

    def __init__(self, obs_space: gym.Space, action_space: gym.Space, config: ModelConfig):
        super().__init__()
        self.obs_encoder = make_obs_encoder(obs_space, config.obs_hidden, config.image_size, config.encoder_batchnorm)
        self.action_encoder = ActionEncoder(action_space, config.action_encoding, config.encoder_batchnorm)
        self.core = GRUCore(config.hidden_size, self.obs_encoder.output_size, config.action_encoding)  # type: ignore[arg-type]
        self.feature_size = self.core.feature_size

    def forward(self, state: torch.Tensor, obs: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        code = self.obs_encoder(obs), self.action_encoder(prev_action)
        return self.core.step(state, *code, None).state

    def unroll(self, state: torch.Tensor, flat_obs: torch.Tensor, flat_prev_action: torch.Tensor,
               episode_starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """T steps at once (``flat_obs [T*B, ...]``, ``flat_prev_action [T*B, A]`` already zeroed at episode
        starts): the final state and every step's state ``[T, B, H]``."""
        t_len, b = episode_starts.shape
        code = (self.obs_encoder(flat_obs).unflatten(0, (t_len, b)),
                self.action_encoder(flat_prev_action).unflatten(0, (t_len, b)))
        out = self.core.unroll(state, *code, episode_starts)
        return out.state, out.features


def record_step(out_seq: dict[str, list[torch.Tensor]], model: ActorCritic, out: StepOutput, action) -> None:
    """Append one step's loss inputs (log-prob of ``action``, entropy, value, ESS, encoding loss)."""
    out_seq.setdefault("log_prob", []).append(model.log_prob(out.dist, action))
    out_seq.setdefault("entropy", []).append(model.entropy(out.dist))
    out_seq.setdefault("value", []).append(out.value)
    out_seq.setdefault("ess", []).append(out.ess)
    if out.encoding_loss is not None:
        out_seq.setdefault("encoding_loss", []).append(out.encoding_loss)
    for key, value in (out.aux or {}).items():  # the contrastive loss's fobs_* tensors
        out_seq.setdefault(key, []).append(value)


def _normalizable(space: gym.Space) -> bool:
    return (isinstance(space, gym.spaces.Box) and len(space.shape) == 1 and np.issubdtype(space.dtype, np.floating)
            and type(space) is gym.spaces.Box)


def _head(in_size: int, hidden: int, out: int, gain: float) -> nn.Sequential:
    last = nn.Linear(hidden, out)
    nn.init.orthogonal_(last.weight, gain=gain)
    nn.init.zeros_(last.bias)
    return nn.Sequential(nn.Linear(in_size, hidden), nn.ReLU(), last)
