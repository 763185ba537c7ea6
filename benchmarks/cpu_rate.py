"""Training agent steps per CPU second of one process, for a preset and model kinds; prints JSON on stdout.

    python benchmarks/cpu_rate.py --preset generic --models gru,lstm --seconds 20 --set env.name=gym:CartPoleNoVel-v1

Per model it builds the trainer, runs three warm-up iterations of ``trainer.update(trainer.collect())``, then
iterates for ``seconds`` of this process's CPU time (``time.process_time``) and reports agent steps per CPU second
and per wall second. On a machine shared with other jobs the CPU figure does not count the time spent waiting for
a core. It uses only the trainer's public loop, so ``benchmarks/against_commit.py --cpu`` runs this file against an
older commit's library (``PYTHONPATH``). ``--rounds`` is accepted and ignored (the flags are ``dpfrl bench``'s).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time

from dpfrl.errors import ConfigError
from dpfrl.experiments.presets import resolve
from dpfrl.training.config import apply_overrides, parse_override_flags
from dpfrl.training.trainer import Trainer


def cpu_rate(preset: str, model: str, seconds: float, overrides: dict) -> dict[str, float]:
    """Agent steps per CPU second and per wall second of collect + update, after three warm-up iterations."""
    config = apply_overrides(resolve(preset, model), overrides)
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = Trainer(config, run_dir, progress=False)
        for _ in range(3):
            trainer.update(trainer.collect())
        cpu0, wall0, updates = time.process_time(), time.perf_counter(), 0
        while time.process_time() - cpu0 < seconds:
            trainer.update(trainer.collect())
            updates += 1
        steps = updates * config.algo.num_envs * config.algo.num_steps
        return {"cpu_sps": steps / (time.process_time() - cpu0), "wall_sps": steps / (time.perf_counter() - wall0)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", required=True)
    parser.add_argument("--models", required=True, help="comma-separated model kinds")
    parser.add_argument("--seconds", type=float, default=20.0, help="CPU seconds per model")
    parser.add_argument("--rounds", type=int, default=1, help="ignored")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    try:
        overrides = parse_override_flags(args.set)
        results = {m: cpu_rate(args.preset, m, args.seconds, overrides) for m in args.models.split(",")}
    except ConfigError as err:  # a bad flag, preset or model: one line, exit 2
        print(err, file=sys.stderr)
        return 2
    print(json.dumps({"results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
