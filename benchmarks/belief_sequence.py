"""CPU time of an update's re-run of a stored sequence through the DPFRL belief, forward and backward: the scan in C
(``model.belief.native=auto``), the compiled step (``compile=on``) and the eager step, side by side in one process.

    python benchmarks/belief_sequence.py [--sizes 32x8x16x64,5x16x30x128,5x16x15x256] [--rounds 7] [--json F]

Each size is ``T x B x K x H`` (steps, envs, particles, units; the input is H wide, the action code 16, 64 MGF
features for H <= 64 as the generic preset, else 256). Every round times 3 passes of each variant in turn on one
thread (``time.process_time``); the best round of each is kept. Prints one line per size and, with ``--json``,
writes them all.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import torch

from dpfrl.belief.noise import StepNoise
from dpfrl.belief.particle_filter import BeliefConfig, ParticleFilter
from dpfrl.belief.particles import ParticleBelief

VARIANTS = {"native": {"native": "auto"}, "compiled": {"native": "off", "compile": "on"},
            "eager": {"native": "off", "compile": "off"}}


def measure(t: int, b: int, k: int, h: int, rounds: int) -> dict:
    """Best CPU milliseconds per sequence, forward and backward, of each variant at one size."""
    g = torch.Generator().manual_seed(0)
    obs, act = torch.randn(t, b, h, generator=g, requires_grad=True), torch.randn(t, b, 16, generator=g)
    starts = torch.rand(t, b, generator=g) < 0.05
    noise = StepNoise(torch.randn(t, b, k, h, generator=g), torch.rand(t, b, k, generator=g))
    first = ParticleBelief(torch.zeros(b, k, h), torch.full((b, k), -math.log(k)))
    filters = {}
    for name, options in VARIANTS.items():
        torch.manual_seed(0)
        config = BeliefConfig(hidden_size=h, num_particles=k, num_mgf_features=64 if h <= 64 else 256, **options)
        filters[name] = ParticleFilter(config, h, 16)

    def once(pf):
        _, features, _, _ = pf.sequence(first, obs, act, starts, noise)
        features.sum().backward()

    for pf in filters.values():
        for _ in range(3):
            once(pf)  # warm-up (and the compile)
    best = dict.fromkeys(filters, math.inf)
    for _ in range(rounds):
        for name, pf in filters.items():
            start = time.process_time()
            for _ in range(3):
                once(pf)
            best[name] = min(best[name], (time.process_time() - start) / 3 * 1000)
    return {"T": t, "B": b, "K": k, "H": h, "cpu_ms": {n: round(v, 2) for n, v in best.items()},
            "native_over_compiled": round(best["native"] / best["compiled"], 3),
            "native_over_eager": round(best["native"] / best["eager"], 3)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="32x8x16x64,5x16x30x128,5x16x15x256")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    lines = []
    for size in args.sizes.split(","):
        t, b, k, h = (int(v) for v in size.split("x"))
        line = measure(t, b, k, h, args.rounds)
        print(json.dumps(line), flush=True)
        lines.append(line)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"torch": torch.__version__, "torch_threads": 1, "results": lines}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
