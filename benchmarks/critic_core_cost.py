"""What a critic with its own memory costs: the paper's shared critic against ``model.critic_core=gru``.

    python benchmarks/critic_core_cost.py [--preset mountain-hike-l100] [--model dpfrl] [--updates 50]
                                          [--rounds 3] [--threads 1]

Two identically seeded trainers take turns, each round running ``--updates`` training iterations
(``trainer.update(trainer.collect())``) on each after three warm-up iterations: ``shared`` (the preset) and
``critic-gru`` (``model.critic_core=gru``, ``algo.grad_clip=separate``). Per trainer and round it prints one
JSON line with the mean wall time of ``collect()`` and ``update()`` and the end-to-end agent steps/s, then the
ratio of the summed times. Compare figures of one run only: this machine's speed drifts.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from typing import Any

import torch
from training_loop import measure_updates

from dpfrl.experiments.presets import resolve
from dpfrl.training.config import apply_overrides
from dpfrl.training.trainer import Trainer

VARIANTS: dict[str, dict[str, Any]] = {"shared": {}, "critic-gru": {"model.critic_core": "gru",
                                                                     "algo.grad_clip": "separate"}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="mountain-hike-l100")
    p.add_argument("--model", default="dpfrl")
    p.add_argument("--updates", type=int, default=50, help="training iterations per trainer and round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    if args.updates < 1 or args.rounds < 1 or args.threads < 1:
        print("critic_core_cost: --updates, --rounds and --threads must be >= 1", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    trainers = {}
    for name, overrides in VARIANTS.items():
        torch.manual_seed(0)
        config = apply_overrides(resolve(args.preset, args.model), {"torch_threads": args.threads, **overrides})
        trainers[name] = Trainer(config, tempfile.mkdtemp(), progress=False)
        measure_updates(trainers[name], 3)
    totals = dict.fromkeys(VARIANTS, 0.0)
    for r in range(args.rounds):
        for name, trainer in trainers.items():
            m = measure_updates(trainer, args.updates)
            totals[name] += m["collect_ms"] + m["update_ms"]
            print(json.dumps({"round": r, "variant": name, **{k: round(v, 2) for k, v in m.items()}}), flush=True)
    print(json.dumps({"time_ratio_critic_gru_over_shared": round(totals["critic-gru"] / totals["shared"], 3)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
