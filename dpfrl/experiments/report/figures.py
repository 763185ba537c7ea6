"""The report's figures: learning curves per task (``curves/<task>``), the logged belief metrics per task
(``curves/<task>_belief``) and Mountain Hike's final score against the noise length l."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from dpfrl.experiments.report.groups import Group, is_preset_env
from dpfrl.experiments.report.runs import Run
from dpfrl.experiments.report.tables import format_number

__all__ = ["BELIEF_METRICS", "logged_belief_metrics", "mean_curve", "plot_belief_curves", "plot_curves", "plot_mountain_hike",
           "task_slug"]


BELIEF_METRICS = ("ess", "ess_before_resampling", "particle_spread", "transition_std", "logweight_spread")
"""The metrics.jsonl keys plotted in the belief figure (``curves/<task>_belief``)."""


def task_slug(text: str) -> str:
    """``text`` as a file name: runs of other characters than letters, digits, ``.``, ``_`` and ``-`` as ``_``."""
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
    """``fig`` as ``base``.png and ``base``.svg; the two paths."""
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
    """One learning-curve figure per task (``curves/<task>``): each group's mean episode return ± standard error,
    the paper's numbers and the task's reference returns as lines."""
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
                    ax.axhline(g.paper[0], color=color, linestyle="--", linewidth=1.0,
                               label=f"{g.label}, paper ({format_number(g.paper[0])})")
            refs = REFERENCES.get(task, {}) if is_preset_env(task, tgroups[0].env) else {}
            for j, (name, value) in enumerate(refs.items()):
                ax.axhline(value, color="0.5", linestyle=":" if j else "-.", linewidth=1.0, label=f"{name} ({value:g})")
            ax.set_xlabel("agent steps")
            ax.set_ylabel("episode return (mean over seeds ± s.e.)")
            ax.set_title(task)
            ax.grid(alpha=0.3)
            _legend(fig, ax, 8)
            written += _save(fig, out / "curves" / task_slug(task))
        finally:
            plt.close(fig)
    return written


def logged_belief_metrics(groups: list[Group]) -> list[str]:
    """The :data:`BELIEF_METRICS` that the groups' runs logged, in that order."""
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
        metrics = logged_belief_metrics(tgroups)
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
            written += _save(fig, out / "curves" / f"{task_slug(task)}_belief")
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
