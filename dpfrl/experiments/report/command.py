"""``dpfrl report``: the command, and :func:`write_report`, which writes every table and figure for the runs
under the given paths."""

from __future__ import annotations

import sys
from pathlib import Path

from dpfrl.experiments.report.figures import logged_belief_metrics, plot_belief_curves, plot_curves, plot_mountain_hike, task_slug
from dpfrl.experiments.report.groups import Group, build_groups
from dpfrl.experiments.report.runs import ReportError, find_runs, load_run
from dpfrl.experiments.report.tables import markdown, write_csvs

__all__ = ["add_parser", "cmd_report", "collect", "write_report"]


def _outputs(groups: list[Group], out: Path) -> list[Path]:
    """The files a report of ``groups`` writes into ``out``."""
    paths = [out / "results.md", out / "results.csv", out / "runs.csv"]
    for task in dict.fromkeys(g.task for g in groups):
        paths += [out / "curves" / f"{task_slug(task)}.png", out / "curves" / f"{task_slug(task)}.svg"]
        if logged_belief_metrics([g for g in groups if g.task == task]):
            paths += [out / "curves" / f"{task_slug(task)}_belief.png", out / "curves" / f"{task_slug(task)}_belief.svg"]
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
    """The ``dpfrl report`` sub-command and its flags."""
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
    """Write the report and list the files written."""
    written = write_report(args.paths, args.out, args.overwrite)
    print(f"report: {len(written)} files in {args.out}: {', '.join(str(p.relative_to(args.out)) for p in written)}")
    return 0
