"""One training run as the CLI, the sweep and the Python API describe it, and the code that runs it.

A :class:`RunSpec` names a preset, a model, an algorithm, a seed, a budget and ``key=value`` overrides;
:func:`resolve_config` turns it into the validated :class:`~dpfrl.training.config.TrainConfig` (resolving the
preset once), :func:`scale_budget` scales a config's budget, and :func:`run_training` trains a config in a
run directory: config.json, the trainer's files, summary.json, the learning curve and the final evaluation.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
import shutil
import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dpfrl.checks import check_number, is_int
from dpfrl.envs.factory import canonical_env_name, check_gym_id, gym_action_space
from dpfrl.errors import (
    EXIT_FINISHED,
    EXIT_INTERRUPTED,
    EXIT_NON_FINITE,
    EXIT_STORAGE,
    ConfigError,
    NonFiniteError,
    RunDirError,
    is_storage_error,
)
from dpfrl.experiments.models import check_options as check_model_options
from dpfrl.experiments.popgym import is_popgym, max_mean_episodic_return
from dpfrl.experiments.presets import FAMILY_PRESETS, env_overrides, preset_choice, resolve
from dpfrl.training.config import TrainConfig, apply_overrides, stored_config
from dpfrl.training.files import RunLock, atomic_write, check_no_links, read_text, remove_stale_temporaries
from dpfrl.training.logger import metrics_problem

__all__ = ["EXIT_CODES", "FINAL_EVALUATION", "METRICS_BACKUP", "RUN_FORMAT", "RunSpec", "check_resume_dir",
           "check_resume_metrics", "check_run_dir", "final_evaluation_pending", "is_run_dir", "read_run_config",
           "resolve_config", "resumed_config_text", "run_config_text", "run_training", "saved_preset", "scale_budget"]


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
    overrides: tuple[str, ...] = ()
    """``key=value`` overrides applied last (they win over everything above)."""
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
    space = gym_action_space(name[4:]) if name.startswith("gym:") and name not in FAMILY_PRESETS else None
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
    flags = []
    if spec.env is not None:
        name = canonical_env_name(spec.env)
        if name.startswith("gym:"):
            check_gym_id(name[4:])  # a missing module or id fails here, also with --print-config
        flags += env_overrides(base, name)
    if spec.wrappers:
        flags.append("env.wrappers=" + json.dumps([dict(w) for w in spec.wrappers]))
    if spec.total_steps is not None:
        flags.append(f"total_steps={spec.total_steps}")
    if spec.seed is not None:
        flags.append(f"seed={spec.seed}")
    if spec.device is not None:
        flags.append(f"device={json.dumps(spec.device)}")
    config = apply_overrides(config, flags + list(spec.overrides))
    if check_options:
        check_model_options(base.model, config.model)
    return config


RUN_FORMAT = "dpfrl-run-v1"
"""The ``"format"`` field of a run directory's config.json: what makes a directory a run (``--overwrite``
replaces runs only)."""

EXIT_CODES = {"finished": EXIT_FINISHED, "interrupted": EXIT_INTERRUPTED, "non_finite": EXIT_NON_FINITE,
              "storage_error": EXIT_STORAGE, "failed": 1}
"""summary.json's ``status`` and the exit code of the command that wrote it."""


def run_config_text(config: TrainConfig, preset: str | None) -> str:
    """The config.json of a run: the run marker, the preset it came from and the whole config."""
    return json.dumps({"format": RUN_FORMAT, "preset": preset, **config.to_dict()}, indent=2) + "\n"


def read_run_config(run_dir: Path) -> tuple[str, dict[str, Any], TrainConfig]:
    """``(text, fields, config)`` of a run directory's config.json; RunDirError/ConfigError when it is missing
    or cannot be parsed (one line naming the file)."""
    path = Path(run_dir) / "config.json"
    if not path.is_file() and not path.is_symlink():
        raise RunDirError(f"{run_dir}: not a run directory (no config.json)")
    text = read_text(path)
    try:
        fields = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: cannot parse it (line {exc.lineno}: {exc.msg}); a run directory's config.json "
                          f"is written by dpfrl and must not be edited") from None
    if not isinstance(fields, dict):
        raise ConfigError(f"{path}: not a JSON object")
    data = {k: v for k, v in fields.items() if k not in ("format", "preset")}
    try:
        config = stored_config(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: not a valid run config ({exc})") from None
    return text, fields, config


def is_run_dir(path: Path) -> bool:
    """Whether ``path`` is a directory that dpfrl made a run of (config.json with the run marker)."""
    config = Path(path) / "config.json"
    if Path(path).is_symlink() or not config.is_file() or config.is_symlink():
        return False
    try:
        fields = json.loads(read_text(config))
    except (OSError, ValueError):
        return False
    return isinstance(fields, dict) and fields.get("format") == RUN_FORMAT


def _refuse_special(run_dir: Path) -> None:
    """The current directory (and those above it), ``/``, the home directory and empty paths are never runs."""
    if str(run_dir).strip() in ("", "."):
        raise RunDirError(f"run directory {str(run_dir)!r}: the current directory is never a run directory; "
                          f"name a new directory, e.g. --run-dir runs/x")
    resolved, cwd = Path(os.path.abspath(run_dir)), Path.cwd()
    specials = {Path("/"), Path.home(), cwd, *cwd.parents}
    if resolved in specials or Path(os.path.realpath(run_dir)) in specials:
        raise RunDirError(f"run directory {run_dir}: the root, the home directory and the current directory (or one "
                          f"above it) are never run directories; name a new directory, e.g. --run-dir runs/x")


def check_run_dir(run_dir: Path, overwrite: bool) -> None:
    """Refuse a path that cannot become a new run directory: a special directory, a link, a file, an existing
    run without ``overwrite``, or a non-empty directory that is not a run (``overwrite`` replaces runs only)."""
    run_dir = Path(run_dir)
    _refuse_special(run_dir)
    if run_dir.is_symlink():
        raise RunDirError(f"run directory {run_dir} is a symbolic link; name the directory itself")
    if run_dir.exists() and not run_dir.is_dir():
        raise FileExistsError(f"run directory {run_dir} is a file; choose another --run-dir")
    if run_dir.exists() and any(run_dir.iterdir()):
        if not is_run_dir(run_dir):
            raise RunDirError(f"{run_dir} holds files but no dpfrl run (no config.json marked {RUN_FORMAT}); "
                              f"choose another --run-dir (--overwrite replaces runs only)")
        if not overwrite:
            raise FileExistsError(
                f"run directory {run_dir} exists; pass --overwrite to replace it or --resume {run_dir} to continue it")


def check_resume_dir(run_dir: Path) -> None:
    """Refuse a --resume path that is special, not a directory, or holds a symbolic link."""
    run_dir = Path(run_dir)
    _refuse_special(run_dir)
    if run_dir.is_symlink():
        raise RunDirError(f"run directory {run_dir} is a symbolic link; name the directory itself")
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir}: not a run directory")
    check_no_links(run_dir)


def resumed_config_text(text: str, fields: dict[str, Any], config: TrainConfig) -> str:
    """config.json for resuming ``config``: ``text`` itself when nothing changed, else ``text`` with only the
    changed ``total_steps`` rewritten."""
    if fields.get("total_steps") == config.total_steps:
        return text
    pattern = re.compile(r'^(\s*"total_steps"\s*:\s*)-?\d+', re.MULTILINE)
    if len(pattern.findall(text)) == 1:
        return pattern.sub(lambda m: m.group(1) + str(config.total_steps), text)
    return json.dumps({**fields, "total_steps": config.total_steps}, indent=2) + "\n"


def saved_preset(run_dir: Path) -> str | None:
    """The preset a run was started from (kept in its config.json across resumes)."""
    try:
        return json.loads(read_text(Path(run_dir) / "config.json")).get("preset")
    except (OSError, ValueError, AttributeError):
        return None


def run_training(config: TrainConfig, run_dir: Path, resume: dict[str, Any] | None = None, progress: bool = True,
                 preset: str | None = None, overwrite: bool = False, config_text: str | None = None,
                 lock: RunLock | None = None, repair_metrics: bool = False) -> int:
    """Train ``config`` in ``run_dir`` (continuing ``resume``, a loaded checkpoint); returns the exit code that
    summary.json records: 0 finished, 3 interrupted (a checkpoint written once training has started), 4
    stopped on a non-finite value.

    The run holds the directory's :class:`~dpfrl.training.files.RunLock` for its whole life (``lock``: one the
    caller already holds); a directory another process holds is refused, and ``overwrite`` never deletes one.
    A new run refuses what :func:`check_run_dir` refuses (``overwrite`` replaces a run); a resumed one refuses
    links in the directory and a metrics.jsonl that does not end where the checkpoint does
    (:func:`check_resume_metrics`; ``repair_metrics`` cuts it back instead, keeping a backup), removes the
    temporary files of killed writes, and keeps config.json as it is unless ``config`` changed it
    (``config_text``: the text to keep, default :func:`resumed_config_text` of the file). A storage error
    (disk full, not writable) propagates as the OSError after recording ``storage_error`` in summary.json
    where that can still be written.
    """
    from dpfrl.training.trainer import Trainer

    run_dir = Path(run_dir)
    if resume is None:
        check_run_dir(run_dir, overwrite)
    else:
        check_resume_dir(run_dir)
    own = lock is None
    try:
        if own and run_dir.is_dir():  # another writer is named before any work is done
            lock = RunLock(run_dir)
        if resume is not None:
            repaired = check_resume_metrics(run_dir, resume, repair_metrics)
        trainer = Trainer(config, run_dir, resume=resume, progress=progress)  # validates everything first
        config_path = run_dir / "config.json"
        if resume is None:
            run_dir.mkdir(parents=True, exist_ok=True)
            if own and lock is None:
                lock = RunLock(run_dir)
            check_run_dir(run_dir, overwrite)  # again, now that no other writer can change it
            if overwrite:
                _clear_run_dir(run_dir)
            atomic_write(config_path, run_config_text(config, preset))
        else:
            if repaired is not None:
                _repair_metrics(run_dir, *repaired)
            remove_stale_temporaries(run_dir, run_dir / "checkpoints")
            if config_text is None:
                text, fields, _ = read_run_config(run_dir)
                config_text = resumed_config_text(text, fields, config)
            if read_text(config_path) != config_text:
                atomic_write(config_path, config_text)
        return _train_and_finish(trainer, config, run_dir, preset)
    finally:
        if own and lock is not None:
            lock.release()


def check_resume_metrics(run_dir: Path, data: dict[str, Any], repair: bool = False) -> tuple[str | None, int] | None:
    """Refuse (RunDirError, one line saying how to repair it) a metrics.jsonl that does not end where the
    checkpoint ``data`` does: a partial line, lines missing, out of order or added before the checkpoint's last
    metrics line. With ``repair``: ``(text, lines)``, the file's text and the number of its leading lines to
    keep (``text`` None: no file), and ``data``'s ``metrics_lines`` set to that number (None when nothing needs
    repairing)."""
    path = Path(run_dir) / "metrics.jsonl"
    kept = data.get("metrics_lines")
    if not is_int(kept) or kept < 0:
        return None  # the trainer refuses the checkpoint itself
    last = data.get("last_log_step", data["step"])
    text = read_text(path) if path.exists() or path.is_symlink() else None
    usable, problem = metrics_problem(text, kept, last)
    if problem is None:
        return None
    if not repair:
        raise RunDirError(f"{path}: {problem}; the checkpoint at step {data['step']} continues its first {kept} lines, "
                          f"ending at step {last}; repair with: dpfrl train --resume {run_dir} --repair-metrics "
                          f"(keeps the {usable} good lines up to that step, the file backed up to "
                          f"{METRICS_BACKUP})")
    data["metrics_lines"] = usable
    return text, usable


METRICS_BACKUP = "metrics.jsonl.bak"
"""Where ``--repair-metrics`` keeps the file it cut back (``.1``, ``.2``, ... when that exists)."""


def _repair_metrics(run_dir: Path, text: str | None, lines: int) -> None:
    if text is None:  # no file: the resumed run starts a new one
        print("metrics.jsonl: missing; the resumed run writes a new one", file=sys.stderr)
        return
    backup, n = run_dir / METRICS_BACKUP, 0
    while backup.exists() or backup.is_symlink():
        n += 1
        backup = run_dir / f"{METRICS_BACKUP}.{n}"
    atomic_write(backup, text)
    atomic_write(run_dir / "metrics.jsonl", "".join(text.splitlines(keepends=True)[:lines]))
    print(f"metrics.jsonl: kept its first {lines} lines; the old file is {backup}", file=sys.stderr)


def _clear_run_dir(run_dir: Path) -> None:
    """Delete what a run directory holds (not the directory: its lock is on it)."""
    for child in run_dir.iterdir():
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child)
        else:
            child.unlink()


def _train_and_finish(trainer, config: TrainConfig, run_dir: Path, preset: str | None) -> int:
    """Train, write summary.json, draw the learning curve, run the final evaluation; the exit code."""
    summary_path = run_dir / "summary.json"
    try:
        summary = trainer.train()
    except NonFiniteError as exc:
        kept = (f"the last checkpoint, with finite parameters, is {run_dir / 'checkpoints' / 'last.pt'} at step "
                f"{trainer.checkpoint_step}" if trainer.checkpoint_step is not None
                else "no checkpoint was written (nothing to resume; rerun with --overwrite)")
        _write_summary(summary_path, {"status": "non_finite", "exit_code": EXIT_NON_FINITE, "step": trainer.step,
                                      "checkpoint_step": trainer.checkpoint_step, "error": str(exc)}, quiet=True)
        print(f"dpfrl train: stopped at step {trainer.step} on a non-finite value: {exc}; {kept}", file=sys.stderr)
        return EXIT_NON_FINITE
    except KeyboardInterrupt:  # before the trainer's signal handlers were installed
        _write_summary(summary_path, {"status": "interrupted", "exit_code": EXIT_INTERRUPTED, "step": trainer.step,
                                      "checkpoint_step": trainer.checkpoint_step}, quiet=True)
        then = (f"continue with: dpfrl train --resume {run_dir}" if trainer.checkpoint_step is not None
                else "no checkpoint was written; start again with --overwrite")
        print(f"interrupted at step {trainer.step} before training started; {then}")
        return EXIT_INTERRUPTED
    except OSError as exc:
        if is_storage_error(exc):
            _write_summary(summary_path, {"status": "storage_error", "exit_code": EXIT_STORAGE, "step": trainer.step,
                                          "checkpoint_step": trainer.checkpoint_step, "error": str(exc)}, quiet=True)
        raise
    except Exception as exc:
        _write_summary(summary_path, {"status": "failed", "exit_code": 1, "step": trainer.step,
                                      "checkpoint_step": trainer.checkpoint_step,
                                      "error": f"{type(exc).__name__}: {exc}"}, quiet=True)
        raise RuntimeError(f"training failed at step {trainer.step} ({type(exc).__name__}: {exc})") from exc
    summary["exit_code"] = EXIT_CODES[summary["status"]]
    summary["checkpoint_step"] = trainer.checkpoint_step
    _write_summary(summary_path, summary)  # written before anything that may fail
    summary.update(_finish(config, run_dir, summary, preset))
    _write_summary(summary_path, summary)
    if summary.get("interrupted_in") == FINAL_EVALUATION:
        print(f"interrupted in the final evaluation after {summary['step']} steps; the trained checkpoint is kept; "
              f"evaluate it with: dpfrl train --resume {run_dir}")
    elif summary["status"] == "interrupted":
        print(f"interrupted at step {summary['step']}; checkpoint written; continue with: dpfrl train --resume {run_dir}")
    else:
        print(f"finished {summary['step']} steps in {summary['wall_time_s']:.0f} s; run directory {run_dir}")
    return summary["exit_code"]


FINAL_EVALUATION = "final_evaluation"
"""summary.json's ``interrupted_in`` of a run that trained to its budget and was stopped in its final
evaluation (``dpfrl train --resume`` runs the evaluation)."""


def final_evaluation_pending(run_dir: Path) -> bool:
    """Whether the run in ``run_dir`` trained to its budget but was interrupted in its final evaluation."""
    try:
        summary = json.loads(read_text(Path(run_dir) / "summary.json"))
    except (OSError, ValueError):
        return False
    return isinstance(summary, dict) and summary.get("interrupted_in") == FINAL_EVALUATION


def _write_summary(path: Path, summary: dict[str, Any], quiet: bool = False) -> None:
    """summary.json, atomically; ``quiet``: on a path already failing, a storage error is not raised again."""
    try:
        atomic_write(path, json.dumps(summary, indent=2) + "\n")
    except OSError:
        if not quiet:
            raise


def _finish(config: TrainConfig, run_dir: Path, summary: dict[str, Any], preset: str | None) -> dict[str, Any]:
    """The learning curve, and the final evaluation when the run finished and asks for one."""
    from dpfrl.experiments.plotting import plot_learning_curve
    from dpfrl.experiments.presets import REFERENCES
    from dpfrl.training.evaluation import evaluate, load_policy

    extra: dict[str, Any] = {}
    curve = run_dir / "learning_curve.png"
    tmp = run_dir / ".learning_curve.tmp.png"  # drawn beside it, then renamed over it (never through a link)
    try:
        plot_learning_curve([run_dir], tmp, references=REFERENCES.get(preset or ""),
                            title=f"{preset or config.env.name} / {config.model.kind} / {config.algo.name}")
        os.replace(tmp, curve)
    finally:
        tmp.unlink(missing_ok=True)
    extra["learning_curve"] = str(curve)
    if is_popgym(config.env.name):
        extra["mmer"] = max_mean_episodic_return(run_dir)
    if config.eval_episodes and summary["status"] == "finished":
        try:
            with _sigterm_interrupts():
                model, _, _ = load_policy(run_dir, device=config.device)
                extra["eval"] = evaluate(model, config, config.eval_episodes, device=config.device)
        except KeyboardInterrupt:
            extra.update(status="interrupted", exit_code=EXIT_INTERRUPTED, interrupted_in=FINAL_EVALUATION)
    return extra


@contextlib.contextmanager
def _sigterm_interrupts():
    """SIGTERM raises KeyboardInterrupt inside the block, as Ctrl-C does (main thread only)."""
    def interrupt(signum, frame):
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, interrupt)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
