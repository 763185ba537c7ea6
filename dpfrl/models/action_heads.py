"""Action heads: one class per action-space kind, turning the actor's output into a distribution and actions.

An :class:`ActionHead` owns what depends on the action space alone: the size of the actor's output, the
distribution built from it, sampling (with a generator, or the mode), log-probabilities and entropies summed
over action components, and the conversion of an action into what the env takes. The policy's parameters stay
in the policy (:class:`~dpfrl.models.actor_critic.ActorCritic`); a head reads the actor's output, the actor's
last hidden layer (``latent``) and the policy's ``log_std`` parameter.

- Discrete: :class:`CategoricalHead`; MultiDiscrete: :class:`MultiCategoricalHead`; MultiBinary:
  :class:`BernoulliHead`; 1-D Box: :class:`GaussianHead` (a state-independent std, the paper's and the
  authors' code's continuous policy) or, with ``model.gsde``, :class:`StateDependentGaussianHead`.
- Generalised state-dependent exploration (gSDE, Raffin, Kober and Stulp 2022, as in Stable-Baselines3): the
  action is ``mean + latent @ W`` with a noise matrix ``W ~ N(0, exp(log_std)^2)`` of shape
  ``[latent, actions]`` per env, held for several steps (``model.gsde_sample_freq``), so exploration is
  smooth in time and varies with the state. Given the latent, the action is Gaussian with variance
  ``latent^2 @ exp(log_std)^2``; that distribution gives the log-probabilities and entropies, and sampling
  from it directly is gSDE with a fresh matrix at every step. The latent is detached for the noise, as in
  Stable-Baselines3's default (``learn_features=False``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch.distributions import Bernoulli, Categorical, Normal

from dpfrl.errors import ConfigError
from dpfrl.models.distributions import MultiCategorical
from dpfrl.networks.encoders import action_size

__all__ = ["ACTION_HEADS", "ActionHead", "BernoulliHead", "CategoricalHead", "GaussianHead", "MultiCategoricalHead",
           "StateDependentGaussianHead", "StateDependentNormal", "check_action_options", "make_action_head"]

GSDE_EPSILON = 1e-6
"""Added to the gSDE variance before its square root (Stable-Baselines3's value)."""


class ActionHead:
    """How the actor's output becomes actions, for one action-space kind (module docstring)."""

    continuous = False
    """Box actions (a Gaussian policy)."""

    def __init__(self, space: gym.Space):
        self.space = space
        self.out_size = action_size(space)
        """Size of the actor's output layer."""

    def log_std_shape(self, latent_size: int) -> tuple[int, ...] | None:
        """Shape of the policy's ``log_std`` parameter; None: the head has none."""
        return None

    def dist(self, out: torch.Tensor, latent: torch.Tensor, log_std: torch.Tensor | None,
             validate: bool | None = None) -> Any:
        """The distribution of the actor's output ``out [B, out_size]`` (fp32)."""
        raise NotImplementedError

    def sample(self, dist, deterministic: bool, generator: torch.Generator | None = None,
               exploration: torch.Tensor | None = None) -> torch.Tensor:
        """Actions ``[B, ...]`` from ``dist``: the mode when ``deterministic``, else drawn from ``generator``
        (``exploration``: gSDE's noise matrices, ignored by the other heads)."""
        raise NotImplementedError

    def log_prob(self, dist, action: torch.Tensor) -> torch.Tensor:
        """``[B]`` log-probability of ``action``, summed over action components."""
        return dist.log_prob(action)

    def entropy(self, dist) -> torch.Tensor:
        """``[B]`` entropy, summed over action components."""
        return dist.entropy()

    def env_action(self, action: torch.Tensor) -> np.ndarray:
        """The action as the env takes it (numpy)."""
        return action.cpu().numpy()

    def draw_exploration(self, num_envs: int, latent_size: int, generator: torch.Generator | None,
                         device: torch.device) -> torch.Tensor | None:
        """Exploration noise held across steps (gSDE's unit-variance matrices); None for the other heads."""
        return None


class CategoricalHead(ActionHead):
    """Discrete actions: a Categorical over ``n`` logits; actions are indices from 0 (the env adds ``start``)."""

    def __init__(self, space: gym.Space):
        super().__init__(space)
        self._start = int(space.start)  # type: ignore[attr-defined]  # Discrete

    def dist(self, out, latent, log_std, validate=None):
        return Categorical(logits=out, validate_args=validate)

    def sample(self, dist, deterministic, generator=None, exploration=None):
        if deterministic:
            return dist.probs.argmax(-1)
        return torch.multinomial(dist.probs, 1, generator=generator).squeeze(-1)

    def env_action(self, action):
        out = action.cpu().numpy()
        return out + self._start if self._start else out


class MultiCategoricalHead(ActionHead):
    """MultiDiscrete actions: independent Categoricals, one per component (indices from 0)."""

    def __init__(self, space: gym.Space):
        super().__init__(space)
        self._start = np.asarray(space.start)  # type: ignore[attr-defined]  # MultiDiscrete
        self.categories = tuple(int(n) for n in np.asarray(space.nvec).ravel())  # type: ignore[attr-defined]

    def dist(self, out, latent, log_std, validate=None):
        return MultiCategorical(out, self.categories, validate_args=validate)

    def sample(self, dist, deterministic, generator=None, exploration=None):
        return dist.mode() if deterministic else dist.sample(generator)

    def env_action(self, action):
        out = action.cpu().numpy()
        out = out.reshape(out.shape[0], *self._start.shape) + self._start
        return out.astype(self.space.dtype)


class _IndependentComponents(ActionHead):
    """A head whose distribution is a product over action components: log-probabilities and entropies summed."""

    def log_prob(self, dist, action):
        return dist.log_prob(action).sum(-1)

    def entropy(self, dist):
        return dist.entropy().sum(-1)


class BernoulliHead(_IndependentComponents):
    """MultiBinary actions: independent Bernoullis; the env receives int8 arrays of the space's shape."""

    def dist(self, out, latent, log_std, validate=None):
        return Bernoulli(logits=out, validate_args=validate)

    def sample(self, dist, deterministic, generator=None, exploration=None):
        if deterministic:
            return (dist.logits > 0).to(dist.logits.dtype)
        u = torch.rand(dist.logits.shape, generator=generator, device=dist.logits.device, dtype=dist.logits.dtype)
        return (u < dist.probs).to(dist.logits.dtype)

    def env_action(self, action):
        out = action.cpu().numpy()
        return out.reshape(out.shape[0], *self.space.shape).astype(np.int8)


class GaussianHead(_IndependentComponents):
    """1-D Box actions: a Normal with a state-independent std ``exp(log_std)`` per action component.

    ``scaling`` (``model.action_scaling``): the Gaussian acts in [-1, 1] units, mapped affinely onto the Box
    bounds before the env sees the action."""

    continuous = True

    def __init__(self, space: gym.Space, scaling: bool = False):
        super().__init__(space)
        self._scale = self._center = None
        if scaling:
            low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)  # type: ignore[attr-defined]
            if not (np.isfinite(low).all() and np.isfinite(high).all()):
                raise ConfigError("model.action_scaling: needs a Box action space with finite bounds")
            self._scale, self._center = (high - low) / 2.0, (high + low) / 2.0

    def log_std_shape(self, latent_size):
        return (self.out_size,)

    def dist(self, out, latent, log_std, validate=None):
        assert log_std is not None  # a Gaussian policy always has one
        return Normal(out, log_std.exp().expand_as(out), validate_args=validate)

    def sample(self, dist, deterministic, generator=None, exploration=None):
        if deterministic:
            return dist.mean
        eps = torch.randn(dist.mean.shape, generator=generator, device=dist.mean.device, dtype=dist.mean.dtype)
        return dist.mean + dist.stddev * eps

    def env_action(self, action):
        out = action.cpu().numpy()
        if self._scale is not None:
            out = out * self._scale + self._center
        return out.astype(np.float32)


class StateDependentNormal(Normal):
    """The action distribution of gSDE given the latent: ``Normal(mean, sqrt(latent^2 @ exp(log_std)^2 + eps))``,
    keeping the (detached) latent and ``exp(log_std)`` for sampling with held noise matrices."""

    def __init__(self, mean: torch.Tensor, latent: torch.Tensor, log_std: torch.Tensor, validate_args=None):
        self.latent, self.weight_std = latent.detach().float(), log_std.float().exp()
        variance = self.latent.pow(2) @ self.weight_std.pow(2)
        super().__init__(mean, (variance + GSDE_EPSILON).sqrt(), validate_args=validate_args)


class StateDependentGaussianHead(GaussianHead):
    """1-D Box actions with generalised state-dependent exploration (gSDE, module docstring); ``log_std`` is a
    ``[latent, actions]`` matrix."""

    def log_std_shape(self, latent_size):
        return (latent_size, self.out_size)

    def dist(self, out, latent, log_std, validate=None):
        assert log_std is not None
        return StateDependentNormal(out, latent, log_std, validate_args=validate)

    def sample(self, dist, deterministic, generator=None, exploration=None):
        if deterministic or exploration is None:
            return super().sample(dist, deterministic, generator)
        weights = exploration.to(dist.mean.dtype) * dist.weight_std  # [B, latent, actions]
        return dist.mean + torch.einsum("bf,bfa->ba", dist.latent, weights)

    def draw_exploration(self, num_envs, latent_size, generator, device):
        return torch.randn((num_envs, latent_size, self.out_size), generator=generator, device=device)


ACTION_HEADS: dict[type[gym.Space], type[ActionHead]] = {
    gym.spaces.Discrete: CategoricalHead,
    gym.spaces.MultiDiscrete: MultiCategoricalHead,
    gym.spaces.MultiBinary: BernoulliHead,
    gym.spaces.Box: GaussianHead,
}
"""The head of each action-space kind (a subclass of a listed space takes its parent's head)."""

def check_action_options(config, space: gym.Space) -> None:
    """Raise a one-line ConfigError when ``config`` (a ModelConfig) sets a continuous-action option on an action
    space that is not a Box."""
    if isinstance(space, gym.spaces.Box):
        return
    changed = [name for name in ("action_scaling", "gsde") if getattr(config, name)]
    if changed:
        kind = type(space).__name__
        raise ConfigError(f"model.{changed[0]}={getattr(config, changed[0])!r} applies to Box (continuous) action "
                          f"spaces only, and this env's actions are {kind}; drop the option for this env")


def make_action_head(space: gym.Space, config) -> ActionHead:
    """The head for ``space`` under ``config`` (a ModelConfig: ``action_scaling``, ``gsde``)."""
    check_action_options(config, space)
    action_size(space)  # an unsupported space fails here, in one line
    cls = next(head for kind, head in ACTION_HEADS.items() if isinstance(space, kind))
    if cls is GaussianHead:
        cls = StateDependentGaussianHead if config.gsde else GaussianHead
        return cls(space, scaling=config.action_scaling)
    return cls(space)
