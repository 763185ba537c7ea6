"""Training a config in a run directory, from the first check to summary.json: a new run, a resumed one or an
overwritten one, the learning curve and the final evaluation at the end, and the exit code that summary.json
records.

:func:`run_training` is what ``dpfrl train``, ``dpfrl demo``, the sweep's trials and :func:`dpfrl.train` run;
what a run directory is and its checks are :mod:`dpfrl.experiments.run_dir`.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sys
from pathlib import Path
from typing import Any

from dpfrl.checks import is_int
from dpfrl.errors import (
    EXIT_FINISHED,
    EXIT_INTERRUPTED,
    EXIT_NON_FINITE,
    EXIT_STORAGE,
    NonFiniteError,
    RunDirError,
    is_storage_error,
)
from dpfrl.experiments.popgym import is_popgym, max_mean_episodic_return
from dpfrl.experiments.run_dir import (
    FINAL_EVALUATION,
    check_resume_dir,
    check_run_dir,
    read_run_config,
    resumed_config_text,
    run_config_text,
)
from dpfrl.training.config import TrainConfig
from dpfrl.training.files import RunLock, atomic_write, read_text, remove_stale_temporaries
from dpfrl.training.logger import metrics_problem

__all__ = ["EXIT_CODES", "METRICS_BACKUP", "check_resume_metrics", "run_training"]

EXIT_CODES = {"finished": EXIT_FINISHED, "interrupted": EXIT_INTERRUPTED, "non_finite": EXIT_NON_FINITE,
              "storage_error": EXIT_STORAGE, "failed": 1}
"""summary.json's ``status`` and the exit code of the command that wrote it."""


def run_training(config: TrainConfig, run_dir: Path, resume: dict[str, Any] | None = None, progress: bool = True,
                 preset: str | None = None, overwrite: bool = False, config_text: str | None = None,
                 lock: RunLock | None = None, repair_metrics: bool = False) -> int:
    """Train ``config`` in ``run_dir`` (continuing ``resume``, a loaded checkpoint); returns the exit code that
    summary.json records: 0 finished, 3 interrupted (a checkpoint written once training has started), 4
    stopped on a non-finite value.

    The run holds the directory's :class:`~dpfrl.training.files.RunLock` for its whole life (``lock``: one the
    caller already holds); a directory another process holds is refused, and ``overwrite`` never deletes one.
    A new run refuses what :func:`~dpfrl.experiments.run_dir.check_run_dir` refuses (``overwrite`` replaces a
    run); a resumed one refuses links in the directory and a metrics.jsonl that does not end where the
    checkpoint does (:func:`check_resume_metrics`; ``repair_metrics`` cuts it back instead, keeping a backup),
    removes the temporary files of killed writes, and keeps config.json as it is unless ``config`` changed it
    (``config_text``: the text to keep, default
    :func:`~dpfrl.experiments.run_dir.resumed_config_text` of the file). A storage error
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
        if resume is None:
            run_dir.mkdir(parents=True, exist_ok=True)
            if own and lock is None:
                lock = RunLock(run_dir)
            _write_new_run(config, run_dir, preset, overwrite)
        else:
            _prepare_resumed_run(config, run_dir, repaired, config_text)
        return _train_and_finish(trainer, config, run_dir, preset)
    finally:
        if own and lock is not None:
            lock.release()


def _write_new_run(config: TrainConfig, run_dir: Path, preset: str | None, overwrite: bool) -> None:
    """A new run's locked directory: checked again (no other writer can change it now), emptied for
    ``overwrite``, and its config.json."""
    check_run_dir(run_dir, overwrite)
    if overwrite:
        _clear_run_dir(run_dir)
    atomic_write(run_dir / "config.json", run_config_text(config, preset))


def _prepare_resumed_run(config: TrainConfig, run_dir: Path, repaired: tuple[str | None, int] | None,
                         config_text: str | None) -> None:
    """A resumed run's locked directory: metrics.jsonl cut back (``repaired``, from :func:`check_resume_metrics`),
    the temporary files of killed writes removed, and config.json rewritten only when ``config_text`` differs
    from it (default: :func:`~dpfrl.experiments.run_dir.resumed_config_text` of the file)."""
    if repaired is not None:
        _repair_metrics(run_dir, *repaired)
    remove_stale_temporaries(run_dir, run_dir / "checkpoints")
    if config_text is None:
        text, fields, _ = read_run_config(run_dir)
        config_text = resumed_config_text(text, fields, config)
    config_path = run_dir / "config.json"
    if read_text(config_path) != config_text:
        atomic_write(config_path, config_text)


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
    """Cut metrics.jsonl (``text``) back to its first ``lines`` lines, the old file kept beside it."""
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
        return _stopped_on_non_finite(trainer, run_dir, exc)
    except KeyboardInterrupt:  # before the trainer's signal handlers were installed
        _write_stopped_summary(trainer, run_dir, "interrupted")
        then = (f"continue with: dpfrl train --resume {run_dir}" if trainer.checkpoint_step is not None
                else "no checkpoint was written; start again with --overwrite")
        print(f"interrupted at step {trainer.step} before training started; {then}")
        return EXIT_INTERRUPTED
    except OSError as exc:
        if is_storage_error(exc):
            _write_stopped_summary(trainer, run_dir, "storage_error", error=str(exc))
        raise
    except Exception as exc:
        _write_stopped_summary(trainer, run_dir, "failed", error=f"{type(exc).__name__}: {exc}")
        raise RuntimeError(f"training failed at step {trainer.step} ({type(exc).__name__}: {exc})") from exc
    summary["exit_code"] = EXIT_CODES[summary["status"]]
    summary["checkpoint_step"] = trainer.checkpoint_step
    _write_summary(summary_path, summary)  # written before anything that may fail
    summary.update(_finish(config, run_dir, summary, preset))
    _write_summary(summary_path, summary)
    _say_how_it_ended(summary, run_dir)
    return summary["exit_code"]


def _stopped_on_non_finite(trainer, run_dir: Path, exc: NonFiniteError) -> int:
    """summary.json and the line on stderr of a run stopped on a non-finite value; its exit code."""
    kept = (f"the last checkpoint, with finite parameters, is {run_dir / 'checkpoints' / 'last.pt'} at step "
            f"{trainer.checkpoint_step}" if trainer.checkpoint_step is not None
            else "no checkpoint was written (nothing to resume; rerun with --overwrite)")
    _write_stopped_summary(trainer, run_dir, "non_finite", error=str(exc))
    print(f"dpfrl train: stopped at step {trainer.step} on a non-finite value: {exc}; {kept}", file=sys.stderr)
    return EXIT_NON_FINITE


def _write_stopped_summary(trainer, run_dir: Path, status: str, **extra: Any) -> None:
    """summary.json of a run that stopped before training returned: ``status``, its exit code, the steps trained and
    checkpointed, and ``extra`` (the error); on a path already failing, a storage error is not raised again."""
    _write_summary(run_dir / "summary.json", {"status": status, "exit_code": EXIT_CODES[status], "step": trainer.step,
                                              "checkpoint_step": trainer.checkpoint_step, **extra}, quiet=True)


def _say_how_it_ended(summary: dict[str, Any], run_dir: Path) -> None:
    """The last line of a run that trained: finished, interrupted, or interrupted in its final evaluation."""
    if summary.get("interrupted_in") == FINAL_EVALUATION:
        print(f"interrupted in the final evaluation after {summary['step']} steps; the trained checkpoint is kept; "
              f"evaluate it with: dpfrl train --resume {run_dir}")
    elif summary["status"] == "interrupted":
        print(f"interrupted at step {summary['step']}; checkpoint written; continue with: dpfrl train --resume {run_dir}")
    else:
        print(f"finished {summary['step']} steps in {summary['wall_time_s']:.0f} s; run directory {run_dir}")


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
