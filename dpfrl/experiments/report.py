"""``dpfrl report``: tables and figures over many runs (a sweep directory, or any run directories).

Runs are found recursively (any directory holding config.json and metrics.jsonl), grouped by task (the
preset, or the env name for runs without one, trained with ``generic`` or on another env than the preset's
own; runs of one task must have identical env configs) and by
model (the model's name, as ``dpfrl models`` lists them, recovered from its config; runs whose model or
algo configs differ otherwise are separate rows, labelled by what differs). Seeds of one group are averaged.

Written to ``--out``:

* ``results.md`` and ``results.csv``: mean ± standard error over seeds of the final score (the paper's
  definition: the mean over the parallel envs of each env's last completed episode, i.e. ``score`` of a
  run's last metrics line), the mean of the last 10% of the logged ``episode_return`` values, the
  validation score where runs have one, POPGym's MMER for POPGym runs, and, from summary.json, the final
  evaluation return and the training wall-clock; the paper's number beside ours
  where the task is one of the paper's (:mod:`dpfrl.experiments.paper_results`). ``runs.csv`` holds the same figures per run.
* ``curves/<task>.png`` and ``.svg``: mean episode return over seeds on a common grid of agent steps (each
  run linearly interpolated), with a shaded ± standard-error band.
* ``mountain_hike_final_vs_l.png`` and ``.svg``: final score against the noise length l, one line per model
  (the paper's Fig. 4, left panel), where Mountain Hike runs are present.
* ``curves/<task>_belief.png`` and ``.svg``: the logged belief metrics of :data:`BELIEF_METRICS` (the particle
  models' ESS after and before resampling, particle spread, transition std and log-weight spread), one panel
  per metric, mean over seeds ± standard error, where runs of the task logged any of them.
"""

from __future__ import annotations

import csv
import functools
import json
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dpfrl.errors import ConfigError
from dpfrl.experiments.popgym import is_popgym, mmer
from dpfrl.experiments.run_dir import has_run_files, read_json

__all__ = ["Group", "Run", "add_parser", "build_groups", "cmd_report", "find_runs", "model_name", "write_report"]

SCORE_CAPTION = ("Final score: mean ± standard error over seeds of each run's final score, the paper's definition: "
                 "the mean over the parallel envs of each env's last completed episode return (`score` of the run's "
                 "last metrics line). Last-10% return: the mean of the last 10% of the run's logged `episode_return` "
                 "values (each the mean of its recent completed episodes), then mean ± standard error over seeds. "
                 "(n) is the number of seeds; ± n/a where there is one.")
PAPER_CAPTION = ("Paper: the number the paper reports for the same task and model (3 seeds, 25M agent steps; the paper "
                 "does not say whether its ± is a standard error or a standard deviation).")

MMER_CAPTION = ("MMER (POPGym, Morad et al. 2023): per run, the largest logged `episode_return` (the mean return of "
                "the recent training episodes at a log step) over training; POPGym bounds each episode's return in "
                "[-1, 1]. Then mean ± standard error over seeds.")

BELIEF_METRICS = ("ess", "ess_before_resampling", "particle_spread", "transition_std", "logweight_spread")
"""The metrics.jsonl keys plotted in the belief figure (``curves/<task>_belief``)."""


class ReportError(ConfigError):
    """Bad input to ``dpfrl report`` (one line, exit code 2)."""


# ----------------------------------------------------------------------------- runs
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


def _flat(data: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(data, dict):
        out: dict[str, Any] = {}
        for key, value in data.items():
            out.update(_flat(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: data}


@dataclass
class Run:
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
        ``generic`` preset (made for any env): then the env name."""
        if self.preset and self.preset != "generic" and _preset_env_name(self.preset) in (None, self.env_name):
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

    data = {k: v for k, v in config.items() if k != "preset"}
    try:
        return {"preset": config.get("preset"), **stored_config(data).to_dict()}
    except ValueError:
        return config


# ----------------------------------------------------------------------------- groups
def _stats(values: list[float]) -> tuple[float, float, int]:
    """Mean, standard error (nan for one value) and count of the finite values."""
    arr = np.asarray([v for v in values if math.isfinite(v)], np.float64)
    if arr.size == 0:
        return math.nan, math.nan, 0
    se = float(arr.std(ddof=1) / math.sqrt(arr.size)) if arr.size > 1 else math.nan
    return float(arr.mean()), se, int(arr.size)


@dataclass
class Group:
    task: str
    label: str
    model: str
    runs: list[Run] = field(default_factory=list)
    paper: tuple[float, float, str] | None = None

    @property
    def env(self) -> dict[str, Any]:
        return self.runs[0].config["env"]

    def stats(self, what: str) -> tuple[float, float, int]:
        """Mean, standard error and count over seeds of :func:`run_figure` ``what``."""
        return _stats([run_figure(r, what) for r in self.runs])

    @property
    def has_validation(self) -> bool:
        return any(r.metrics[-1].get("validation_score") is not None for r in self.runs)


def _check_task(runs: list[Run]) -> None:
    first = runs[0]
    env0 = _flat(first.config["env"])
    for run in runs[1:]:
        env = _flat(run.config["env"])
        if env != env0:
            key = next(k for k in sorted(set(env) | set(env0)) if env.get(k) != env0.get(k))
            raise ReportError(f"runs of different tasks share the task name {first.task!r}: env.{key} is "
                              f"{env0.get(key)!r} in {first.path} but {env.get(key)!r} in {run.path}; report them separately")


def _preset_env(preset: str | None, env: dict[str, Any]) -> bool:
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
    return found if found is not None and _preset_env(preset, group.env) else None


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
                flats = [_flat(json.loads(k)) for k in same]
                mine = _flat(json.loads(key))
                diff = [k for k in sorted(mine) if any(f.get(k) != mine[k] for f in flats)]
                label += " [" + ", ".join(f"{k}={json.dumps(mine[k])}" for k in diff) + "]"
            group = Group(task, label, vruns[0].model, sorted(vruns, key=lambda r: (r.seed, str(r.path))))
            group.paper = _paper_for(group)
            groups.append(group)
    return groups


# ----------------------------------------------------------------------------- tables
def _fmt(x: float) -> str:
    if not math.isfinite(x):
        return "n/a"
    return f"{x:,.0f}" if abs(x) >= 1000 else f"{x:.2f}"


def _cell(mean: float, se: float, n: int) -> str:
    return "n/a" if n == 0 else f"{_fmt(mean)} ± {_fmt(se)} ({n})"


def _family(group: Group) -> str:
    env = group.env
    if env.get("name") == "flickering-atari":
        return "Natural Flickering Atari" if env.get("options", {}).get("natural") else "Flickering Atari"
    if env.get("name") == "mountain-hike":
        return "Mountain Hike"
    if group.runs[0].is_popgym:
        return "POPGym"
    return str(env.get("name", "other"))


def _steps(groups: list[Group]) -> str:
    steps = sorted({r.step for g in groups for r in g.runs})
    return f"{steps[0]:,}" if len(steps) == 1 else f"{steps[0]:,}-{steps[-1]:,}"


def markdown(groups: list[Group]) -> str:
    """One table per task family: rows are tasks, columns models (with the paper's number beside ours)."""
    caption = SCORE_CAPTION + (" " + PAPER_CAPTION if any(g.paper is not None for g in groups) else "")
    lines = ["# Results", "", caption, ""]
    families: dict[str, list[Group]] = {}
    for g in groups:
        families.setdefault(_family(g), []).append(g)
    for family, fgroups in families.items():
        labels = list(dict.fromkeys(g.label for g in fgroups))
        tasks = list(dict.fromkeys(g.task for g in fgroups))
        with_paper = {g.label for g in fgroups if g.paper is not None}
        validation = any(g.has_validation for g in fgroups)
        tables = [("final score", "score"), ("last-10% episode return", "last10")]
        if validation:
            tables.append(("validation final score (held-out backgrounds)", "validation_score"))
        if any(r.is_popgym for g in fgroups for r in g.runs):
            tables.append(("MMER (max over training of the mean episodic return)", "mmer"))
        if any(g.stats("eval")[2] for g in fgroups):
            tables.append(("final evaluation return (summary.json)", "eval"))
        if any(g.stats("wall")[2] for g in fgroups):
            tables.append(("training wall-clock in seconds (summary.json)", "wall"))
        for title, what in tables:
            lines += [f"## {family}: {title}", ""]
            if what == "mmer":
                lines += [MMER_CAPTION, ""]
            header = ["task", "steps"]
            for label in labels:
                header.append(label)
                if what == "score" and label in with_paper:
                    header.append(f"{label} (paper)")
            lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            for task in tasks:
                row_groups = [g for g in fgroups if g.task == task]
                row = [task, _steps(row_groups)]
                for label in labels:
                    found = next((g for g in row_groups if g.label == label), None)
                    row.append("" if found is None else _cell(*found.stats(what)))
                    if what == "score" and label in with_paper:
                        row.append("" if found is None or found.paper is None else f"{_fmt(found.paper[0])} ± {_fmt(found.paper[1])}")
                lines.append("| " + " | ".join(row) + " |")
            lines.append("")
    return "\n".join(lines)


GROUP_COLUMNS = ["family", "task", "env", "model", "label", "algo", "seeds", "n", "steps_min", "steps_max",
                 "score_mean", "score_se", "last10_return_mean", "last10_return_se", "validation_score_mean",
                 "validation_score_se", "mmer_mean", "mmer_se", "eval_mean", "eval_se", "wall_time_s_mean",
                 "paper_score", "paper_pm", "paper_source", "run_dirs"]
RUN_COLUMNS = ["task", "model", "label", "seed", "step", "status", "score", "last10_return", "validation_score",
               "mmer", "eval_mean", "eval_episodes", "wall_time_s", "run_dir"]
RUN_FIGURE_COLUMNS = ("score", "last10", "validation_score", "mmer", "eval", "eval_episodes", "wall")
"""The :func:`run_figure` names behind runs.csv's columns from ``score`` to ``wall_time_s``."""


def _num(x: float) -> str:
    return "" if not math.isfinite(x) else repr(float(x))


def write_csvs(groups: list[Group], out: Path) -> tuple[Path, Path]:
    results, runs = out / "results.csv", out / "runs.csv"
    with open(results, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(GROUP_COLUMNS)
        for g in groups:
            score, last10, val, best = g.stats("score"), g.stats("last10"), g.stats("validation_score"), g.stats("mmer")
            ev, wall = g.stats("eval"), g.stats("wall")
            steps = [r.step for r in g.runs]
            paper = g.paper or (math.nan, math.nan, "")
            writer.writerow([_family(g), g.task, json.dumps(g.env, sort_keys=True), g.model, g.label,
                             g.runs[0].config.get("algo", {}).get("name", ""), " ".join(str(r.seed) for r in g.runs),
                             score[2], min(steps), max(steps), _num(score[0]), _num(score[1]), _num(last10[0]),
                             _num(last10[1]), _num(val[0]), _num(val[1]), _num(best[0]), _num(best[1]), _num(ev[0]),
                             _num(ev[1]), _num(wall[0]), _num(paper[0]), _num(paper[1]), paper[2],
                             ";".join(str(r.path) for r in g.runs)])
    with open(runs, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(RUN_COLUMNS)
        for g in groups:
            for r in g.runs:
                status = (r.summary or {}).get("status", "running or stopped")
                figures = [_num(run_figure(r, what)) for what in RUN_FIGURE_COLUMNS]
                writer.writerow([g.task, g.model, g.label, r.seed, r.step, status, *figures, str(r.path)])
    return results, runs


# ----------------------------------------------------------------------------- figures
def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "task"


def mean_curve(runs: list[Run], points: int = 200,
               key: str = "episode_return") -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(steps, mean, se)`` of the runs' ``key`` (episode returns) interpolated on the steps all of them cover."""
    curves = [c for c in (r.curve(key) for r in runs) if c[0].size]
    if not curves:
        return None
    lo, hi = max(c[0][0] for c in curves), min(c[0][-1] for c in curves)
    if hi < lo:  # runs that do not overlap: use the union, each clamped at its ends
        lo, hi = min(c[0][0] for c in curves), max(c[0][-1] for c in curves)
    grid = np.linspace(lo, hi, points) if hi > lo else np.asarray([lo])
    ys = np.stack([np.interp(grid, x, y) for x, y in curves])
    se = ys.std(axis=0, ddof=1) / math.sqrt(len(ys)) if len(ys) > 1 else np.zeros_like(grid)
    return grid, ys.mean(axis=0), se


def _save(fig, base: Path) -> list[Path]:
    paths = [base.with_suffix(".png"), base.with_suffix(".svg")]
    fig.tight_layout()
    for path in paths:
        fig.savefig(path, dpi=120, bbox_inches="tight")  # "tight" keeps a legend placed below the axes
    return paths


def _legend(fig, ax, fontsize: int) -> None:
    """The legend inside ``ax`` when it is short (up to 3 entries of up to 40 characters), else below the figure,
    so that long run labels never cover the curves."""
    handles, labels = ax.get_legend_handles_labels()
    if not handles:
        return
    if len(labels) <= 3 and max(map(len, labels)) <= 40:
        ax.legend(fontsize=fontsize, loc="best")
    else:
        fig.legend(handles, labels, fontsize=fontsize, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=1,
                   frameon=False)


def plot_curves(groups: list[Group], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dpfrl.experiments.presets import REFERENCES

    written: list[Path] = []
    (out / "curves").mkdir(parents=True, exist_ok=True)
    for task in dict.fromkeys(g.task for g in groups):
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        try:
            tgroups = [gr for gr in groups if gr.task == task]
            for i, g in enumerate(tgroups):
                color = f"C{i % 10}"
                curve = mean_curve(g.runs)
                if curve is not None:
                    x, mean, se = curve
                    ax.plot(x, mean, color=color, linewidth=1.6, marker="o" if x.size == 1 else None,
                            label=f"{g.label} (n={len(g.runs)})")
                    ax.fill_between(x, mean - se, mean + se, color=color, alpha=0.25, linewidth=0)
                if g.paper is not None:
                    ax.axhline(g.paper[0], color=color, linestyle="--", linewidth=1.0, label=f"{g.label}, paper ({_fmt(g.paper[0])})")
            refs = REFERENCES.get(task, {}) if _preset_env(task, tgroups[0].env) else {}
            for j, (name, value) in enumerate(refs.items()):
                ax.axhline(value, color="0.5", linestyle=":" if j else "-.", linewidth=1.0, label=f"{name} ({value:g})")
            ax.set_xlabel("agent steps")
            ax.set_ylabel("episode return (mean over seeds ± s.e.)")
            ax.set_title(task)
            ax.grid(alpha=0.3)
            _legend(fig, ax, 8)
            written += _save(fig, out / "curves" / _slug(task))
        finally:
            plt.close(fig)
    return written


def _belief_metrics(groups: list[Group]) -> list[str]:
    logged = {k for g in groups for r in g.runs for row in r.metrics for k in row}
    return [m for m in BELIEF_METRICS if m in logged]


def plot_belief_curves(groups: list[Group], out: Path) -> list[Path]:
    """One figure per task with a panel per logged belief metric (:data:`BELIEF_METRICS`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[Path] = []
    for task in dict.fromkeys(g.task for g in groups):
        tgroups = [gr for gr in groups if gr.task == task]
        metrics = _belief_metrics(tgroups)
        if not metrics:
            continue
        (out / "curves").mkdir(parents=True, exist_ok=True)
        fig, axes = plt.subplots(1, len(metrics), figsize=(3.6 * len(metrics), 3.4), squeeze=False)
        try:
            for ax, metric in zip(axes[0], metrics, strict=True):
                for i, g in enumerate(tgroups):
                    curve = mean_curve(g.runs, key=metric)
                    if curve is not None:
                        x, mean, se = curve
                        ax.plot(x, mean, color=f"C{i % 10}", linewidth=1.4, label=g.label)
                        ax.fill_between(x, mean - se, mean + se, color=f"C{i % 10}", alpha=0.25, linewidth=0)
                ax.set_title(metric, fontsize=9)
                ax.set_xlabel("agent steps")
                ax.grid(alpha=0.3)
            _legend(fig, axes[0][0], 7)
            fig.suptitle(f"{task}: belief", fontsize=10)
            written += _save(fig, out / "curves" / f"{_slug(task)}_belief")
        finally:
            plt.close(fig)
    return written


def plot_mountain_hike(groups: list[Group], out: Path) -> list[Path]:
    """Final score against the noise length l, one line per model (and per other env options)."""
    hike = [g for g in groups if g.env.get("name") == "mountain-hike"]
    if not hike:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def others(g: Group) -> str:
        opts = {k: v for k, v in g.env.get("options", {}).items() if k != "noise_length"}
        return json.dumps(opts, sort_keys=True)

    variants = {others(g) for g in hike}
    lines: dict[tuple[str, str], list[tuple[float, float, float]]] = {}
    for g in hike:
        mean, se, n = g.stats("score")
        if n:
            l_value = float(g.env.get("options", {}).get("noise_length", 0))
            lines.setdefault((g.label, others(g)), []).append((l_value, mean, se if math.isfinite(se) else 0.0))
    fig, ax = plt.subplots(figsize=(5.6, 4.0))
    try:
        for (label, opts), pts in lines.items():
            pts.sort()
            arr = np.asarray(pts)
            name = label if len(variants) == 1 else f"{label} {opts}"
            ax.errorbar(arr[:, 0], arr[:, 1], yerr=arr[:, 2], marker="o", capsize=3, label=name)
        ax.set_xlabel("noise vector length l")
        ax.set_ylabel("final score (mean over seeds ± s.e.)")
        ax.set_title("Mountain Hike: final return against l")
        ax.grid(alpha=0.3)
        if lines:
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "no finished episodes yet", transform=ax.transAxes, ha="center")
        return _save(fig, out / "mountain_hike_final_vs_l")
    finally:
        plt.close(fig)


# ----------------------------------------------------------------------------- command
def _outputs(groups: list[Group], out: Path) -> list[Path]:
    paths = [out / "results.md", out / "results.csv", out / "runs.csv"]
    for task in dict.fromkeys(g.task for g in groups):
        paths += [out / "curves" / f"{_slug(task)}.png", out / "curves" / f"{_slug(task)}.svg"]
        if _belief_metrics([g for g in groups if g.task == task]):
            paths += [out / "curves" / f"{_slug(task)}_belief.png", out / "curves" / f"{_slug(task)}_belief.svg"]
    if any(g.env.get("name") == "mountain-hike" for g in groups):
        paths += [out / "mountain_hike_final_vs_l.png", out / "mountain_hike_final_vs_l.svg"]
    return paths


def collect(paths: list[Path]) -> list[Group]:
    """The groups of the runs under ``paths``; runs without any metrics line yet are left out (said on stderr)."""
    runs = []
    for path in find_runs(paths):
        run = load_run(path)
        if run.metrics:
            runs.append(run)
        else:
            print(f"dpfrl report: note: {path} has no metrics yet; left out", file=sys.stderr)
    if not runs:
        raise ReportError("no results: the run directories found have no metrics lines yet")
    return build_groups(runs)


def write_report(paths: list[Path], out: Path, overwrite: bool = False) -> list[Path]:
    """Write every table and figure for the runs under ``paths`` into ``out``; returns the files written."""
    groups = collect(paths)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} is a file; choose a directory")
    planned = _outputs(groups, out)
    existing = [p for p in planned if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{existing[0]} exists; pass --overwrite or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.md").write_text(markdown(groups) + "\n")
    written = [out / "results.md", *write_csvs(groups, out)]
    written += plot_curves(groups, out)
    written += plot_belief_curves(groups, out)
    written += plot_mountain_hike(groups, out)
    return written


def add_parser(subparsers):
    r = subparsers.add_parser(
        "report", help="tables (Markdown, CSV) and figures over runs or a sweep directory",
        description="Find run directories (config.json + metrics.jsonl) under the given paths, group them by task "
                    "and model, and write the paper-style tables (mean ± standard error over seeds of the final "
                    "score, the paper's number beside ours), learning curves and the Mountain Hike figure.")
    r.add_argument("paths", type=Path, nargs="+", metavar="RUN_OR_SWEEP_DIR", help="run directories or directories above them")
    r.add_argument("--out", type=Path, required=True, metavar="DIR", help="where to write the report")
    r.add_argument("--overwrite", action="store_true", help="replace report files already in --out")
    r.set_defaults(func=cmd_report)
    return r


def cmd_report(args) -> int:
    written = write_report(args.paths, args.out, args.overwrite)
    print(f"report: {len(written)} files in {args.out}: {', '.join(str(p.relative_to(args.out)) for p in written)}")
    return 0
