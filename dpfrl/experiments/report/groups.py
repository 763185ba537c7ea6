"""Runs grouped into the rows of a report: by task, then by model and algo config (:func:`build_groups`), each
:class:`Group` with the mean, standard error and count over its seeds of any run figure, and the paper's number
where its task is one of the paper's."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dpfrl.errors import ConfigError
from dpfrl.experiments.report.runs import ReportError, Run, flat_keys, run_figure

__all__ = ["Group", "build_groups", "is_preset_env"]


def _stats(values: list[float]) -> tuple[float, float, int]:
    """Mean, standard error (nan for one value) and count of the finite values."""
    arr = np.asarray([v for v in values if math.isfinite(v)], np.float64)
    if arr.size == 0:
        return math.nan, math.nan, 0
    se = float(arr.std(ddof=1) / math.sqrt(arr.size)) if arr.size > 1 else math.nan
    return float(arr.mean()), se, int(arr.size)


@dataclass
class Group:
    """The runs (seeds) of one task and model config: a row of the report, labelled by what tells it apart."""

    task: str
    label: str
    model: str
    runs: list[Run] = field(default_factory=list)
    paper: tuple[float, float, str] | None = None

    @property
    def env(self) -> dict[str, Any]:
        """The env config the group's runs share."""
        return self.runs[0].config["env"]

    def stats(self, what: str) -> tuple[float, float, int]:
        """Mean, standard error and count over seeds of :func:`run_figure` ``what``."""
        return _stats([run_figure(r, what) for r in self.runs])

    @property
    def has_validation(self) -> bool:
        """Whether any of the runs logged a validation score."""
        return any(r.metrics[-1].get("validation_score") is not None for r in self.runs)


def _check_task(runs: list[Run]) -> None:
    """Refuse runs of one task name whose env configs differ (one line naming the first key that does)."""
    first = runs[0]
    env0 = flat_keys(first.config["env"])
    for run in runs[1:]:
        env = flat_keys(run.config["env"])
        if env != env0:
            key = next(k for k in sorted(set(env) | set(env0)) if env.get(k) != env0.get(k))
            raise ReportError(f"runs of different tasks share the task name {first.task!r}: env.{key} is "
                              f"{env0.get(key)!r} in {first.path} but {env.get(key)!r} in {run.path}; report them separately")


def is_preset_env(preset: str | None, env: dict[str, Any]) -> bool:
    """Whether ``env`` is the env config of ``preset`` itself (True when the preset cannot be built here,
    e.g. Atari without the extra: the name is trusted)."""
    import dataclasses

    from dpfrl.experiments.presets import get_preset

    if not preset:
        return False
    try:
        return dataclasses.asdict(get_preset(preset).env) == env
    except ConfigError as exc:
        return not str(exc).startswith("unknown preset")


def _paper_for(group: Group) -> tuple[float, float, str] | None:
    """The paper's number for the group's task and model, where its env is the preset's own."""
    from dpfrl.experiments.paper_results import paper_result

    preset = group.runs[0].preset
    found = paper_result(preset, group.model)
    return found if found is not None and is_preset_env(preset, group.env) else None


def build_groups(runs: list[Run]) -> list[Group]:
    """Groups of seeds: by task, then by model and algo config; labels name what tells groups apart."""
    by_task: dict[str, list[Run]] = {}
    for run in runs:
        by_task.setdefault(run.task, []).append(run)
    groups: list[Group] = []
    for task, task_runs in by_task.items():
        _check_task(task_runs)
        variants: dict[str, list[Run]] = {}
        for run in task_runs:
            key = json.dumps({"model": run.config["model"], "algo": run.config.get("algo")}, sort_keys=True)
            variants.setdefault(key, []).append(run)
        names: dict[str, list[str]] = {}
        for key, vruns in variants.items():
            names.setdefault(vruns[0].model, []).append(key)
        for key, vruns in variants.items():
            label = vruns[0].model
            same = names[label]
            if len(same) > 1:  # label by the config keys in which same-named variants differ
                flats = [flat_keys(json.loads(k)) for k in same]
                mine = flat_keys(json.loads(key))
                diff = [k for k in sorted(mine) if any(f.get(k) != mine[k] for f in flats)]
                label += " [" + ", ".join(f"{k}={json.dumps(mine[k])}" for k in diff) + "]"
            group = Group(task, label, vruns[0].model, sorted(vruns, key=lambda r: (r.seed, str(r.path))))
            group.paper = _paper_for(group)
            groups.append(group)
    return groups
