"""``dpfrl bench``: agent steps/s for env-only, policy-only (acting forward + update forward/backward) and
end-to-end training, for each model kind, measured side by side in one process.

Each figure is agent steps (summed over envs) per second of wall time, measured over ``seconds`` after one
warm-up iteration. Policy-only replays one stored rollout through the same acting and update code the
trainer runs, without stepping the env.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from typing import Any

import numpy as np
import torch

from dpfrl.actor_critic import record_step
from dpfrl.config import apply_overrides
from dpfrl.presets import resolve

__all__ = ["run_bench"]


def _rate(fn, steps_per_call: int, seconds: float) -> float:
    fn()  # warm-up
    calls, start = 0, time.perf_counter()
    while True:
        fn()
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return calls * steps_per_call / elapsed


def _env_only(trainer, seconds: float) -> float:
    env, n = trainer.env, trainer.config.algo.num_envs
    rng = np.random.default_rng(0)
    if trainer.model.discrete:
        actions = lambda: rng.integers(0, env.single_action_space.n, n)  # noqa: E731
    else:
        low, high = env.single_action_space.low, env.single_action_space.high
        actions = lambda: rng.uniform(low, high, (n, *low.shape)).astype(np.float32)  # noqa: E731
    return _rate(lambda: env.step(actions()), n, seconds)


def _policy_only(trainer, seconds: float) -> float:
    """Acting forward over a stored rollout plus the update, as the trainer runs them, without the env."""
    rollout = trainer.collect()
    rollout.graph = None
    a, model = trainer.config.algo, trainer.model

    def act_and_update():
        graph: dict = {}
        with torch.set_grad_enabled(trainer.fused_a2c):
            state = rollout.start_state
            for t in range(a.num_steps):
                noise = None if rollout.noise is None else rollout.noise.at(t)
                out = model.step(state, rollout.obs[t], rollout.episode_starts[t], noise)
                with torch.no_grad():
                    action = model.sample(out.dist, False, trainer.generator)
                record_step(graph, model, out, rollout.actions[t])
                state = model.with_action(out.state, action)
        if trainer.fused_a2c:
            rollout.graph = {k: torch.stack(v) for k, v in graph.items()}
        trainer.window.clear()
        trainer.update(rollout)

    return _rate(act_and_update, a.num_envs * a.num_steps, seconds)


def _end_to_end(trainer, seconds: float) -> float:
    a = trainer.config.algo
    return _rate(lambda: trainer.update(trainer.collect()), a.num_envs * a.num_steps, seconds)


def bench_model(preset: str, kind: str, seconds: float, overrides: list[str]) -> dict[str, Any]:
    from dpfrl.trainer import Trainer

    config = apply_overrides(resolve(preset, kind), list(overrides))
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(config, tmp, progress=False)
        env_sps = _env_only(trainer, seconds)
        policy_sps = _policy_only(trainer, seconds)
        train_sps = _end_to_end(trainer, seconds)
    return {
        "env_only_sps": env_sps,
        "policy_only_sps": policy_sps,
        "end_to_end_sps": train_sps,
        "end_to_end_over_env_only": train_sps / env_sps,
        "end_to_end_over_policy_only": train_sps / policy_sps,
        "end_to_end_over_slower": train_sps / min(env_sps, policy_sps),
        "config": {"num_envs": config.algo.num_envs, "num_steps": config.algo.num_steps,
                   "bptt_steps": config.algo.bptt_steps, "algo": config.algo.name,
                   "hidden_size": config.model.hidden_size,
                   "num_particles": _num_particles(config)},
    }


def run_bench(preset: str, models: list[str], seconds: float, overrides: list[str]) -> dict[str, Any]:
    """Measure every model kind in ``models`` on ``preset``; returns a JSON-ready dict."""
    results = {kind: bench_model(preset, kind, seconds, overrides) for kind in models}
    return {
        "preset": preset,
        "seconds_per_measurement": seconds,
        "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "torch": torch.__version__, "python": platform.python_version()},
        "results": results,
    }



def _num_particles(config) -> int | None:
    if config.model.kind == "dpfrl":
        return config.model.belief.num_particles
    if config.model.kind == "dvrl":
        return config.model.dvrl.num_particles
    return None
