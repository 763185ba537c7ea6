"""One training run as the CLI, the sweep and the Python API describe it, and the config it resolves to.

A :class:`RunSpec` names a preset, a model, an algorithm, a seed, a budget and ``(key, value)`` overrides;
:func:`resolve_config` turns it into the validated :class:`~dpfrl.training.config.TrainConfig` (resolving the
preset once) and :func:`scale_budget` scales a config's budget. Training the config in a run directory is
:func:`dpfrl.experiments.lifecycle.run_training`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from dpfrl.checks import check_number
from dpfrl.envs.factory import canonical_env_name, check_gym_id, gym_action_space
from dpfrl.errors import ConfigError
from dpfrl.experiments.models import check_options as check_model_options
from dpfrl.experiments.presets import env_overrides, preset_choice, resolve
from dpfrl.training.config import TrainConfig, apply_overrides, merge_overrides

__all__ = ["RunSpec", "resolve_config", "scale_budget", "spec_preset", "spec_preset_choice"]


@dataclass(frozen=True)
class RunSpec:
    """What to train: a preset and the choices made on top of it (None keeps the preset's)."""

    preset: str | None
    model: str | None = None
    """A named model (``dpfrl models``); None: the preset's DPFRL."""
    algo: str | None = None
    seed: int | None = None
    total_steps: int | None = None
    budget_scale: float | None = None
    """The preset's total_steps and log/checkpoint intervals times this (exclusive with total_steps)."""
    device: str | None = None
    overrides: tuple[tuple[str, Any], ...] = ()
    """``(dotted key, value)`` overrides applied last, in order (they win over everything above)."""
    env: str | None = None
    """Train on this env instead of the preset's: a Gymnasium id, ``module:EnvId``, ``popgym:<Name>`` or one of
    our env families; the preset's env options are dropped when the env differs. Without a preset, the env's
    default preset (its family's own, else ``generic``)."""
    wrappers: tuple[dict[str, Any], ...] = ()
    """POMDP wrapper specs for ``env.wrappers`` (replacing the preset's)."""


def spec_preset(spec: RunSpec) -> str:
    """The preset a spec trains from: its own, else its env's default preset."""
    return spec_preset_choice(spec)[0]


def spec_preset_choice(spec: RunSpec) -> tuple[str, str]:
    """``(preset, why)`` of :func:`spec_preset`: a Gymnasium env is made once to read its action space."""
    if spec.preset is not None:
        return spec.preset, "named with --preset"
    if spec.env is None:
        raise ConfigError("--preset or --env is required (see `dpfrl presets`)")
    name = canonical_env_name(spec.env)
    space = gym_action_space(name[4:]) if name.startswith("gym:") else None
    return preset_choice(name, space)


def scale_budget(config: TrainConfig, scale: float) -> TrainConfig:
    """``config`` with ``total_steps`` times ``scale``, and its log and checkpoint intervals scaled with it.

    Minimums: ``total_steps`` and ``log_interval`` are at least one update (num_envs x num_steps agent steps);
    ``checkpoint_interval`` is at least ``log_interval``; neither interval exceeds ``total_steps``.
    """
    check_number("--budget-scale", scale, lambda v: v > 0, expected="a number > 0")
    per_update = config.algo.num_envs * config.algo.num_steps
    total = max(per_update, round(config.total_steps * scale))
    log = min(total, max(per_update, round(config.log_interval * scale)))
    ckpt = min(total, max(log, round(config.checkpoint_interval * scale)))
    return dataclasses.replace(config, total_steps=total, log_interval=log, checkpoint_interval=ckpt)


def resolve_config(spec: RunSpec, check_options: bool = True) -> TrainConfig:
    """The spec's config: the preset with its model and algorithm, the budget, seed and device, then the
    overrides. ``check_options`` refuses an override of a model option the chosen model does not use."""
    if spec.budget_scale is not None and spec.total_steps is not None:
        raise ConfigError("--budget-scale and --total-steps: give one (the scale multiplies the preset's budget)")
    base = resolve(spec_preset(spec), spec.model, spec.algo)
    config = base if spec.budget_scale is None else scale_budget(base, spec.budget_scale)
    flags: dict[str, Any] = {}
    if spec.env is not None:
        name = canonical_env_name(spec.env)
        if name.startswith("gym:"):
            check_gym_id(name[4:])  # a missing module or id fails here, also with --print-config
        flags.update(env_overrides(base, name))
    if spec.wrappers:
        flags["env.wrappers"] = [dict(w) for w in spec.wrappers]  # replaces the preset's (a later --set wins)
    if spec.total_steps is not None:
        flags["total_steps"] = spec.total_steps
    if spec.seed is not None:
        flags["seed"] = spec.seed
    if spec.device is not None:
        flags["device"] = spec.device
    config = apply_overrides(config, merge_overrides(flags, spec.overrides))
    if check_options:
        check_model_options(base.model, config.model)
    return config
