"""Rollout storage: what one collection phase records, including the state at its start and the noise.

A ``Rollout`` keeps the policy state *before* its first step and the random numbers the belief consumed at
every step, so an update can re-run the rollout (or a window of several) with gradients and reproduce the
acting computation exactly, instead of keeping autograd graphs alive across optimizer steps.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import torch

from dpfrl.belief.noise import StepNoise
from dpfrl.models.actor_critic import PolicyState
from dpfrl.models.state import detach_state, state_to_tensors, tensors_to_state

__all__ = ["Rollout", "RolloutBuilder", "concat_window"]


@dataclass
class Rollout:
    """T steps of B envs, time-major."""

    start_state: PolicyState
    """Policy state before step 0 (before step 0's episode-start reset), detached."""
    prev_done: torch.Tensor
    """[B] done flags of the step before step 0 (marks step 0 as an autoreset step)."""
    obs: torch.Tensor
    actions: torch.Tensor
    episode_starts: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    values: torch.Tensor
    """[T + 1, B] critic values at collection; the last row bootstraps the rollout."""
    log_probs: torch.Tensor
    ess: torch.Tensor
    noise: StepNoise | None
    graph: dict[str, torch.Tensor] | None = None
    """Transient: the acting graph's log-probs, entropies and values (fused A2C); never checkpointed."""
    diagnostics: dict[str, torch.Tensor] | None = None
    """Transient: the acting steps' belief diagnostics ``{name: [T, B]}`` (particle cores); never checkpointed."""
    chunk_states: list[PolicyState] | None = None
    """Transient: the policy state before steps L, 2L, ... (PPO's ``sequence_length`` L; step 0's is
    ``start_state``), detached; never checkpointed."""

    def mean_diagnostics(self) -> dict[str, float]:
        """The belief diagnostics averaged over the rollout's steps and envs (one device sync)."""
        if not self.diagnostics:
            return {}
        means = torch.stack([v.float().mean() for v in self.diagnostics.values()]).tolist()
        return dict(zip(self.diagnostics, means, strict=True))

    def to_tensors(self) -> dict[str, Any]:
        """Plain tensors for checkpoints (``torch.load(weights_only=True)`` compatible)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in TRANSIENT:
                continue
            if f.name == "start_state":
                out.update({f"start_state.{k}": v for k, v in state_to_tensors(value).items()})
            elif f.name == "noise":
                if value is not None:
                    out["noise.transition"], out["noise.uniforms"] = value.transition, value.uniforms
            else:
                out[f.name] = value
        return out

    @classmethod
    def from_tensors(cls, data: dict[str, Any], state_template: PolicyState) -> Rollout:
        state = {k[len("start_state.") :]: v for k, v in data.items() if k.startswith("start_state.")}
        noise = StepNoise(data["noise.transition"], data["noise.uniforms"]) if "noise.transition" in data else None
        plain = {f.name: data[f.name] for f in fields(cls) if f.name not in ("start_state", "noise", *TRANSIENT)}
        return cls(start_state=tensors_to_state(state_template, state), noise=noise, **plain)


TRANSIENT = ("graph", "diagnostics", "chunk_states")
"""Rollout fields a checkpoint leaves out."""


class RolloutBuilder:
    """Collects per-step tensors and stacks them into a Rollout."""

    def __init__(self, start_state: PolicyState, prev_done: torch.Tensor):
        self.start_state, self.prev_done = detach_state(start_state), prev_done.clone()
        self.steps: dict[str, list[torch.Tensor]] = {}
        self.noise: list[StepNoise] = []
        self.chunk_states: list[PolicyState] = []

    def add_chunk_state(self, state: PolicyState) -> None:
        """The policy state before the next step, which starts a PPO sequence chunk."""
        self.chunk_states.append(detach_state(state))

    def add(self, noise: StepNoise | None, **step: torch.Tensor) -> None:
        for key, value in step.items():
            self.steps.setdefault(key, []).append(value)
        if noise is not None:
            self.noise.append(noise)

    def build(self, bootstrap_value: torch.Tensor) -> Rollout:
        s = {k: torch.stack(v) for k, v in self.steps.items()}
        values = torch.cat([s.pop("values"), bootstrap_value[None]])
        noise = None
        if self.noise:
            noise = StepNoise(torch.stack([n.transition for n in self.noise]), torch.stack([n.uniforms for n in self.noise]))
        return Rollout(self.start_state, self.prev_done, values=values, noise=noise,
                       chunk_states=self.chunk_states or None, **s)  # type: ignore[arg-type]


def concat_window(window: list[Rollout]) -> tuple[PolicyState, torch.Tensor, torch.Tensor, torch.Tensor, StepNoise | None]:
    """(start state, obs, actions, episode starts, noise) over consecutive rollouts, for truncated BPTT."""
    cat = torch.cat
    noise = None
    if window[0].noise is not None:
        noise = StepNoise(cat([r.noise.transition for r in window]),  # type: ignore[union-attr]  # all or none
                          cat([r.noise.uniforms for r in window]))  # type: ignore[union-attr]
    return (
        window[0].start_state,
        cat([r.obs for r in window]),
        cat([r.actions for r in window]),
        cat([r.episode_starts for r in window]),
        noise,
    )
