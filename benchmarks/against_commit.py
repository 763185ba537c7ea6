"""``dpfrl bench`` of this checkout against another commit, taking turns in one invocation.

    python benchmarks/against_commit.py --rev f058602 --rounds 3 [--json out.json] -- \\
        --preset mountain-hike-l100 --models dpfrl --seconds 20 --set torch_threads=1

The other commit is checked out into a temporary git worktree (removed at the end). Each round runs
``python -m dpfrl.experiments.cli bench ARGS`` once in each tree (this checkout first, then the other, in turn), so
that a machine whose speed drifts weighs both alike. It prints, per model, every round's end-to-end agent steps/s
of both trees, their totals' ratio, and writes them as JSON with ``--json`` (an existing file is refused).
``--cpu`` measures agent steps per CPU second of training instead (``benchmarks/cpu_rate.py``, this checkout's
script run on each tree's library), the figure to use on a machine shared with other jobs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _bench(tree: Path, args: list[str], cpu: bool = False) -> dict:
    if cpu:  # this checkout's measuring script, the tree's library
        env = {**os.environ, "PYTHONPATH": str(tree)}
        done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "cpu_rate.py"), *args], cwd=tree, env=env,
                              check=True, capture_output=True, text=True)
        return {"results": {m: {"end_to_end_sps": r["cpu_sps"]}
                            for m, r in json.loads(done.stdout.strip().splitlines()[-1])["results"].items()}}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.json"
        env = {**os.environ, "PYTHONPATH": str(tree)}
        subprocess.run([sys.executable, "-m", "dpfrl.experiments.cli", "bench", *args, "--json", str(out)],
                       cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL)
        return json.loads(out.read_text())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rev", required=True, help="the commit to compare against")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--cpu", action="store_true",
                        help="compare agent steps per CPU second of training (benchmarks/cpu_rate.py, which takes "
                             "--preset, --models, --seconds and --set) instead of dpfrl bench's wall-clock rate")
    parser.add_argument("bench_args", nargs=argparse.REMAINDER, help="-- then the arguments of dpfrl bench")
    args = parser.parse_args(argv)
    bench_args = args.bench_args[1:] if args.bench_args[:1] == ["--"] else args.bench_args
    if args.json is not None and args.json.exists():
        print(f"--json: {args.json} exists; choose another path", file=sys.stderr)
        return 2
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", args.rev], capture_output=True, text=True)
    if commit.returncode != 0:
        print(f"--rev: {args.rev!r} is not a commit of {ROOT}", file=sys.stderr)
        return 2
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    changed = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                             capture_output=True, text=True).stdout.strip()
    if changed:  # "this" is the working tree: say so, with the files that differ from HEAD
        head += " with uncommitted changes to " + ", ".join(line[3:] for line in changed.splitlines())
    rates: dict[str, dict[str, list[float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        other = Path(tmp) / "tree"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(other), commit.stdout.strip()],
                       check=True, capture_output=True)
        try:
            for _ in range(args.rounds):
                for name, tree in (("this", ROOT), ("other", other)):
                    for model, r in _bench(tree, bench_args, args.cpu)["results"].items():
                        rates.setdefault(model, {"this": [], "other": []})[name].append(r["end_to_end_sps"])
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(other)], check=False)
    summary = {}
    for model, both in rates.items():
        this, other_rates = statistics.mean(both["this"]), statistics.mean(both["other"])
        summary[model] = {"this_sps": both["this"], "other_sps": both["other"], "this_mean": this,
                          "other_mean": other_rates, "ratio": this / other_rates}
        unit = "steps per CPU second" if args.cpu else "steps/s"
        print(f"{model}: this {this:.0f} {unit} {[round(x) for x in both['this']]}, {args.rev} {other_rates:.0f} "
              f"{unit} {[round(x) for x in both['other']]}: {this / other_rates:.2f}x")
    if args.json is not None:
        args.json.write_text(json.dumps({"this": head, "other": commit.stdout.strip(), "bench_args": bench_args,
                                         "rounds": args.rounds, "measure": "cpu_sps" if args.cpu else "end_to_end_sps",
                                         "results": summary}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
