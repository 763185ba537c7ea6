"""Snapshot and restore the full state of our numpy-based vector envs, for bitwise-exact resume.

The snapshot holds only tensors, numbers, strings, lists and dicts, so it fits in a checkpoint that loads
with ``torch.load(weights_only=True)``. It walks the env's attributes: numpy arrays, numpy Generators
(their bit-generator state) and helper objects defined in ``dpfrl.envs``. Envs holding anything else (for
example ale-py's C++ emulators) are not snapshot-able: :func:`env_state` returns None and a resumed run
restarts their episodes. Attributes that are :class:`Unsaved` (records no future step depends on, such as the
paths a video draws) are left out.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

__all__ = ["Unsaved", "env_state", "load_env_state"]


class Unsaved:
    """Base of an env's helper objects that snapshots leave out: records of the past that no future step reads
    (e.g. the paths a video draws); a restored env keeps its own."""


_SKIP = (gym.Space, Unsaved)


class _Unsupported(Exception):
    pass


def env_state(env) -> dict[str, Any] | None:
    """The env's state as checkpoint-safe values, or None if the env cannot be snapshot."""
    try:
        return _object_state(env)
    except _Unsupported:
        return None


def load_env_state(env, state: dict[str, Any]) -> None:
    """Restore a state produced by :func:`env_state` into an env built with the same arguments.

    A state of another form (an attribute of the env missing, arrays of other shapes or dtypes, lists of other
    lengths) raises ValueError naming the first difference, before anything is restored. None matches anything
    (an attribute not set yet)."""
    expected = env_state(env)
    if expected is None:
        raise ValueError(f"env_state: {type(env).__name__} cannot restore a saved state")
    problem = _form_difference(expected, state, "env_state")
    if problem is not None:
        raise ValueError(problem)
    _restore_object(env, state)


_TAGS = ("__array__", "__generator__", "__list__", "__object__")


def _form_difference(expected, given, path: str) -> str | None:
    """Where ``given`` differs in form from ``expected`` (both :func:`env_state` values), or None."""
    if expected is None or given is None:
        return None
    if isinstance(expected, dict):
        if not isinstance(given, dict):
            return f"{path}: expected a mapping, got {type(given).__name__}"
        tag = next((t for t in _TAGS if t in expected), None)
        if tag is None:  # an object's attributes
            missing = sorted(map(str, set(expected) - set(given)))
            if missing:
                return f"{path}: no entry {missing[0]!r} (not the state of this env)"
            for key in expected:
                found = _form_difference(expected[key], given[key], f"{path}.{key}")
                if found is not None:
                    return found
            return None
        if set(given) != {tag}:
            return f"{path}: expected a saved {tag.strip('_')}"
        return _tagged_difference(tag, expected[tag], given[tag], path)
    if isinstance(given, dict) or isinstance(given, str) != isinstance(expected, str):
        return f"{path}: expected a {type(expected).__name__}, got {type(given).__name__}"
    return None


def _tagged_difference(tag: str, expected, given, path: str) -> str | None:
    if tag == "__array__":
        if not isinstance(given, torch.Tensor) or given.shape != expected.shape or given.dtype != expected.dtype:
            shape = tuple(given.shape) if isinstance(given, torch.Tensor) else type(given).__name__
            return f"{path}: expected an array of shape {tuple(expected.shape)} ({expected.dtype}), got {shape}"
        return None
    if tag == "__generator__":
        if not isinstance(given, dict) or given.get("bit_generator") != expected.get("bit_generator"):
            return f"{path}: expected a {expected.get('bit_generator')} generator state"
        return None
    if tag == "__list__":
        if not isinstance(given, list) or len(given) != len(expected):
            return f"{path}: expected a list of {len(expected)} entries"
        for i, (e, g) in enumerate(zip(expected, given, strict=True)):
            found = _form_difference(e, g, f"{path}[{i}]")
            if found is not None:
                return found
        return None
    return _form_difference(expected, given, path)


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
