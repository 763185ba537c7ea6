"""``dpfrl sweep``: a grid of runs (presets x models x seeds x varied overrides) as Ray Tune trials.

Each trial is one ordinary run directory, ``OUT/<preset>/<model>/s<seed>[/<vary-tag>]``, trained by the same
code as ``dpfrl train`` (:func:`dpfrl.experiments.lifecycle.run_training`), so every trial has the usual config.json, metrics.jsonl,
tb/, checkpoints/last.pt, summary.json and learning_curve.png. Running the same sweep again skips the
finished trials (summary.json says ``finished`` at ``step >= total_steps``), resumes the interrupted ones
from their checkpoints and starts the rest; a run directory whose env, model, algo or seed differ from the
trial's is refused before anything runs.

Ray (``pip install 'dpfrl[ray]'``) is optional: ``--local-sequential`` runs the trials one after another in
this process. With Ray, each trial is a Tune function trainable wrapping our trainer; it reports its final
metrics with ``ray.tune.report``. ``ray.init()`` starts a local Ray unless ``--address`` names a cluster.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import os
import re
import sys
from pathlib import Path
from typing import Any

from dpfrl.checks import check_int, check_number, is_int
from dpfrl.errors import EXIT_FINISHED, EXIT_INTERRUPTED, ConfigError
from dpfrl.experiments.lifecycle import run_training
from dpfrl.experiments.run_dir import check_run_dir, config_fields, differing_part, read_json
from dpfrl.experiments.runspec import RunSpec, resolve_config
from dpfrl.training.config import TrainConfig, config_from_dict, stored_config

__all__ = ["Grid", "Trial", "add_parser", "cmd_sweep", "expand", "load_grid_file", "ray_trial_result", "run_trial"]

GRID_KEYS = ("presets", "models", "seeds", "total_steps", "overrides", "vary", "algo", "budget_scale")
RAY_HINT = "dpfrl sweep needs Ray: pip install 'dpfrl[ray]' (or run the grid in this process with --local-sequential)"


class RayMissingError(ConfigError):
    """Ray Tune is not installed."""


# ----------------------------------------------------------------------------- the grid
@dataclasses.dataclass(frozen=True)
class Grid:
    """What a sweep runs: every combination of presets, models, seeds and the ``vary`` values."""

    presets: tuple[str, ...]
    models: tuple[str, ...] = ("dpfrl",)
    seeds: tuple[int, ...] = (0,)
    total_steps: int | None = None
    overrides: tuple[str, ...] = ()
    """``key=value`` applied to every trial (to the models it applies to; see :func:`expand`)."""
    vary: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    """``(key, values)`` axes of the grid; each combination is one more sub-directory level."""
    algo: str | None = None
    budget_scale: float | None = None


@dataclasses.dataclass(frozen=True)
class Trial:
    preset: str
    model: str
    seed: int
    tag: str
    run_dir: Path
    config: TrainConfig
    dropped: tuple[str, ...] = ()
    """Shared overrides not applied to this trial because its model does not use them."""

    @property
    def name(self) -> str:
        return "/".join(p for p in (self.preset, self.model, f"s{self.seed}", self.tag) if p)

    def params(self, cpus: float) -> dict[str, Any]:
        """What a worker needs (JSON-able): the resolved config, not the flags."""
        return {"name": self.name, "preset": self.preset, "run_dir": str(self.run_dir.resolve()),
                "config": self.config.to_dict(), "cpus": cpus}


def _as_list(path: str, key: str, value: Any, kind: type) -> list[Any]:
    if isinstance(value, str) and kind is str:
        value = [v for v in value.split(",") if v]
    elif is_int(value, kind):
        value = [value]
    if not isinstance(value, list) or not value or not all(is_int(v, kind) for v in value):
        raise ConfigError(f"{path}: {key}: expected a non-empty list of {kind.__name__}s, got {value!r}")
    return value


def _flatten(mapping: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out = []
    for key, value in mapping.items():
        if isinstance(value, dict) and value:
            out.extend(_flatten(value, f"{prefix}{key}."))
        else:
            out.append((f"{prefix}{key}", value))
    return out


def _overrides(path: str, value: Any) -> list[str]:
    if isinstance(value, dict):
        return [f"{k}={json.dumps(v)}" for k, v in _flatten(value)]
    if isinstance(value, list) and all(isinstance(v, str) and "=" in v for v in value):
        return list(value)
    raise ConfigError(f"{path}: overrides: expected a mapping or a list of KEY=VALUE strings, got {value!r}")


def _vary(path: str, value: Any) -> list[tuple[str, tuple[Any, ...]]]:
    if not isinstance(value, dict):
        raise ConfigError(f"{path}: vary: expected a mapping of KEY: [values], got {value!r}")
    out = []
    for key, values in _flatten(value):
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{path}: vary: {key}: expected a non-empty list of values, got {values!r}")
        out.append((key, tuple(values)))
    return out


def load_grid_file(path: Path) -> dict[str, Any]:
    """The keys of a YAML, TOML or JSON grid file, checked (unknown keys and bad values raise ConfigError)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--grid {path}: no such file")
    text = path.read_text()
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            try:
                import tomllib
            except ImportError:  # Python 3.10
                try:
                    import tomli as tomllib  # type: ignore[no-redef]
                except ImportError:
                    raise ConfigError(f"--grid {path}: TOML needs Python 3.11+ or `pip install tomli`; "
                                      f"or write the grid as JSON") from None
            data = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            try:
                import yaml
            except ImportError:
                raise ConfigError(f"--grid {path}: YAML needs PyYAML: pip install pyyaml (or 'dpfrl[ray]'), "
                                  f"or write the grid as TOML or JSON") from None
            data = yaml.safe_load(text)
        elif suffix == ".json":
            data = json.loads(text)
        else:
            raise ConfigError(f"--grid {path}: expected a .yaml, .yml, .toml or .json file")
    except ConfigError:
        raise
    except Exception as exc:  # parser errors of any of the three formats
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"--grid {path}: not valid {suffix[1:].upper()}: {first}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--grid {path}: expected a mapping of {', '.join(GRID_KEYS)}")
    unknown = sorted(set(data) - set(GRID_KEYS))
    if unknown:
        raise ConfigError(f"--grid {path}: unknown key {unknown[0]!r}; known keys: {', '.join(GRID_KEYS)}")
    out: dict[str, Any] = {}
    p = str(path)
    if "presets" in data:
        out["presets"] = _as_list(p, "presets", data["presets"], str)
    if "models" in data:
        out["models"] = _as_list(p, "models", data["models"], str)
    if "seeds" in data:
        out["seeds"] = _as_list(p, "seeds", data["seeds"], int)
    if "total_steps" in data:
        steps = data["total_steps"]
        check_int(f"{p}: total_steps", steps, 1)
        out["total_steps"] = steps
    if "algo" in data:
        if not isinstance(data["algo"], str):
            raise ConfigError(f"{p}: algo: expected a string (a2c or ppo), got {data['algo']!r}")
        out["algo"] = data["algo"]
    if "budget_scale" in data:
        scale = data["budget_scale"]
        check_number(f"{p}: budget_scale", scale, lambda v: v > 0, expected="a number > 0", finite=False)
        out["budget_scale"] = float(scale)
    if "overrides" in data:
        out["overrides"] = _overrides(p, data["overrides"])
    if "vary" in data:
        out["vary"] = _vary(p, data["vary"])
    return out


def _parse_vary_flag(item: str) -> tuple[str, tuple[Any, ...]]:
    key, sep, raw = item.partition("=")
    try:
        values = json.loads(raw) if sep else None
    except json.JSONDecodeError:
        values = None
    if not key.strip() or not isinstance(values, list) or not values:
        raise ConfigError(f"--vary {item!r}: expected KEY=[v1,v2,...] (a JSON list), e.g. --vary 'algo.lr=[1e-4,3e-4]'")
    return key.strip(), tuple(values)


def grid_from_args(args) -> Grid:
    """The grid of ``--grid FILE`` with the flags on top (flags win; ``--set``/``--vary`` add to the file's)."""
    data = load_grid_file(args.grid) if args.grid is not None else {}
    if args.presets:
        data["presets"] = list(args.presets)
    if args.models is not None:
        data["models"] = _as_list("--models", "models", args.models, str)
    if args.seeds is not None:
        try:
            data["seeds"] = [int(s) for s in args.seeds.split(",") if s.strip()]
        except ValueError:
            raise ConfigError(f"--seeds: expected comma-separated integers, e.g. 0,1,2, got {args.seeds!r}") from None
    if args.total_steps is not None:  # a flag replaces the file's budget of either kind
        data.pop("budget_scale", None)
    if args.budget_scale is not None:
        data.pop("total_steps", None)
    for key in ("total_steps", "algo", "budget_scale"):
        if getattr(args, key) is not None:
            data[key] = getattr(args, key)
    data["overrides"] = [*data.get("overrides", []), *args.overrides]
    data["vary"] = [*data.get("vary", []), *(_parse_vary_flag(v) for v in args.vary)]
    if not data.get("presets"):
        raise ConfigError("no presets: pass --preset P (repeatable) or a --grid file with presets (see `dpfrl presets`)")
    if not data.get("seeds", [0]):
        raise ConfigError("--seeds: expected at least one seed")
    keys = [k for k, _ in data["vary"]]
    if len(set(keys)) != len(keys):
        raise ConfigError(f"vary: key {next(k for k in keys if keys.count(k) > 1)!r} given twice")
    return Grid(presets=tuple(data["presets"]), models=tuple(data.get("models", ["dpfrl"])),
                seeds=tuple(data.get("seeds", [0])), total_steps=data.get("total_steps"),
                overrides=tuple(data["overrides"]), vary=tuple(data["vary"]), algo=data.get("algo"),
                budget_scale=data.get("budget_scale"))


def _tag(assignment: tuple[tuple[str, Any], ...]) -> str:
    parts = []
    for key, value in assignment:
        text = value if isinstance(value, str) else json.dumps(value, separators=(",", ":"))
        parts.append(f"{key}={text}")
    return re.sub(r"[^A-Za-z0-9._=,+-]", "_", ",".join(parts))


def _applicable(preset: str, model: str, algo: str | None, overrides: tuple[str, ...]) -> tuple[list[str], list[str]]:
    """Split shared overrides into those the model uses and those it does not (e.g. belief options for gru)."""
    from dpfrl.experiments.models import inapplicable_options
    from dpfrl.experiments.presets import resolve

    unused = {f"model.{k}" for k in inapplicable_options(resolve(preset, model, algo).model)}
    keep: list[str] = []
    dropped: list[str] = []
    for item in overrides:
        (dropped if item.split("=", 1)[0].strip() in unused else keep).append(item)
    return keep, dropped


def _check_env_options(config: TrainConfig) -> None:
    """Unknown env options fail when the sweep is planned, not in a worker hours later."""
    from dpfrl.envs.factory import check_options, env_class

    if not config.env.name.startswith("gym:"):
        check_options(env_class(config.env.name), config.env.options, config.env.name)


def expand(grid: Grid, out: Path, device: str | None = None) -> list[Trial]:
    """Every trial of ``grid`` under ``out``, with its config resolved exactly as ``dpfrl train`` resolves it.

    A shared override a model does not use (``model.belief.*`` for gru) is left out of that model's trials and
    listed in ``Trial.dropped``; a varied key is always applied, so varying an unused option is an error.
    """
    keys = [k for k, _ in grid.vary]
    combos = list(itertools.product(*(v for _, v in grid.vary))) if grid.vary else [()]
    trials = []
    for preset, model, seed, combo in itertools.product(grid.presets, grid.models, grid.seeds, combos):
        keep, dropped = _applicable(preset, model, grid.algo, grid.overrides)
        assignment = tuple(zip(keys, combo, strict=True))
        varied = [f"{k}={json.dumps(v)}" for k, v in assignment]
        spec = RunSpec(preset, model, grid.algo, seed, grid.total_steps, grid.budget_scale, device, tuple(keep + varied))
        config = resolve_config(spec)
        _check_env_options(config)
        tag = _tag(assignment)
        run_dir = Path(out) / preset / model / f"s{seed}" / tag if tag else Path(out) / preset / model / f"s{seed}"
        trials.append(Trial(preset, model, seed, tag, run_dir, config, tuple(dropped)))
    names = [t.run_dir for t in trials]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ConfigError(f"two trials share the run directory {dup}; list each preset, model and seed once")
    return trials


# ----------------------------------------------------------------------------- trial state
TRIAL_PARTS = ("env", "model", "algo", "seed")
"""The config sections in which a run directory's run must equal its trial's."""


def trial_state(run_dir: Path, config: TrainConfig) -> str:
    """``finished`` (skip), ``resume`` (checkpoint, not finished) or ``new``; refuses a foreign run directory."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise FileExistsError(f"{run_dir} is a file, not a run directory; remove it or use another --out")
    saved = read_json(run_dir / "config.json")
    if saved is not None:
        _check_same_trial(run_dir, saved, config)
    summary = read_json(run_dir / "summary.json")
    if summary is not None and summary.get("status") == "finished" and int(summary.get("step", 0)) >= config.total_steps:
        return "finished"
    if (run_dir / "checkpoints" / "last.pt").exists():
        return "resume"
    return "new"


def _check_same_trial(run_dir: Path, fields: dict[str, Any], config: TrainConfig) -> None:
    """Refuse a run directory whose config.json (``fields``) is not this trial's run."""
    try:
        saved = stored_config(config_fields(fields))
    except ConfigError as exc:
        raise ConfigError(f"{run_dir}/config.json: unreadable config ({exc}); remove the directory or use another --out") from None
    part = differing_part(saved, config, TRIAL_PARTS)
    if part is not None:
        raise ConfigError(f"{run_dir} holds a run whose {part} config differs from this sweep's trial; "
                          f"remove it or use another --out")


def run_trial(params: dict[str, Any]) -> dict[str, Any]:
    """Train one trial to its budget (skip, resume or start); returns its final metrics. Runs in Ray workers."""
    from dpfrl.training.checkpoint import load_checkpoint

    config = config_from_dict(TrainConfig, params["config"])
    run_dir = Path(params["run_dir"])
    state = trial_state(run_dir, config)
    code = 0
    if state != "finished":
        if not config.torch_threads and params.get("cpus"):  # a Ray trial uses its CPUs, not the whole node's
            import torch

            torch.set_num_threads(max(1, int(params["cpus"])))
        resume = load_checkpoint(run_dir) if state == "resume" else None
        code = run_training(config, run_dir, resume, False, params["preset"], overwrite=resume is None)
    summary = read_json(run_dir / "summary.json") or {}
    status = summary.get("status", "failed") if code in (EXIT_FINISHED, EXIT_INTERRUPTED) else "failed"
    return {"trial": params["name"], "run_dir": str(run_dir), "action": {"finished": "skipped", "resume": "resumed"}.get(state, "new"),
            "status": status, "step": summary.get("step"), "score": summary.get("score"),
            "episode_return": summary.get("episode_return")}


def _tune_trainable(config: dict[str, Any]) -> None:
    """The Tune function trainable: one grid point ``config["trial"]`` (from :meth:`Trial.params`)."""
    from ray import tune

    tune.report(run_trial(config["trial"]))


def _trial_dirname(trial) -> str:
    """Tune's own (small) trial directory under OUT/.ray: named after our trial, not its whole config."""
    return re.sub(r"[^A-Za-z0-9._=,+-]", "_", trial.config["trial"]["name"]) + f"-{trial.trial_id}"


# ----------------------------------------------------------------------------- executors
def _import_ray():
    try:
        import ray
        from ray import tune
    except ImportError:
        raise RayMissingError(RAY_HINT) from None
    if not hasattr(tune, "RunConfig"):  # ray.tune.report(dict) and ray.tune.RunConfig came with Ray 2.41
        raise RayMissingError(f"dpfrl sweep needs Ray 2.41 or later (found {ray.__version__}): pip install -U 'dpfrl[ray]'")
    return ray, tune


def run_ray(trials: list[Trial], out: Path, args) -> list[dict[str, Any]]:
    """All ``trials`` as Ray Tune trials; the final metrics of each (an ``error`` entry for a failed one)."""
    import logging
    import time

    ray, tune = _import_ray()
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if not args.verbose:
        os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # the classic reporter, silent at verbose=0
    started = False
    if not ray.is_initialized():
        ray.init(address=args.address, include_dashboard=False, log_to_driver=args.verbose,
                 logging_level=logging.INFO if args.verbose else logging.WARNING)
        started = True
    try:
        tuner = tune.Tuner(
            tune.with_resources(_tune_trainable, {"cpu": args.cpus_per_trial, "gpu": args.gpus_per_trial}),
            param_space={"trial": tune.grid_search([t.params(args.cpus_per_trial) for t in trials])},
            tune_config=tune.TuneConfig(num_samples=1, max_concurrent_trials=args.max_concurrent or None,
                                        reuse_actors=True, trial_dirname_creator=_trial_dirname),
            run_config=tune.RunConfig(name=f"sweep-{time.strftime('%Y%m%d-%H%M%S')}",
                                      storage_path=str((Path(out) / ".ray").resolve()), verbose=1 if args.verbose else 0),
        )
        grid = tuner.fit()
        return [ray_trial_result(grid[i], i) for i in range(len(grid))]
    finally:
        if started:
            ray.shutdown()


def ray_trial_result(result, index: int) -> dict[str, Any]:
    """Our summary of one Tune result: its reported metrics; ``failed`` with the error's last line; or
    ``interrupted`` when it reported nothing (Tune stopped it, or never started it, on Ctrl-C/SIGTERM)."""
    name = ((result.config or {}).get("trial") or {}).get("name", f"trial {index}")
    if result.error is not None:
        lines = [line for line in str(result.error).strip().splitlines() if line.strip()]
        return {"trial": name, "status": "failed", "error": lines[-1] if lines else type(result.error).__name__}
    metrics = result.metrics or {}
    if "status" not in metrics:
        return {"trial": name, "status": "interrupted", "step": None}
    return {**metrics, "trial": name}


def run_sequential(trials: list[Trial]) -> list[dict[str, Any]]:
    """The trials one after another in this process; stops after a trial interrupted by Ctrl-C/SIGTERM."""
    results = []
    for trial in trials:
        result = run_trial(trial.params(0))  # cpus 0: torch keeps its thread count
        results.append(result)
        if result["status"] == "interrupted":
            break
    return results


# ----------------------------------------------------------------------------- command
def add_parser(subparsers) -> argparse.ArgumentParser:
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
    for name in ("cpus_per_trial", "gpus_per_trial"):
        value = getattr(args, name)
        if not math.isfinite(value) or value < 0 or (name == "cpus_per_trial" and value <= 0):
            raise ConfigError(f"--{name.replace('_', '-')}: expected a number > 0 (>= 0 for GPUs), got {value}")
    if args.max_concurrent < 0:
        raise ConfigError(f"--max-concurrent: expected >= 0, got {args.max_concurrent}")
    if args.local_sequential and (args.address or args.gpus_per_trial):
        raise ConfigError("--local-sequential runs without Ray: drop --address/--gpus-per-trial (use --device)")
    if not (args.local_sequential or args.dry_run):
        _import_ray()  # say how to install it before resolving anything
    device = args.device or ("cuda" if args.gpus_per_trial > 0 else None)
    trials = expand(grid_from_args(args), args.out, device)
    states = {t.name: trial_state(t.run_dir, t.config) for t in trials}
    for trial in trials:  # a trial directory holding someone else's files fails here, in Ray mode too
        if states[trial.name] == "new":
            check_run_dir(trial.run_dir, overwrite=True)
    for trial in trials:
        dropped = f" (not applied, unused by {trial.model}: {', '.join(trial.dropped)})" if trial.dropped else ""
        print(f"{states[trial.name]:>8}  {trial.name}  {trial.config.total_steps} steps{dropped}")
    pending = [t for t in trials if states[t.name] != "finished"]
    counts = {s: list(states.values()).count(s) for s in ("finished", "resume", "new")}
    print(f"sweep {args.out}: {len(trials)} trials: {counts['finished']} finished (skipped), {counts['resume']} to resume, "
          f"{counts['new']} new")
    if args.dry_run or not pending:
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    results = run_sequential(pending) if args.local_sequential else run_ray(pending, args.out, args)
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
    print(f"report: dpfrl report {args.out} --out {args.out / 'report'}")
    return 1 if failed else EXIT_INTERRUPTED if interrupted else 0
