"""``dpfrl bench``: agent steps/s for env-only, policy-only (acting forward, the look-ahead value step and the
update's forward/backward) and end-to-end training, for each model kind (and each precision, with
``--precisions``), measured side by side in one process; ``--profile`` adds where an end-to-end update's time
goes (env, acting, the update's forward pass, its backward pass, the optimiser).

Each figure is agent steps (summed over envs) per second of wall time, measured over ``seconds`` after a
warm-up iteration (end to end also per second of the process's CPU time, ``end_to_end_cpu_sps``); with
``rounds`` N the three measurements take turns in N rounds of ``seconds / N`` each (this machine's speed drifts by
up to 2x within minutes; turns keep the ratios fair). Policy-only replays one stored rollout through the same
acting and update code the trainer runs, without stepping the env.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from dpfrl.checks import check_int, check_number
from dpfrl.experiments.presets import resolve
from dpfrl.networks.rnn_scan import native_scan_available
from dpfrl.perf.precision import native_bf16
from dpfrl.training.collection import Collector
from dpfrl.training.config import apply_overrides, merge_overrides

__all__ = ["run_bench"]


class _Phase:
    """One measured workload: ``fn`` runs ``steps_per_call`` agent steps; time adds up over the rounds."""

    def __init__(self, fn, steps_per_call: int):
        self.fn, self.steps_per_call, self.calls, self.seconds, self.cpu_seconds = fn, steps_per_call, 0, 0.0, 0.0
        self.rounds: list[float] = []
        self.cpu_rounds: list[float] = []

    def run(self, seconds: float) -> None:
        self.fn()  # warm-up, not timed
        calls, start, cpu_start = 0, time.perf_counter(), time.process_time()
        while True:
            self.fn()
            calls += 1
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                break
        cpu = max(time.process_time() - cpu_start, 1e-9)
        self.calls, self.seconds, self.cpu_seconds = self.calls + calls, self.seconds + elapsed, self.cpu_seconds + cpu
        self.rounds.append(calls * self.steps_per_call / elapsed)
        self.cpu_rounds.append(calls * self.steps_per_call / cpu)

    @property
    def rate(self) -> float:
        return self.calls * self.steps_per_call / self.seconds

    @property
    def cpu_rate(self) -> float:
        """Agent steps per second of this process's CPU time (all its threads): on a machine shared with other
        jobs, the figure that waiting for a core does not lower."""
        return self.calls * self.steps_per_call / self.cpu_seconds


def _env_only(trainer) -> _Phase:
    env, n = trainer.env, trainer.config.algo.num_envs
    rng = np.random.default_rng(0)
    space = env.single_action_space
    if isinstance(space, gym.spaces.Discrete):
        actions = lambda: rng.integers(0, env.single_action_space.n, n)  # noqa: E731
    elif not trainer.model.gaussian:  # MultiDiscrete, MultiBinary
        space.seed(0)
        actions = lambda: np.stack([space.sample() for _ in range(n)])  # noqa: E731
    else:
        low, high = env.single_action_space.low, env.single_action_space.high
        actions = lambda: rng.uniform(low, high, (n, *low.shape)).astype(np.float32)  # noqa: E731
    return _Phase(lambda: env.step(actions()), n)


class _ReplayEnv:
    """A stand-in for the training env that answers every step with the next stored observation of a rollout:
    the trainer's own collection code then runs without the env's cost."""

    def __init__(self, rollout):
        self.obs = rollout.obs.cpu().numpy()
        self.num_envs, self.t = self.obs.shape[1], 0
        self.zeros = np.zeros(self.num_envs, dtype=bool)

    def reset(self, seed=None):
        self.t = 0
        return self.obs[0], {}

    def step(self, actions):
        self.t = (self.t + 1) % len(self.obs)
        return self.obs[self.t], np.zeros(self.num_envs, np.float32), self.zeros, self.zeros, {}


def _policy_only(trainer) -> _Phase:
    """The trainer's collection (acting, the look-ahead value step that ends every rollout) and its update, with
    the env replaced by :class:`_ReplayEnv`."""
    a, c = trainer.config.algo, trainer.collector
    replay = Collector(trainer.model, _ReplayEnv(trainer.collect()), a.num_steps, a.reward_scale, trainer.generator,  # type: ignore[arg-type]
                       trainer.device, c.keep_graph, seed=None, precision=trainer.precision)

    def act_and_update():
        trainer.window.clear()
        trainer.update(replay.collect())

    return _Phase(act_and_update, a.num_envs * a.num_steps)


def _end_to_end(trainer) -> _Phase:
    a = trainer.config.algo
    return _Phase(lambda: trainer.update(trainer.collect()), a.num_envs * a.num_steps)


class _Breakdown:
    """Where the end-to-end phase's time goes: the env's steps, the policy's acting (collection less the env),
    the update's forward pass and loss, its backward pass (deferred gradients included), and the optimiser
    (gradient clipping, finiteness checks and the step). Seconds are summed while :meth:`watch` is active."""

    PARTS = ("env", "acting", "update_forward", "backward", "optimiser")

    def __init__(self, trainer):
        self.trainer, self.seconds = trainer, dict.fromkeys(self.PARTS, 0.0)
        self.updates = 0

    def watch(self, fn):
        """``fn`` (one collect + update) with its time split into :attr:`PARTS`."""
        import dpfrl.training.losses as losses

        timed: dict[str, float] = {"env": 0.0, "backward": 0.0, "optimiser": 0.0}

        def timer(name, inner):
            def wrapped(*args, **kwargs):
                start = time.perf_counter()
                try:
                    return inner(*args, **kwargs)
                finally:
                    timed[name] += time.perf_counter() - start
            return wrapped

        def run():
            env, optimizer = self.trainer.env, self.trainer.optimizer
            saved = [(env, name, getattr(env, name)) for name in ("step", "recv") if hasattr(env, name)]
            saved += [(optimizer, "step", optimizer.step), (torch.Tensor, "backward", torch.Tensor.backward),
                      (losses, "check_finite_state", losses.check_finite_state),
                      (torch.nn.utils, "clip_grad_norm_", torch.nn.utils.clip_grad_norm_)]
            try:
                for owner, name, inner in saved:
                    part = "env" if owner is env else ("backward" if name == "backward" else "optimiser")
                    setattr(owner, name, timer(part, inner))
                start = time.perf_counter()
                rollout = self.trainer.collect()
                collected = time.perf_counter()
                self.trainer.update(rollout)
                done = time.perf_counter()
            finally:
                for owner, name, inner in saved:
                    setattr(owner, name, inner)
            self.seconds["env"] += timed["env"]
            self.seconds["acting"] += collected - start - timed["env"]
            self.seconds["backward"] += timed["backward"]
            self.seconds["optimiser"] += timed["optimiser"]
            self.seconds["update_forward"] += done - collected - timed["backward"] - timed["optimiser"]
            self.updates += 1
            for key in timed:
                timed[key] = 0.0
        return run

    def report(self) -> dict[str, Any]:
        total = sum(self.seconds.values())
        return {part: {"ms_per_update": 1000 * sec / max(self.updates, 1), "share": sec / total if total else 0.0}
                for part, sec in self.seconds.items()}


class _Variant:
    """One model with its variant's settings (a precision, one value of a varied key): its trainer and its three
    measured phases."""

    def __init__(self, preset: str, kind: str, extra: Mapping[str, Any], overrides: Mapping[str, Any], root: Path,
                 profile: bool, name: str):
        from dpfrl.training.trainer import Trainer

        self.config = apply_overrides(resolve(preset, kind), merge_overrides(overrides, extra))
        self.trainer = Trainer(self.config, root / name.replace("@", "-").replace("=", "-"), progress=False)
        self.breakdown = _Breakdown(self.trainer) if profile else None
        end_to_end = _end_to_end(self.trainer)
        if self.breakdown is not None:
            end_to_end.fn = self.breakdown.watch(end_to_end.fn)
        self.phases = {"env_only_sps": _env_only(self.trainer), "policy_only_sps": _policy_only(self.trainer),
                       "end_to_end_sps": end_to_end}

    def result(self, rounds: int) -> dict[str, Any]:
        env_sps, policy_sps, train_sps = (phase.rate for phase in self.phases.values())
        out: dict[str, Any] = {
            "env_only_sps": env_sps,
            "policy_only_sps": policy_sps,
            "end_to_end_sps": train_sps,
            "end_to_end_over_env_only": train_sps / env_sps,
            "end_to_end_over_policy_only": train_sps / policy_sps,
            "end_to_end_over_slower": train_sps / min(env_sps, policy_sps),
            "end_to_end_cpu_sps": self.phases["end_to_end_sps"].cpu_rate,
            "per_round": [{name: phase.rounds[r] for name, phase in self.phases.items()} for r in range(rounds)],
            "end_to_end_cpu_per_round": self.phases["end_to_end_sps"].cpu_rounds,
            "config": {"num_envs": self.config.algo.num_envs, "num_steps": self.config.algo.num_steps,
                       "bptt_steps": self.config.algo.bptt_steps, "algo": self.config.algo.name,
                       "hidden_size": self.config.model.hidden_size,
                       "num_particles": self.trainer.model.core.num_particles,
                       "precision": self.trainer.precision.name},
        }
        if self.breakdown is not None:
            out["breakdown"] = self.breakdown.report()
        return out


def breakdown_table(result: dict[str, Any]) -> str:
    """The ``--profile`` breakdowns of a :func:`run_bench` result as a plain-text table (ms per update, share)."""
    rows = [f"{'variant':<22}" + "".join(f"{part:>21}" for part in _Breakdown.PARTS)]
    for name, r in result["results"].items():
        if "breakdown" in r:
            cells = "".join(f"{r['breakdown'][p]['ms_per_update']:>13.1f} ms {100 * r['breakdown'][p]['share']:>3.0f}%"
                            for p in _Breakdown.PARTS)
            rows.append(f"{name:<22}{cells}")
    return "\n".join(rows)


def bench_model(preset: str, kind: str, seconds: float, overrides: Mapping[str, Any],
                rounds: int = 1) -> dict[str, Any]:
    """Env-only, policy-only and end-to-end agent steps/s of one model (:func:`run_bench` with one variant)."""
    return run_bench(preset, [kind], seconds, overrides, rounds)["results"][kind]


def _variant_settings(precisions: list[str] | None,
                      vary: tuple[str, list[Any]] | None) -> list[tuple[str, dict[str, Any]]]:
    """(name suffix, overrides) of every variant of one model: each precision times each value of the varied key."""
    out: list[tuple[str, dict[str, Any]]] = [("", {})]
    if precisions:
        out = [(f"@{p}", {"precision": p}) for p in precisions]
    if vary is not None:
        key, values = vary
        out = [(f"{suffix}@{key}={value}", {**extra, key: value}) for suffix, extra in out for value in values]
    return out


def run_bench(preset: str, models: list[str], seconds: float, overrides: Mapping[str, Any], rounds: int = 1,
              precisions: list[str] | None = None, profile: bool = False,
              vary: tuple[str, list[Any]] | None = None) -> dict[str, Any]:
    """Measure every model kind in ``models`` on ``preset`` (at each of ``precisions``; None: the config's; and at
    each value of ``vary = (key, values)``, a config key); returns a JSON-ready dict. Every variant is built
    first; then each round runs every variant's three phases in turn, ``seconds / rounds`` each, so that the
    variants' figures are side by side on a machine whose speed drifts. ``profile`` adds each variant's end-to-end
    time breakdown (:class:`_Breakdown`). Results are keyed by model, ``model@precision`` with ``precisions``,
    and ``...@key=value`` with ``vary``."""
    check_number("seconds", seconds, lambda v: v > 0, expected="a finite number > 0")
    check_int("rounds", rounds, 1)
    keys = [(k + suffix, k, extra) for k in models for suffix, extra in _variant_settings(precisions, vary)]
    with tempfile.TemporaryDirectory() as tmp:
        variants = {name: _Variant(preset, k, extra, overrides, Path(tmp), profile, name) for name, k, extra in keys}
        for _ in range(rounds):
            for variant in variants.values():
                for phase in variant.phases.values():
                    phase.run(seconds / rounds)
        results = {name: variant.result(rounds) for name, variant in variants.items()}
    return {
        "preset": preset,
        "seconds_per_measurement": seconds,
        "rounds": rounds,
        "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "torch": torch.__version__, "python": platform.python_version(),
                    "native_bf16": native_bf16(torch.device("cpu")),
                    "rnn_scan_loops": "c" if native_scan_available() else "numpy"},
        "results": results,
    }
