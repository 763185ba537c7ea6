"""The report's tables: results.md (one table per task family and figure, with the paper's number beside ours)
and results.csv and runs.csv (the same figures per group and per run)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from dpfrl.experiments.report.groups import Group
from dpfrl.experiments.report.runs import run_figure

__all__ = ["GROUP_COLUMNS", "MMER_CAPTION", "PAPER_CAPTION", "RUN_COLUMNS", "RUN_FIGURE_COLUMNS", "SCORE_CAPTION", "format_number",
           "markdown", "write_csvs"]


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


def format_number(x: float) -> str:
    """``x`` for a table: ``n/a`` when not finite, from 1,000 on without decimals (with separators), else two
    decimals."""
    if not math.isfinite(x):
        return "n/a"
    return f"{x:,.0f}" if abs(x) >= 1000 else f"{x:.2f}"


def _cell(mean: float, se: float, n: int) -> str:
    """A table cell: ``mean ± se (n)``, or ``n/a`` without values."""
    return "n/a" if n == 0 else f"{format_number(mean)} ± {format_number(se)} ({n})"


def _family(group: Group) -> str:
    """The task family whose table the group is in (Flickering Atari, Mountain Hike, POPGym, else the env name)."""
    env = group.env
    if env.get("name") == "flickering-atari":
        return "Natural Flickering Atari" if env.get("options", {}).get("natural") else "Flickering Atari"
    if env.get("name") == "mountain-hike":
        return "Mountain Hike"
    if group.runs[0].is_popgym:
        return "POPGym"
    return str(env.get("name", "other"))


def _steps(groups: list[Group]) -> str:
    """The agent steps of the groups' runs: one number, or the range."""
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
        for title, what in _family_tables(fgroups):
            lines += [f"## {family}: {title}", ""]
            if what == "mmer":
                lines += [MMER_CAPTION, ""]
            lines += _table(fgroups, what)
            lines.append("")
    return "\n".join(lines)


def _family_tables(groups: list[Group]) -> list[tuple[str, str]]:
    """``(title, figure)`` of each table of a task family: the final score, the last-10% return, and the
    validation score, MMER, final evaluation and wall-clock where its runs have them."""
    tables = [("final score", "score"), ("last-10% episode return", "last10")]
    if any(g.has_validation for g in groups):
        tables.append(("validation final score (held-out backgrounds)", "validation_score"))
    if any(r.is_popgym for g in groups for r in g.runs):
        tables.append(("MMER (max over training of the mean episodic return)", "mmer"))
    if any(g.stats("eval")[2] for g in groups):
        tables.append(("final evaluation return (summary.json)", "eval"))
    if any(g.stats("wall")[2] for g in groups):
        tables.append(("training wall-clock in seconds (summary.json)", "wall"))
    return tables


def _table(groups: list[Group], what: str) -> list[str]:
    """The Markdown lines of one table of figure ``what``: a row per task, a column per label (and the paper's
    number beside the final score where there is one)."""
    labels = list(dict.fromkeys(g.label for g in groups))
    with_paper = {g.label for g in groups if g.paper is not None} if what == "score" else set()
    header = ["task", "steps"]
    for label in labels:
        header += [label, f"{label} (paper)"] if label in with_paper else [label]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for task in dict.fromkeys(g.task for g in groups):
        row_groups = [g for g in groups if g.task == task]
        row = [task, _steps(row_groups)]
        for label in labels:
            found = next((g for g in row_groups if g.label == label), None)
            row.append("" if found is None else _cell(*found.stats(what)))
            if label in with_paper:
                row.append(_paper_cell(found))
        lines.append("| " + " | ".join(row) + " |")
    return lines


def _paper_cell(group: Group | None) -> str:
    """The paper's number of a group, ``mean ± pm``; empty where there is none."""
    if group is None or group.paper is None:
        return ""
    return f"{format_number(group.paper[0])} ± {format_number(group.paper[1])}"


GROUP_COLUMNS = ["family", "task", "env", "model", "label", "algo", "seeds", "n", "steps_min", "steps_max",
                 "score_mean", "score_se", "last10_return_mean", "last10_return_se", "validation_score_mean",
                 "validation_score_se", "mmer_mean", "mmer_se", "eval_mean", "eval_se", "wall_time_s_mean",
                 "paper_score", "paper_pm", "paper_source", "run_dirs"]
RUN_COLUMNS = ["task", "model", "label", "seed", "step", "status", "score", "last10_return", "validation_score",
               "mmer", "eval_mean", "eval_episodes", "wall_time_s", "run_dir"]
RUN_FIGURE_COLUMNS = ("score", "last10", "validation_score", "mmer", "eval", "eval_episodes", "wall")
"""The :func:`run_figure` names behind runs.csv's columns from ``score`` to ``wall_time_s``."""


def _num(x: float) -> str:
    """``x`` for a CSV cell: empty when not finite."""
    return "" if not math.isfinite(x) else repr(float(x))


def write_csvs(groups: list[Group], out: Path) -> tuple[Path, Path]:
    """results.csv (one row per group) and runs.csv (one row per run) in ``out``; their paths."""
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
