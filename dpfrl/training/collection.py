"""Rollout collection: ``num_steps`` steps of every training env with the current policy, into a ``Rollout``.

The collector owns the training envs' live :class:`~dpfrl.training.acting.ActorState`, the belief noise
drawn ahead for the next rollout's first step, and the episode statistics. An env split into groups
(``env.options.env_groups``, Atari) is pipelined: a group's games run in the env's C++ threads
(``env.send``) while the policy computes the next group's actions, and ``env.recv`` collects them; after the
last step, a group's look-ahead value is computed while the later groups' games still run. Any other env is
one group that ``recv`` steps. The belief noise of a step is drawn for all envs at once; each group then
samples its actions, in group order, so a grouped and a plain env give the same rollouts. A gSDE policy's noise
matrices (``model.gsde``) are drawn at each rollout's first step and every ``model.gsde_sample_freq`` steps, so
a checkpoint (always between rollouts) needs none of them.

Encoder BatchNorm (``model.encoder_batchnorm``): the acting steps run in the model's train mode, so they
normalise with the statistics of the step's envs (of each group, for a grouped env) and, in 'standard' mode,
update the running statistics. The bootstrap (look-ahead) step runs in the same mode, with the same batch
statistics, but leaves the running statistics alone (its observations are the next rollout's first).

Belief diagnostics (particle cores' ``StepOutput.diagnostics``) of the acting steps are kept as tensors,
without a device sync per step, in ``Rollout.diagnostics`` ``{name: [T, B]}``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import torch

from dpfrl.belief.noise import StepNoise
from dpfrl.envs.grouped import join_groups
from dpfrl.models.actor_critic import ActorCritic, record_step
from dpfrl.models.state import cat_envs, detach_state, select_envs
from dpfrl.networks.batchnorm import frozen_running_stats
from dpfrl.perf.precision import Precision
from dpfrl.training.acting import ActorState, act, as_tensor, initial_actor_state, observe
from dpfrl.training.episode_stats import EpisodeStats
from dpfrl.training.reward_norm import RewardNormalizer
from dpfrl.training.storage import Rollout, RolloutBuilder

__all__ = ["Collector"]


class _WholeEnv:
    """A vector env without groups seen as one group: ``send`` keeps the actions, ``recv`` steps the env."""

    def __init__(self, env: gym.vector.VectorEnv):
        self.env, self.groups, self._actions = env, [slice(0, env.num_envs)], None

    def send(self, actions, group: int = 0) -> None:
        self._actions = actions

    def recv(self, group: int = 0):
        return self.env.step(self._actions)


def _cat(parts: list[torch.Tensor]) -> torch.Tensor:
    """Join per-group tensors on the env axis (one group: the tensor itself, no copy or graph node)."""
    return parts[0] if len(parts) == 1 else torch.cat(parts)


class Collector:
    """Collects rollouts of ``num_steps`` steps from ``env`` with ``model``; ``keep_graph`` records the acting
    graph in ``Rollout.graph`` (A2C with a one-rollout window uses it instead of re-running the steps);
    ``chunk_steps`` L > 0 records the policy state before steps L, 2L, ... in ``Rollout.chunk_states``."""

    def __init__(self, model: ActorCritic, env: gym.vector.VectorEnv, num_steps: int, reward_scale: float,
                 generator: torch.Generator, device: torch.device, keep_graph: bool, seed: int | None,
                 reward_norm: RewardNormalizer | None = None, precision: Precision | None = None,
                 chunk_steps: int = 0):
        self.model, self.env, self.num_steps, self.reward_scale = model, env, num_steps, reward_scale
        self.chunk_steps = chunk_steps
        self.precision = precision or Precision("fp32", device)
        self.reward_norm = reward_norm
        self.generator, self.device, self.keep_graph = generator, device, keep_graph
        self.num_envs = env.num_envs
        self.stats = EpisodeStats(self.num_envs)
        self.pending_noise: StepNoise | None = None
        self.exploration: torch.Tensor | None = None  # gSDE's noise matrices, redrawn within each rollout
        obs, _ = env.reset(seed=seed)
        self.state: ActorState = initial_actor_state(model, as_tensor(obs, device))

    @property
    def pipelined(self) -> bool:
        """The env is split into groups (``env.options.env_groups``) whose steps overlap."""
        return len(getattr(self.env, "groups", ())) > 1

    def collect(self) -> Rollout:
        builder = RolloutBuilder(self.state.policy, self.state.prev_done)
        graph: dict[str, list[torch.Tensor]] = {}
        self._diagnostics: dict[str, list[torch.Tensor]] = {}
        with torch.set_grad_enabled(self.keep_graph), self.precision.autocast():
            bootstrap_value = self._steps(builder, graph)
        with torch.no_grad():
            rollout = builder.build(bootstrap_value)
            if self._diagnostics:
                rollout.diagnostics = {k: torch.stack(v) for k, v in self._diagnostics.items()}
        if self.keep_graph:
            rollout.graph = {k: torch.stack(v) for k, v in graph.items()}
            self.state.policy = detach_state(self.state.policy)
        return rollout

    def _steps(self, builder: RolloutBuilder, graph: dict[str, list[torch.Tensor]]) -> torch.Tensor:
        """``num_steps`` steps of every env; returns the bootstrap value V(b_T) ``[B]``."""
        env: Any = self.env if hasattr(self.env, "groups") else _WholeEnv(self.env)  # a GroupedEnv or _WholeEnv
        groups = [self.state.select(sl) for sl in env.groups]
        noise = self._take_noise()
        self._redraw_exploration(0)
        acted = [self._act_group(env, g, groups, noise) for g in range(len(groups))]
        values = []
        for t in range(self.num_steps):
            more = t + 1 < self.num_steps
            next_noise = self._take_noise() if more else None
            if more:
                self._redraw_exploration(t + 1)
                if self.chunk_steps and (t + 1) % self.chunk_steps == 0:
                    builder.add_chunk_state(cat_envs([group.policy for group in groups]))
            if not more:  # the look-ahead step's noise, kept for the next rollout's first step
                self.pending_noise = self.model.draw_noise(self.num_envs, self.generator)
            results, next_acted = [], []
            for g in range(len(groups)):
                results.append(env.recv(g))
                obs, _, terminated, truncated, _ = results[-1]
                groups[g] = observe(groups[g], as_tensor(obs, self.device), as_tensor(terminated | truncated, self.device))
                if more:
                    next_acted.append(self._act_group(env, g, groups, next_noise))
                else:
                    values.append(self._bootstrap_value(groups[g], env.groups[g]))
            self._record(builder, graph, noise, acted, join_groups(results))
            noise, acted = next_noise, next_acted
        self.state = ActorState.cat(groups)
        return _cat(values)

    def _act_group(self, env, g: int, groups: list[ActorState], noise: StepNoise | None) -> dict[str, Any]:
        """One policy step for group ``g``; its actions go to the env at once (``env.send``)."""
        group = groups[g]
        noise = None if noise is None else select_envs(noise, env.groups[g])
        exploration = None if self.exploration is None else self.exploration[env.groups[g]]
        out, action, groups[g] = act(self.model, group, noise, self.generator, exploration=exploration)
        env.send(self.model.env_action(action), g)
        graph: dict[str, list[torch.Tensor]] = {}
        if self.keep_graph:
            record_step(graph, self.model, out, action)
        return {"graph": {k: v[0] for k, v in graph.items()}, "diagnostics": out.diagnostics, "obs": group.obs, "actions": action,
                "episode_starts": group.episode_start, "values": out.value.detach(),
                "log_probs": self.model.log_prob(out.dist, action).detach(), "ess": out.ess.detach()}

    def _record(self, builder: RolloutBuilder, graph: dict[str, list[torch.Tensor]], noise: StepNoise | None,
                acted: list[dict[str, Any]], result: tuple) -> None:
        """Add one step of all groups to the rollout (and the acting graph)."""
        _, reward, terminated, truncated, info = result
        self.stats.add(info)
        for key in acted[0]["graph"]:
            graph.setdefault(key, []).append(_cat([a["graph"][key] for a in acted]))
        if acted[0]["diagnostics"] is not None:
            for key in acted[0]["diagnostics"]:
                self._diagnostics.setdefault(key, []).append(_cat([a["diagnostics"][key] for a in acted]))
        joined = {k: _cat([a[k] for a in acted]) for k in acted[0] if k not in ("graph", "diagnostics")}
        reward = reward * self.reward_scale
        if self.reward_norm is not None:
            reward = self.reward_norm(reward, terminated | truncated)
        builder.add(noise, **joined, rewards=as_tensor(reward, self.device, self.model.log_std_ref.dtype),
                    terminated=as_tensor(terminated, self.device), truncated=as_tensor(truncated, self.device))

    def _redraw_exploration(self, t: int) -> None:
        """gSDE: new noise matrices for every env at the rollout's first step and every
        ``model.gsde_sample_freq`` steps after it (0: the first step only); a no-op for other policies."""
        freq = self.model.config.gsde_sample_freq
        if t == 0 or (freq > 0 and t % freq == 0):
            self.exploration = self.model.draw_exploration(self.num_envs, self.generator)

    def _take_noise(self) -> StepNoise | None:
        noise = self.pending_noise if self.pending_noise is not None else self.model.draw_noise(self.num_envs, self.generator)
        self.pending_noise = None
        return noise

    def _bootstrap_value(self, group: ActorState, envs: slice) -> torch.Tensor:
        """V(b_T) of one group from a look-ahead step with its slice of ``pending_noise``."""
        noise = None if self.pending_noise is None else select_envs(self.pending_noise, envs)
        with torch.no_grad(), frozen_running_stats(self.model):
            return self.model.step(group.policy, group.obs, group.episode_start, noise).value

    # ----- checkpoints -----
    def state_dict(self) -> dict[str, Any]:
        return {**self.state.to_tensors(),
                "pending_noise": None if self.pending_noise is None else list(self.pending_noise),
                "reward_norm": None if self.reward_norm is None else self.reward_norm.state_dict()}

    def load_state_dict(self, data: dict[str, Any]) -> None:
        self.state = ActorState.from_tensors(data, self.model.initial_state(self.num_envs), self.device)
        noise = data["pending_noise"]
        self.pending_noise = None if noise is None else StepNoise(*(n.to(self.device) for n in noise))
        if self.reward_norm is not None:
            if data.get("reward_norm") is None:
                raise ValueError("the checkpoint has no reward-normalisation statistics (algo.normalize_reward)")
            self.reward_norm.load_state_dict(data["reward_norm"])
