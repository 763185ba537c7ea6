"""Recurrent policy state as plain data: select, join, detach and flatten the states of a batch of envs.

A state is a ``ParticleBelief``, a tensor, or a namedtuple of those (``PolicyState``), with envs on axis 0; a
namedtuple's field may be None (a part the policy does not have), which every function passes through.
"""

from __future__ import annotations

from typing import Any

import torch

from dpfrl.belief.particles import ParticleBelief

__all__ = ["cat_envs", "detach_state", "select_envs", "state_to_tensors", "tensors_to_state"]


def select_envs(state: Any, index) -> Any:
    """The state of a subset of envs (works for beliefs, tensors and namedtuples of them)."""
    if state is None:
        return None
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
    if len(states) == 1 or first is None:
        return first
    if isinstance(first, ParticleBelief):
        return ParticleBelief(torch.cat([s.particles for s in states]), torch.cat([s.log_weights for s in states]))
    if isinstance(first, torch.Tensor):
        return torch.cat(states)
    if isinstance(first, tuple):
        return type(first)(*(cat_envs(list(parts)) for parts in zip(*states, strict=True)))
    raise TypeError(f"unsupported state type {type(first)}")


def detach_state(state: Any) -> Any:
    if state is None:
        return None
    if isinstance(state, ParticleBelief):
        return state.detach()
    if isinstance(state, torch.Tensor):
        return state.detach()
    return type(state)(*(detach_state(s) for s in state))


def state_to_tensors(state: Any) -> dict[str, torch.Tensor]:
    """Flatten a state into named tensors (checkpoints load with ``weights_only=True``)."""
    if state is None:
        return {}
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
    if template is None:
        return None
    if isinstance(template, ParticleBelief):
        return ParticleBelief(tensors["particles"], tensors["log_weights"])
    if isinstance(template, torch.Tensor):
        return tensors["tensor"]
    parts = []
    for name, value in zip(template._fields, template, strict=True):
        sub = {k[len(name) + 1 :]: v for k, v in tensors.items() if k.startswith(name + ".")}
        parts.append(tensors_to_state(value, sub))
    return type(template)(*parts)
