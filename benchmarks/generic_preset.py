"""Train the ``generic`` preset on a Gymnasium id and evaluate it: the runs of docs/notes/generic-preset-tuning.md.

    python benchmarks/generic_preset.py --env CartPoleNoVel-v1 --model gru --seed 0 [--set algo.lr=3e-4 ...]
                                        [--run-dir DIR] [--json out.jsonl]

One JSON line: env, model, seed, overrides, training steps, training wall-clock (s), the last training
window's mean episode return, and the evaluation (20 episodes by default, fresh beliefs, evaluation seed 12345),
once with deterministic actions and once with sampled ones. ``torch_threads=1`` unless overridden.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dpfrl.experiments.models import check_options
from dpfrl.experiments.presets import env_overrides, resolve
from dpfrl.training.config import apply_overrides, merge_overrides, parse_override_flags
from dpfrl.training.evaluation import evaluate
from dpfrl.training.trainer import Trainer


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="CartPoleNoVel-v1")
    parser.add_argument("--model", default="gru")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--run-dir", type=Path)
    parser.add_argument("--json", type=Path, help="append the result line here")
    args = parser.parse_args(argv)
    base = resolve("generic", args.model)
    flags = merge_overrides(env_overrides(base, f"gym:{args.env}"), {"seed": args.seed, "torch_threads": 1},
                            parse_override_flags(args.overrides))
    config = apply_overrides(base, flags)
    check_options(base.model, config.model)
    run_dir = args.run_dir or Path(tempfile.mkdtemp(prefix="generic-"))
    start = time.perf_counter()
    trainer = Trainer(config, run_dir, progress=False)
    summary = trainer.train()
    train_s = time.perf_counter() - start
    episodes = config.eval_episodes or 20
    result = evaluate(trainer.model.eval(), config, episodes)
    sampled = evaluate(trainer.model, config, episodes, deterministic=False)
    line = {"env": args.env, "model": args.model, "seed": args.seed, "overrides": args.overrides,
            "steps": summary["step"], "train_wall_s": round(train_s, 1), "train_return": summary["episode_return"],
            "eval_mean": result["mean"], "eval_std": result["std"], "eval_episodes": result["episodes"],
            "eval_sampled_mean": sampled["mean"], "eval_sampled_std": sampled["std"],
            "run_dir": str(run_dir)}
    text = json.dumps(line)
    print(text, flush=True)
    if args.json is not None:
        with args.json.open("a") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
