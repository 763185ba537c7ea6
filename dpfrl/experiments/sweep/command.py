"""``dpfrl sweep``: the command's flags and :func:`cmd_sweep`, which plans the trials, says what happens to each
and runs the pending ones."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from dpfrl.errors import EXIT_INTERRUPTED, ConfigError
from dpfrl.experiments.run_dir import check_run_dir
from dpfrl.experiments.sweep.executors import import_ray, run_ray, run_sequential
from dpfrl.experiments.sweep.grid import Trial, expand, grid_from_args
from dpfrl.experiments.sweep.trials import trial_state

__all__ = ["add_parser", "cmd_sweep"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """The ``dpfrl sweep`` sub-command and its flags."""
    s = subparsers.add_parser(
        "sweep", help="a grid of runs (presets x models x seeds x overrides) as Ray Tune trials",
        description="Run a grid of presets x models x seeds (x --vary values) as Ray Tune trials, one run directory "
                    "OUT/<preset>/<model>/s<seed>[/<vary-tag>] per trial, laid out as `dpfrl train` lays it out. "
                    "Re-running skips finished trials and resumes interrupted ones from their checkpoints.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--grid", type=Path, metavar="FILE",
                   help="YAML/TOML/JSON grid with keys presets, models, seeds, total_steps, overrides (mapping or "
                        "list of KEY=VALUE), vary (KEY: [values]), algo, budget_scale; flags override it")
    s.add_argument("--preset", dest="presets", action="append", default=[], metavar="P", help="a preset (repeatable)")
    s.add_argument("--models", help="comma-separated model names (see `dpfrl models`); default dpfrl")
    s.add_argument("--seeds", help="comma-separated seeds, e.g. 0,1,2; default 0")
    s.add_argument("--algo", help="a2c (paper) or ppo, for every trial")
    s.add_argument("--total-steps", type=int, help="agent steps per trial (default: the preset's)")
    s.add_argument("--budget-scale", type=float, metavar="X",
                   help="multiply the presets' total_steps (and log/checkpoint intervals) by X, e.g. 0.01")
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override for every trial (skipped for models that do not use it, e.g. belief options for gru)")
    s.add_argument("--vary", action="append", default=[], metavar="KEY=[V1,V2]",
                   help="a grid axis over a config key (JSON list), e.g. --vary 'algo.lr=[1e-4,3e-4]'")
    s.add_argument("--out", type=Path, required=True, metavar="DIR", help="sweep directory")
    s.add_argument("--device", help="cpu, cuda or cuda:N (default cpu; cuda when --gpus-per-trial > 0)")
    s.add_argument("--address", help="join the Ray cluster at this address (e.g. auto or ray://head:10001); "
                                     "default: start Ray on this machine")
    s.add_argument("--cpus-per-trial", type=float, default=1.0, help="Ray CPUs per trial (fractions allowed)")
    s.add_argument("--gpus-per-trial", type=float, default=0.0, help="Ray GPUs per trial (fractions allowed)")
    s.add_argument("--max-concurrent", type=int, default=0, help="at most this many trials at once (0: as resources allow)")
    s.add_argument("--local-sequential", action="store_true", help="no Ray: run the trials one by one in this process")
    s.add_argument("--dry-run", action="store_true", help="print the trials and what would happen to each, run nothing")
    s.add_argument("--verbose", action="store_true", help="show Ray's and the trials' own output")
    s.set_defaults(func=cmd_sweep)
    return s


def cmd_sweep(args) -> int:
    """Plan the sweep's trials, say what happens to each, and run the pending ones; 0, 3 when a trial was
    interrupted, 1 when one failed."""
    _check_flags(args)
    if not (args.local_sequential or args.dry_run):
        import_ray()  # say how to install it before resolving anything
    device = args.device or ("cuda" if args.gpus_per_trial > 0 else None)
    trials = expand(grid_from_args(args), args.out, device)
    states = {t.name: trial_state(t.run_dir, t.config) for t in trials}
    for trial in trials:  # a trial directory holding someone else's files fails here, in Ray mode too
        if states[trial.name] == "new":
            check_run_dir(trial.run_dir, overwrite=True)
    _print_plan(trials, states, args.out)
    pending = [t for t in trials if states[t.name] != "finished"]
    if args.dry_run or not pending:
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    results = run_sequential(pending) if args.local_sequential else run_ray(pending, args.out, args)
    return _print_results(results, args.out)


def _check_flags(args) -> None:
    """Refuse resources out of range and Ray options with --local-sequential (one line each)."""
    for name in ("cpus_per_trial", "gpus_per_trial"):
        value = getattr(args, name)
        if not math.isfinite(value) or value < 0 or (name == "cpus_per_trial" and value <= 0):
            raise ConfigError(f"--{name.replace('_', '-')}: expected a number > 0 (>= 0 for GPUs), got {value}")
    if args.max_concurrent < 0:
        raise ConfigError(f"--max-concurrent: expected >= 0, got {args.max_concurrent}")
    if args.local_sequential and (args.address or args.gpus_per_trial):
        raise ConfigError("--local-sequential runs without Ray: drop --address/--gpus-per-trial (use --device)")


def _print_plan(trials: list[Trial], states: dict[str, str], out: Path) -> None:
    """One line per trial (its state, name, budget and the overrides it leaves out), then the counts."""
    for trial in trials:
        dropped = f" (not applied, unused by {trial.model}: {', '.join(trial.dropped)})" if trial.dropped else ""
        print(f"{states[trial.name]:>8}  {trial.name}  {trial.config.total_steps} steps{dropped}")
    counts = {s: list(states.values()).count(s) for s in ("finished", "resume", "new")}
    print(f"sweep {out}: {len(trials)} trials: {counts['finished']} finished (skipped), {counts['resume']} to resume, "
          f"{counts['new']} new")


def _print_results(results: list[dict[str, Any]], out: Path) -> int:
    """One line per trial run (failures on stderr) and how to report the sweep; the sweep's exit code."""
    failed = 0
    for r in results:
        if r.get("status") == "failed":
            failed += 1
            print(f"  failed  {r['trial']}: {r.get('error', 'see its run directory')}", file=sys.stderr)
        elif r.get("step") is None:
            print(f"{r.get('status', '?'):>8}  {r['trial']}  (stopped before it reported)")
        else:
            score = r.get("score")
            print(f"{r.get('status', '?'):>8}  {r['trial']}  step {r.get('step')}  score "
                  f"{'n/a' if score is None else f'{score:.2f}'}")
    interrupted = any(r.get("status") == "interrupted" for r in results)
    if interrupted:
        print("interrupted; run the same command again to resume")
    print(f"report: dpfrl report {out} --out {out / 'report'}")
    return 1 if failed else EXIT_INTERRUPTED if interrupted else 0
