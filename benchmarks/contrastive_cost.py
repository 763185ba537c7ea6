"""What the contrastive loss on f_obs costs per update: the same bilinear f_obs with and without it.

    python benchmarks/contrastive_cost.py [--preset flickering-atari-Pong] [--updates 5] [--rounds 3]
                                          [--threads 1] [--json PATH]

Three identically seeded trainers take turns, each round running ``--updates`` training iterations
(``trainer.update(trainer.collect())``) on each after two warm-up iterations: ``linear`` (the preset, the
paper's f_obs), ``bilinear`` (``model.belief.fobs=bilinear``) and ``bilinear+contrastive`` (also
``model.belief.contrastive_coef=0.1``). Per trainer and round it prints one JSON line with the mean wall time
of ``collect()`` and ``update()``; at the end the contrastive loss's cost, the difference of the summed update
times of the last two per update (ms), and its share of the contrastive variant's update. Compare figures of
one run only: this machine's speed drifts.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import torch
from training_loop import measure_updates

from dpfrl.experiments.presets import resolve
from dpfrl.training.config import apply_overrides
from dpfrl.training.trainer import Trainer

VARIANTS: dict[str, dict[str, Any]] = {
    "linear": {}, "bilinear": {"model.belief.fobs": "bilinear"},
    "bilinear+contrastive": {"model.belief.fobs": "bilinear", "model.belief.contrastive_coef": 0.1}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="flickering-atari-Pong")
    p.add_argument("--updates", type=int, default=5, help="training iterations per trainer and round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, help="also write the summary here (never overwritten)")
    args = p.parse_args(argv)
    if args.updates < 1 or args.rounds < 1 or args.threads < 1:
        print("contrastive_cost: --updates, --rounds and --threads must be >= 1", file=sys.stderr)
        return 2
    if args.json is not None and args.json.exists():
        print(f"contrastive_cost: {args.json} exists; choose another path", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    trainers = {}
    for name, overrides in VARIANTS.items():
        torch.manual_seed(0)
        config = apply_overrides(resolve(args.preset, "dpfrl"), {"torch_threads": args.threads, **overrides})
        trainers[name] = Trainer(config, tempfile.mkdtemp(), progress=False)
        measure_updates(trainers[name], 2)
    update_ms = {name: [] for name in VARIANTS}
    rounds = []
    for r in range(args.rounds):
        for name, trainer in trainers.items():
            m = measure_updates(trainer, args.updates)
            update_ms[name].append(m["update_ms"])
            rounds.append({"round": r, "variant": name, **{k: round(v, 2) for k, v in m.items()}})
            print(json.dumps(rounds[-1]), flush=True)
    mean = {name: sum(v) / len(v) for name, v in update_ms.items()}
    cost = mean["bilinear+contrastive"] - mean["bilinear"]
    summary = {"preset": args.preset, "updates_per_round": args.updates, "rounds": args.rounds, "threads": args.threads,
               "mean_update_ms": {k: round(v, 2) for k, v in mean.items()},
               "contrastive_ms_per_update": round(cost, 2),
               "contrastive_share_of_update": round(cost / mean["bilinear+contrastive"], 4), "per_round": rounds}
    print(json.dumps({k: v for k, v in summary.items() if k != "per_round"}))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
