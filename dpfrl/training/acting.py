"""The one acting loop: a policy steps a vector env, its state passed in and returned.

Every vector env here follows gymnasium's NEXT_STEP autoreset: the step after a ``done`` returns the reset
observation of the next episode, and the policy restarts its belief on it. :class:`ActorState` carries what
the next policy step needs: the policy's recurrent state, the last observations, which envs start an episode
with them, and which finished on the last step.

- :func:`act`: one policy step (reset beliefs at episode starts, update the core, sample an action);
- :func:`observe`: the env's answer, with the autoreset bookkeeping;
- :class:`EnvLoop`: the two around ``env.step`` for training's held-out envs, evaluation, visualisation and
  benchmarks; training's rollout collection (:mod:`dpfrl.training.collection`) calls :func:`act` and
  :func:`observe` itself, because it records the steps and may pipeline env groups.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch

from dpfrl.belief.noise import StepNoise
from dpfrl.models.actor_critic import ActorCritic, PolicyState, StepOutput
from dpfrl.models.state import cat_envs, select_envs, state_to_tensors, tensors_to_state
from dpfrl.perf.precision import Precision, resolve_precision

__all__ = ["ActorState", "EnvLoop", "Transition", "act", "as_tensor", "initial_actor_state", "model_precision", "observe"]


@dataclass
class ActorState:
    """The inputs of a policy's next step for a batch of envs (envs on axis 0 of every field)."""

    policy: PolicyState
    """The policy's recurrent state (belief and previous action)."""
    obs: torch.Tensor
    """The last observations, the inputs of the next step."""
    episode_start: torch.Tensor
    """[B] bool: ``obs`` is the first observation of an episode (the belief restarts on it)."""
    prev_done: torch.Tensor
    """[B] bool: the last env step ended an episode (so the next observation is a reset observation)."""

    def select(self, envs: slice | torch.Tensor) -> ActorState:
        return ActorState(select_envs(self.policy, envs), self.obs[envs], self.episode_start[envs], self.prev_done[envs])

    @staticmethod
    def cat(states: list[ActorState]) -> ActorState:
        """Join the states of consecutive env groups (the inverse of :meth:`select`)."""
        if len(states) == 1:
            return states[0]
        return ActorState(cat_envs([s.policy for s in states]),
                          *(torch.cat([getattr(s, name) for s in states]) for name in ("obs", "episode_start", "prev_done")))

    def to_tensors(self) -> dict[str, Any]:
        """Plain tensors for a checkpoint (loads with ``weights_only=True``)."""
        return {"obs": self.obs, "episode_start": self.episode_start, "prev_done": self.prev_done,
                "policy_state": state_to_tensors(self.policy)}

    @staticmethod
    def from_tensors(data: dict[str, Any], template: PolicyState, device: torch.device) -> ActorState:
        policy = tensors_to_state(template, {k: v.to(device) for k, v in data["policy_state"].items()})
        return ActorState(policy, *(data[k].to(device) for k in ("obs", "episode_start", "prev_done")))


def as_tensor(x: Any, device: torch.device, dtype: torch.dtype | None = None) -> torch.Tensor:
    """An env's numpy output as a tensor on ``device``."""
    return torch.as_tensor(np.asarray(x), device=device, dtype=dtype)


def model_precision(precision: str, model: ActorCritic, device: torch.device) -> Precision:
    """The explicit :class:`~dpfrl.perf.precision.Precision` that ``precision`` (a ``TrainConfig.precision``)
    gives ``model`` on ``device`` (``auto`` looks for an image encoder); ConfigError when the device cannot run it."""
    image_model = any(isinstance(m, torch.nn.Conv2d) for m in model.modules())
    return Precision(resolve_precision(precision, device, image_model), device)


def initial_actor_state(model: ActorCritic, obs: torch.Tensor) -> ActorState:
    """Fresh beliefs for every env; every env starts an episode with ``obs`` (the reset observations)."""
    n = obs.shape[0]
    return ActorState(model.initial_state(n), obs, torch.ones(n, dtype=torch.bool, device=obs.device),
                      torch.zeros(n, dtype=torch.bool, device=obs.device))


def act(model: ActorCritic, state: ActorState, noise: StepNoise | None, generator: torch.Generator | None,
        deterministic: bool = False, exploration: torch.Tensor | None = None) -> tuple[StepOutput, torch.Tensor, ActorState]:
    """One policy step: ``(output, action, state)``; the returned state holds the action as the previous action.

    The step runs under the caller's grad mode (training keeps its graph); the action is sampled without one
    (``exploration``: held gSDE noise matrices, :meth:`~dpfrl.models.actor_critic.ActorCritic.draw_exploration`).
    """
    out = model.step(state.policy, state.obs, state.episode_start, noise)
    with torch.no_grad():
        action = model.sample(out.dist, deterministic, generator, exploration)
    return out, action, dataclasses.replace(state, policy=model.with_action(out.state, action))


def observe(state: ActorState, obs: torch.Tensor, done: torch.Tensor) -> ActorState:
    """The env's answer to the last actions (NEXT_STEP autoreset): an env done on the previous step now
    returned its reset observation, so the next step starts its new episode."""
    return ActorState(state.policy, obs, state.prev_done, done)


class Transition(NamedTuple):
    """One step of :class:`EnvLoop`: the policy's output and action, and the env's answer."""

    out: StepOutput
    action: torch.Tensor
    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    info: dict[str, Any]


class EnvLoop:
    """A policy playing a vector env; ``state`` is the actor state of the next step (read and replaced freely).

    Each :meth:`step` draws the belief noise and samples actions from ``generator``, so equal seeds give equal
    episodes. No gradients are recorded.
    """

    def __init__(self, model: ActorCritic, env: gym.vector.VectorEnv, generator: torch.Generator,
                 device: torch.device, deterministic: bool = False, precision: Precision | None = None):
        self.model, self.env, self.generator, self.device = model, env, generator, device
        self.deterministic = deterministic
        self.precision = precision or Precision("fp32", device)
        self.num_envs = env.num_envs
        self.state: ActorState | None = None

    def reset(self, seed: int | None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the env (seeded) and start fresh beliefs; returns the env's reset output."""
        obs, info = self.env.reset(seed=seed)
        self.state = initial_actor_state(self.model, as_tensor(obs, self.device))
        return obs, info

    @torch.no_grad()
    def step(self) -> Transition:
        assert self.state is not None, "reset() comes first"
        noise = self.model.draw_noise(self.num_envs, self.generator)
        with self.precision.autocast():
            out, action, state = act(self.model, self.state, noise, self.generator, self.deterministic)
        obs, reward, terminated, truncated, info = self.env.step(self.model.env_action(action))
        self.state = observe(state, as_tensor(obs, self.device), as_tensor(terminated | truncated, self.device))
        return Transition(out, action, obs, reward, terminated, truncated, info)
