"""Snapshot and restore the full state of our numpy-based vector envs, for bitwise-exact resume.

The snapshot holds only tensors, numbers, strings, lists and dicts, so it fits in a checkpoint that loads
with ``torch.load(weights_only=True)``. It walks the env's attributes: numpy arrays, numpy Generators
(their bit-generator state) and helper objects defined in ``dpfrl.envs``. Envs holding anything else (for
example ale-py's C++ emulators) are not snapshot-able: :func:`env_state` returns None and a resumed run
restarts their episodes.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

__all__ = ["env_state", "load_env_state"]

_SKIP = (gym.Space,)


class _Unsupported(Exception):
    pass


def env_state(env) -> dict[str, Any] | None:
    """The env's state as checkpoint-safe values, or None if the env cannot be snapshot."""
    try:
        return _object_state(env)
    except _Unsupported:
        return None


def load_env_state(env, state: dict[str, Any]) -> None:
    """Restore a state produced by :func:`env_state` into an env built with the same arguments."""
    _restore_object(env, state)


def _object_state(obj) -> dict[str, Any]:
    return {k: _value_state(v) for k, v in vars(obj).items() if not isinstance(v, _SKIP) and k != "metadata"}


def _value_state(v):
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, np.ndarray):
        return {"__array__": torch.from_numpy(v.copy())}
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.random.Generator):
        return {"__generator__": v.bit_generator.state}
    if isinstance(v, (list, tuple)):
        return {"__list__": [_value_state(x) for x in v]}
    if type(v).__module__.startswith("dpfrl.envs"):
        return {"__object__": _object_state(v)}
    raise _Unsupported(type(v))


def _restore_object(obj, state: dict[str, Any]) -> None:
    for key, value in state.items():
        setattr(obj, key, _restore_value(getattr(obj, key, None), value))


def _restore_value(current, value):
    if not isinstance(value, dict):
        return value
    if "__array__" in value:
        return value["__array__"].numpy().copy()
    if "__generator__" in value:
        gen = current if isinstance(current, np.random.Generator) else np.random.default_rng()
        gen.bit_generator.state = value["__generator__"]
        return gen
    if "__list__" in value:
        items = list(current) if isinstance(current, (list, tuple)) else [None] * len(value["__list__"])
        return [_restore_value(c, v) for c, v in zip(items, value["__list__"], strict=True)]
    if "__object__" in value:
        _restore_object(current, value["__object__"])
        return current
    return value
