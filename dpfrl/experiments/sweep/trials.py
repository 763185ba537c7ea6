"""A trial's state in its run directory (finished, to resume, or new; a foreign run is refused) and
:func:`run_trial`, which trains one trial to its budget, in this process or in a Ray worker."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dpfrl.errors import EXIT_FINISHED, EXIT_INTERRUPTED, ConfigError
from dpfrl.experiments.lifecycle import run_training
from dpfrl.experiments.run_dir import config_fields, differing_part, read_json
from dpfrl.training.config import TrainConfig, config_from_dict, stored_config

__all__ = ["TRIAL_PARTS", "run_trial", "trial_state"]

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
