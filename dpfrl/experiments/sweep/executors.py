"""Running a sweep's trials: as Ray Tune trials (:func:`run_ray`), or one after another in this process
(:func:`run_sequential`)."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

from dpfrl.errors import ConfigError
from dpfrl.experiments.sweep.grid import Trial
from dpfrl.experiments.sweep.trials import run_trial

__all__ = ["RAY_HINT", "RayMissingError", "import_ray", "ray_trial_result", "run_ray", "run_sequential"]

RAY_HINT = "dpfrl sweep needs Ray: pip install 'dpfrl[ray]' (or run the grid in this process with --local-sequential)"


class RayMissingError(ConfigError):
    """Ray Tune is not installed."""


def import_ray():
    """``(ray, ray.tune)``; RayMissingError (one line saying how to install it) without Ray 2.41 or later."""
    try:
        import ray
        from ray import tune
    except ImportError:
        raise RayMissingError(RAY_HINT) from None
    if not hasattr(tune, "RunConfig"):  # ray.tune.report(dict) and ray.tune.RunConfig came with Ray 2.41
        raise RayMissingError(f"dpfrl sweep needs Ray 2.41 or later (found {ray.__version__}): pip install -U 'dpfrl[ray]'")
    return ray, tune


def _tune_trainable(config: dict[str, Any]) -> None:
    """The Tune function trainable: one grid point ``config["trial"]`` (from :meth:`Trial.params`)."""
    from ray import tune

    tune.report(run_trial(config["trial"]))


def _trial_dirname(trial) -> str:
    """Tune's own (small) trial directory under OUT/.ray: named after our trial, not its whole config."""
    return re.sub(r"[^A-Za-z0-9._=,+-]", "_", trial.config["trial"]["name"]) + f"-{trial.trial_id}"


def run_ray(trials: list[Trial], out: Path, args) -> list[dict[str, Any]]:
    """All ``trials`` as Ray Tune trials; the final metrics of each (an ``error`` entry for a failed one)."""
    import logging
    import time

    ray, tune = import_ray()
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
