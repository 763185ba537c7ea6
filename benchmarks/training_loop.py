"""Shared by the benchmarks that time the trainer's loop: build a trainer, time collect + update."""

from __future__ import annotations

import time

from dpfrl.experiments.presets import resolve
from dpfrl.training.config import apply_overrides
from dpfrl.training.trainer import Trainer


def build_trainer(preset: str, model: str, threads: int, groups: int, run_dir: str) -> Trainer:
    """The preset's trainer with ``threads`` torch and C++ env threads and the env in ``groups`` groups."""
    config = apply_overrides(resolve(preset, model), {
        "torch_threads": threads, "env.options.num_threads": threads, "env.options.env_groups": groups})
    return Trainer(config, run_dir, progress=False)


def measure_updates(trainer: Trainer, updates: int) -> dict[str, float]:
    """Run ``updates`` iterations of ``trainer.update(trainer.collect())``: mean collect and update wall time
    (ms) and end-to-end agent steps/s."""
    collect = update = 0.0
    for _ in range(updates):
        t0 = time.perf_counter()
        rollout = trainer.collect()
        t1 = time.perf_counter()
        trainer.update(rollout)
        collect, update = collect + t1 - t0, update + time.perf_counter() - t1
    a = trainer.config.algo
    return {"collect_ms": 1e3 * collect / updates, "update_ms": 1e3 * update / updates,
            "end_to_end_sps": updates * a.num_envs * a.num_steps / (collect + update)}
