"""The runs a report reads: the run directories under the given paths (:func:`find_runs`), each loaded as a
:class:`Run` (its config, metrics and summary), the ``dpfrl models`` name of its model, and its figures
(:func:`run_figure`)."""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dpfrl.errors import ConfigError
from dpfrl.experiments.popgym import is_popgym, mmer
from dpfrl.experiments.presets import GENERIC_PRESETS
from dpfrl.experiments.run_dir import config_fields, has_run_files, read_json

__all__ = ["RUN_FIGURES", "ReportError", "Run", "find_runs", "flat_keys", "load_run", "model_name", "run_figure"]


class ReportError(ConfigError):
    """Bad input to ``dpfrl report`` (one line, exit code 2)."""


def find_runs(paths: list[Path]) -> list[Path]:
    """Run directories named by ``paths`` (each a run directory or a directory with runs below it)."""
    found: list[Path] = []
    for path in map(Path, paths):
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such run or sweep directory")
        if has_run_files(path):
            found.append(path)
            continue
        if not path.is_dir() or (path / "config.json").exists():
            raise ReportError(f"{path}: not a run directory (a run directory holds config.json and metrics.jsonl)")
        below = sorted(c.parent for c in path.rglob("config.json")
                       if has_run_files(c.parent) and not any(p.startswith(".") for p in c.relative_to(path).parts))
        if not below:
            raise ReportError(f"{path}: no run directories (config.json + metrics.jsonl) in it or below it")
        found.extend(below)
    unique = list(dict.fromkeys(p.resolve() for p in found))
    return unique


def model_name(model: dict[str, Any]) -> str:
    """The ``dpfrl models`` name of a saved model config (a ``config.json``'s ``model`` mapping)."""
    from dpfrl.experiments.models import name_of
    from dpfrl.models.config import ModelConfig
    from dpfrl.models.cores import get_core
    from dpfrl.training.config import config_from_dict

    try:
        config = config_from_dict(ModelConfig, model)
        get_core(config.kind)
        return name_of(config)
    except ValueError:  # a config of another version: its kind is the best name there is
        return str(model.get("kind", "dpfrl"))


def flat_keys(data: Any, prefix: str = "") -> dict[str, Any]:
    """A nested mapping as one mapping of dotted keys (``{"a": {"b": 1}}``: ``{"a.b": 1}``)."""
    if isinstance(data, dict):
        out: dict[str, Any] = {}
        for key, value in data.items():
            out.update(flat_keys(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: data}


@dataclass
class Run:
    """One run directory as a report reads it: its config (as the current schema reads it), metrics lines and
    summary.json (None when it has none yet)."""

    path: Path
    config: dict[str, Any]
    metrics: list[dict[str, Any]]
    summary: dict[str, Any] | None

    @property
    def preset(self) -> str | None:
        return self.config.get("preset")

    @property
    def env_name(self) -> str:
        return str(self.config.get("env", {}).get("name", "?"))

    @property
    def task(self) -> str:
        """The preset, unless the run trained on another env than the preset's own (``--env``) or with the
        ``generic`` presets (made for any env): then the env name."""
        if self.preset and self.preset not in GENERIC_PRESETS and _preset_env_name(self.preset) in (None, self.env_name):
            return self.preset
        return self.env_name

    @property
    def is_popgym(self) -> bool:
        return is_popgym(self.env_name)

    def summary_value(self, *keys: str) -> float:
        """A number from summary.json (``"eval", "mean"`` is the final evaluation's mean); nan when absent."""
        value: Any = self.summary or {}
        for key in keys:
            value = value.get(key) if isinstance(value, dict) else None
        return float(value) if isinstance(value, (int, float)) else math.nan

    def mmer(self) -> float:
        """POPGym's MMER (:func:`dpfrl.experiments.popgym.mmer`) for POPGym runs; nan for others."""
        value = mmer(self.metrics) if self.is_popgym else None
        return math.nan if value is None else value

    @property
    def model(self) -> str:
        return model_name(self.config.get("model", {}))

    @property
    def seed(self) -> int:
        return int(self.config.get("seed", 0))

    @property
    def step(self) -> int:
        return int(self.metrics[-1].get("step", 0))

    def final(self, key: str = "score") -> float:
        value = self.metrics[-1].get(key)
        return float(value) if value is not None else math.nan

    def last_fraction(self, key: str = "episode_return", fraction: float = 0.1) -> float:
        tail = self.metrics[-max(1, math.ceil(fraction * len(self.metrics))):]
        values = [float(r[key]) for r in tail if r.get(key) is not None]
        return float(np.mean(values)) if values else math.nan

    def curve(self, key: str = "episode_return") -> tuple[np.ndarray, np.ndarray]:
        rows = [(float(r["step"]), float(r[key])) for r in self.metrics if r.get(key) is not None and "step" in r]
        arr = np.asarray(rows, np.float64).reshape(-1, 2)
        return arr[:, 0], arr[:, 1]


RUN_FIGURES = {
    "last10": Run.last_fraction,
    "mmer": Run.mmer,
    "eval": lambda run: run.summary_value("eval", "mean"),
    "eval_episodes": lambda run: run.summary_value("eval", "episodes"),
    "wall": lambda run: run.summary_value("wall_time_s"),
}
"""Per-run figures beyond a metrics key: the last-10% return, MMER, and the final evaluation and wall-clock of
summary.json."""


def run_figure(run: Run, what: str) -> float:
    """One run's figure ``what``: a :data:`RUN_FIGURES` name, else the key's value on the last metrics line."""
    figure = RUN_FIGURES.get(what)
    return figure(run) if figure is not None else run.final(what)


@functools.cache
def _preset_env_name(preset: str) -> str | None:
    """The env name of ``preset``; None when it cannot be built here (unknown, or its extra is missing)."""
    from dpfrl.experiments.presets import get_preset

    try:
        return get_preset(preset).env.name
    except ConfigError:
        return None


def load_run(path: Path) -> Run:
    """The run in ``path``; ReportError (one line) for a config.json or metrics.jsonl it cannot read."""
    from dpfrl.experiments.plotting import read_metrics

    try:
        config = json.loads((path / "config.json").read_text())
    except (OSError, json.JSONDecodeError):
        raise ReportError(f"{path}/config.json: not a JSON config (is this a run directory?)") from None
    if not isinstance(config, dict) or not isinstance(config.get("env"), dict) or not isinstance(config.get("model"), dict):
        raise ReportError(f"{path}/config.json: not a dpfrl run config (no env/model sections)")
    try:
        metrics = read_metrics(path)
    except ValueError as exc:
        raise ReportError(str(exc)) from None
    config = _normalise(config)
    return Run(path, config, metrics, read_json(path / "summary.json"))


def _normalise(config: dict[str, Any]) -> dict[str, Any]:
    """The config as the current schema reads it (fields added since the run was made take their defaults),
    so runs made before a new option existed group with runs that leave it at its default."""
    from dpfrl.training.config import stored_config

    data = config_fields(config)
    try:
        return {"preset": config.get("preset"), **stored_config(data).to_dict()}
    except ValueError:
        return config
