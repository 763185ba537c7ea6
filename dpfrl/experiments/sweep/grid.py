"""A sweep's grid: presets x models x seeds x the varied values (:class:`Grid`), read from a YAML, TOML or JSON
file and the flags (:func:`grid_from_args`), and expanded into trials (:func:`expand`), each a run directory
with its config resolved as ``dpfrl train`` resolves it."""

from __future__ import annotations

import dataclasses
import itertools
import json
import re
from pathlib import Path
from typing import Any

from dpfrl.checks import check_int, check_number, is_int
from dpfrl.errors import ConfigError
from dpfrl.experiments.runspec import RunSpec, resolve_config
from dpfrl.training.config import TrainConfig, merge_overrides, parse_override_flags

__all__ = ["GRID_KEYS", "Grid", "Trial", "expand", "grid_from_args", "load_grid_file"]

GRID_KEYS = ("presets", "models", "seeds", "total_steps", "overrides", "vary", "algo", "budget_scale")


@dataclasses.dataclass(frozen=True)
class Grid:
    """What a sweep runs: every combination of presets, models, seeds and the ``vary`` values."""

    presets: tuple[str, ...]
    models: tuple[str, ...] = ("dpfrl",)
    seeds: tuple[int, ...] = (0,)
    total_steps: int | None = None
    overrides: tuple[tuple[str, Any], ...] = ()
    """``(dotted key, value)`` applied to every trial (to the models it applies to; see :func:`expand`)."""
    vary: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    """``(key, values)`` axes of the grid; each combination is one more sub-directory level."""
    algo: str | None = None
    budget_scale: float | None = None


@dataclasses.dataclass(frozen=True)
class Trial:
    """One grid point: its run directory and its resolved config."""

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
        """``<preset>/<model>/s<seed>[/<vary-tag>]``, as the run directory below the sweep's."""
        return "/".join(p for p in (self.preset, self.model, f"s{self.seed}", self.tag) if p)

    def params(self, cpus: float) -> dict[str, Any]:
        """What a worker needs (JSON-able): the resolved config, not the flags."""
        return {"name": self.name, "preset": self.preset, "run_dir": str(self.run_dir.resolve()),
                "config": self.config.to_dict(), "cpus": cpus}


def _as_list(path: str, key: str, value: Any, kind: type) -> list[Any]:
    """A grid key's non-empty list of ``kind`` (a comma-separated string, or one value, as a list of it)."""
    if isinstance(value, str) and kind is str:
        value = [v for v in value.split(",") if v]
    elif is_int(value, kind):
        value = [value]
    if not isinstance(value, list) or not value or not all(is_int(v, kind) for v in value):
        raise ConfigError(f"{path}: {key}: expected a non-empty list of {kind.__name__}s, got {value!r}")
    return value


def _flatten(mapping: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """``(dotted key, value)`` pairs of a nested mapping (an empty mapping is a value)."""
    out = []
    for key, value in mapping.items():
        if isinstance(value, dict) and value:
            out.extend(_flatten(value, f"{prefix}{key}."))
        else:
            out.append((f"{prefix}{key}", value))
    return out


def _overrides(path: str, value: Any) -> dict[str, Any]:
    """A grid file's ``overrides`` (a mapping, or KEY=VALUE strings) as ``{dotted key: value}``."""
    if isinstance(value, dict):
        return dict(_flatten(value))
    if isinstance(value, list) and all(isinstance(v, str) and "=" in v for v in value):
        return parse_override_flags(value)
    raise ConfigError(f"{path}: overrides: expected a mapping or a list of KEY=VALUE strings, got {value!r}")


def _vary(path: str, value: Any) -> list[tuple[str, tuple[Any, ...]]]:
    """A grid file's ``vary`` mapping as ``(dotted key, values)`` axes."""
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
    data = _parse_grid_file(path)
    if not isinstance(data, dict):
        raise ConfigError(f"--grid {path}: expected a mapping of {', '.join(GRID_KEYS)}")
    unknown = sorted(set(data) - set(GRID_KEYS))
    if unknown:
        raise ConfigError(f"--grid {path}: unknown key {unknown[0]!r}; known keys: {', '.join(GRID_KEYS)}")
    return _grid_keys(str(path), data)


def _parse_grid_file(path: Path) -> Any:
    """The data in a grid file, parsed as its suffix says (.yaml/.yml, .toml or .json); one-line ConfigError
    when its format is unknown, its parser is missing or its text does not parse."""
    text = path.read_text()
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            return _tomllib(path).loads(text)
        if suffix in (".yaml", ".yml"):
            return _yaml(path).safe_load(text)
        if suffix == ".json":
            return json.loads(text)
        raise ConfigError(f"--grid {path}: expected a .yaml, .yml, .toml or .json file")
    except ConfigError:
        raise
    except Exception as exc:  # parser errors of any of the three formats
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"--grid {path}: not valid {suffix[1:].upper()}: {first}") from None


def _tomllib(path: Path):
    """Python's TOML parser (``tomli`` on Python 3.10); one-line ConfigError saying what to install without one."""
    try:
        import tomllib
    except ImportError:  # Python 3.10
        try:
            import tomli as tomllib  # type: ignore[no-redef]
        except ImportError:
            raise ConfigError(f"--grid {path}: TOML needs Python 3.11+ or `pip install tomli`; "
                              f"or write the grid as JSON") from None
    return tomllib


def _yaml(path: Path):
    """The PyYAML module; one-line ConfigError saying how to install it when it is missing."""
    try:
        import yaml
    except ImportError:
        raise ConfigError(f"--grid {path}: YAML needs PyYAML: pip install pyyaml (or 'dpfrl[ray]'), "
                          f"or write the grid as TOML or JSON") from None
    return yaml


def _grid_keys(p: str, data: dict[str, Any]) -> dict[str, Any]:
    """The grid file ``p``'s keys, each checked and in the form :func:`grid_from_args` takes."""
    out: dict[str, Any] = {}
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
    """``--vary KEY=[v1,v2,...]`` as ``(key, values)``."""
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
    data["overrides"] = merge_overrides(data.get("overrides", {}), parse_override_flags(args.overrides))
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
                overrides=tuple(data["overrides"].items()), vary=tuple(data["vary"]), algo=data.get("algo"),
                budget_scale=data.get("budget_scale"))


def _tag(assignment: tuple[tuple[str, Any], ...]) -> str:
    """The sub-directory name of one combination of varied values (empty without any)."""
    parts = []
    for key, value in assignment:
        text = value if isinstance(value, str) else json.dumps(value, separators=(",", ":"))
        parts.append(f"{key}={text}")
    return re.sub(r"[^A-Za-z0-9._=,+-]", "_", ",".join(parts))


def _applicable(preset: str, model: str, algo: str | None,
                overrides: tuple[tuple[str, Any], ...]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Split shared overrides into those the model uses and those it does not (e.g. belief options for gru)."""
    from dpfrl.experiments.models import inapplicable_options
    from dpfrl.experiments.presets import resolve

    unused = {f"model.{k}" for k in inapplicable_options(resolve(preset, model, algo).model)}
    keep: dict[str, Any] = {}
    dropped: dict[str, Any] = {}
    for key, value in overrides:
        (dropped if key in unused else keep)[key] = value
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
        overrides = tuple(merge_overrides(keep, assignment).items())
        spec = RunSpec(preset, model, grid.algo, seed, grid.total_steps, grid.budget_scale, device, overrides)
        config = resolve_config(spec)
        _check_env_options(config)
        tag = _tag(assignment)
        run_dir = Path(out) / preset / model / f"s{seed}" / tag if tag else Path(out) / preset / model / f"s{seed}"
        trials.append(Trial(preset, model, seed, tag, run_dir, config,
                            tuple(f"{k}={json.dumps(v)}" for k, v in dropped.items())))
    names = [t.run_dir for t in trials]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ConfigError(f"two trials share the run directory {dup}; list each preset, model and seed once")
    return trials
