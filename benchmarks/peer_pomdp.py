"""The velocity-masked POMDP benchmark: our GRU, LSTM and DPFRL with the automatic defaults beside sb3-contrib's
RecurrentPPO with rl-baselines3-zoo's ppo_lstm settings, in one invocation.

    python benchmarks/peer_pomdp.py --env CartPoleNoVel-v1 --seeds 0,1,2 --steps 100000 [--eval-episodes 20]
                                    [--models recurrent-ppo,gru,dpfrl] [--threads 1] [--json out.json]
                                    [--set algo.gamma=0.98 ...]

For each seed the models take turns (``--models`` order), so a machine whose speed drifts weighs them alike.
Ours: ``dpfrl.train(env, model, total_steps=--steps, seed)`` with the env's default preset (``generic`` for
CartPoleNoVel's discrete actions, ``generic-continuous`` for the Box actions of PendulumNoVel and
MountainCarContinuousNoVel), then the same
evaluation protocol as the peer's below (``--eval-episodes`` deterministic episodes with fresh beliefs, on an
env seeded apart from training: our evaluation seed 12345), with training and evaluation wall-clock, and the
training's process CPU time (less sensitive to other processes on a shared machine).
``--set KEY=VALUE`` (repeatable, VALUE in JSON as for ``dpfrl train --set``) changes the preset for our models
only, e.g. ``--set algo.gamma=0.98``.

For each seed: train ``RecurrentPPO("MlpLstmPolicy")`` for ``--steps`` env steps (summed over envs) on the
env id (``CartPoleNoVel-v1`` or ``PendulumNoVel-v1``, registered by :mod:`dpfrl.envs`, which this script
imports from the checkout it lives in), then evaluate ``--eval-episodes`` episodes with deterministic
actions on a separate env seeded ``seed + 10000`` (training envs use ``seed .. seed + n_envs - 1``), each
episode from a fresh LSTM state (``state=None`` and ``episode_start=True`` on its first step, as in
sb3-contrib's RecurrentPPO example). Returns are the raw (unnormalised) episode returns. One JSON line per
seed is printed; ``--json`` writes all runs and their summary (an existing file is refused, exit 2).

Hyperparameters (:data:`ZOO_PPO_LSTM`): rl-baselines3-zoo 2.9.2, ``rl_zoo3/hyperparams/ppo_lstm.yml``,
read from the ``rl_zoo3`` wheel; every value below is the file's, including ``normalize: True`` for *both*
envs. The zoo's ``normalize: True`` means ``VecNormalize`` (observations and rewards) with ``gamma`` set to
the algorithm's gamma, and an eval env with ``training=False, norm_reward=False`` sharing the training
statistics, which is what :func:`run_recurrent_ppo` does. ``lin_X`` is the zoo's linear schedule,
``X * progress_remaining`` (X at the start, 0 at the end). ``n_timesteps`` (1e5 for both) is the default of
``--steps``. Not reproduced from the zoo: its Monitor/log files and periodic evaluation callback.

Needs the ``peers`` extra (``pip install 'dpfrl[peers]'``); without it the script says so and exits 2.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout's dpfrl (it registers the NoVel ids)

INSTALL_HINT = "peer_pomdp: sb3-contrib is not installed; install it with: pip install 'dpfrl[peers]'"
EVAL_SEED_OFFSET = 10_000

_POLICY_KWARGS = {"ortho_init": False, "activation_fn": "relu", "lstm_hidden_size": 64, "enable_critic_lstm": True,
                  "net_arch": {"pi": [64], "vf": [64]}}
ZOO_PPO_LSTM: dict[str, dict[str, Any]] = {
    "CartPoleNoVel-v1": {
        "normalize": True, "n_envs": 8, "n_timesteps": 100_000, "policy": "MlpLstmPolicy", "n_steps": 32,
        "batch_size": 256, "gae_lambda": 0.8, "gamma": 0.98, "n_epochs": 20, "ent_coef": 0.0,
        "learning_rate": "lin_0.001", "clip_range": "lin_0.2", "policy_kwargs": _POLICY_KWARGS,
    },
    "MountainCarContinuousNoVel-v0": {
        "normalize": True, "n_envs": 8, "n_timesteps": 300_000, "policy": "MlpLstmPolicy", "batch_size": 256,
        "n_steps": 1024, "gamma": 0.9999, "learning_rate": 7.77e-05, "ent_coef": 0.00429, "clip_range": 0.1,
        "n_epochs": 10, "gae_lambda": 0.9, "max_grad_norm": 5, "vf_coef": 0.19, "use_sde": True, "sde_sample_freq": 8,
        "policy_kwargs": {"log_std_init": 0.0, "ortho_init": False, "lstm_hidden_size": 32, "enable_critic_lstm": True,
                          "net_arch": {"pi": [64], "vf": [64]}},
    },
    "PendulumNoVel-v1": {
        "normalize": True, "n_envs": 4, "n_timesteps": 100_000, "policy": "MlpLstmPolicy", "n_steps": 1024,
        "gae_lambda": 0.95, "gamma": 0.9, "n_epochs": 10, "ent_coef": 0.0, "learning_rate": 1e-3,
        "clip_range": 0.2, "use_sde": True, "sde_sample_freq": 4, "policy_kwargs": _POLICY_KWARGS,
    },
}


def linear_schedule(initial: float) -> Callable[[float], float]:
    """``initial * progress_remaining``: ``initial`` at the start of training, 0 at its end."""
    return lambda progress_remaining: initial * progress_remaining


def _schedule(value: float | str) -> float | Callable[[float], float]:
    if isinstance(value, str) and value.startswith("lin_"):
        return linear_schedule(float(value[len("lin_"):]))
    return float(value)


def _policy_kwargs(spec: dict[str, Any]) -> dict[str, Any]:
    import torch.nn as nn

    kwargs = copy.deepcopy(spec)
    if "activation_fn" in kwargs:  # absent: sb3's default (Tanh)
        kwargs["activation_fn"] = {"relu": nn.ReLU, "tanh": nn.Tanh}[kwargs["activation_fn"]]
    return kwargs


def algorithm_kwargs(env_id: str) -> dict[str, Any]:
    """RecurrentPPO keyword arguments for ``env_id`` (schedules and the activation resolved)."""
    keep = {k: v for k, v in ZOO_PPO_LSTM[env_id].items() if k not in ("normalize", "n_envs", "n_timesteps", "policy")}
    keep["learning_rate"] = _schedule(keep["learning_rate"])
    keep["clip_range"] = _schedule(keep["clip_range"])
    keep["policy_kwargs"] = _policy_kwargs(keep["policy_kwargs"])
    return keep


def _make_envs(env_id: str, n_envs: int, seed: int, gamma: float, normalize: bool, train_env=None):
    """A seeded DummyVecEnv, under VecNormalize when ``normalize`` (eval envs copy ``train_env``'s statistics)."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    import dpfrl.envs  # noqa: F401  (registers the NoVel ids)

    env = make_vec_env(env_id, n_envs=n_envs, seed=seed)
    if not normalize:
        return env
    if train_env is None:
        return VecNormalize(env, gamma=gamma)
    env = VecNormalize(env, gamma=gamma, training=False, norm_reward=False)
    env.obs_rms = copy.deepcopy(train_env.obs_rms)
    return env


def evaluate(model, env, episodes: int) -> list[float]:
    """Raw returns of ``episodes`` deterministic episodes on the 1-env VecEnv ``env``, each from a fresh LSTM state."""
    returns = []
    obs = env.reset()
    for _ in range(episodes):
        state, start, total, done = None, np.ones(1, bool), 0.0, False
        while not done:
            action, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
            obs, rewards, dones, _ = env.step(action)  # the VecEnv resets itself at the end of an episode
            if hasattr(env, "get_original_reward"):  # VecNormalize: the raw reward
                rewards = env.get_original_reward()
            total += float(np.asarray(rewards)[0])
            done, start = bool(dones[0]), np.zeros(1, bool)
        returns.append(total)
    return returns


def run_recurrent_ppo(env_id: str, seed: int, total_steps: int, eval_episodes: int = 20, threads: int = 1) -> dict:
    """Train RecurrentPPO (zoo ppo_lstm settings) on ``env_id`` for ``total_steps`` env steps, then evaluate it.

    Returns ``{"env", "seed", "steps", "eval_mean", "eval_std", "eval_returns", "train_seconds", "train_cpu_seconds", "eval_seconds"}``
    (``steps``: env steps actually taken, whole rollouts; returns are raw episode returns).
    """
    import torch
    from sb3_contrib import RecurrentPPO

    if env_id not in ZOO_PPO_LSTM:
        raise ValueError(f"no zoo ppo_lstm settings for {env_id!r}; use one of: {', '.join(ZOO_PPO_LSTM)}")
    torch.set_num_threads(threads)
    spec = ZOO_PPO_LSTM[env_id]
    kwargs = algorithm_kwargs(env_id)
    train_env = _make_envs(env_id, spec["n_envs"], seed, kwargs["gamma"], spec["normalize"])
    model = RecurrentPPO(spec["policy"], train_env, seed=seed, device="cpu", verbose=0, **kwargs)
    start, cpu_start = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=total_steps)
    train_seconds, train_cpu = time.perf_counter() - start, time.process_time() - cpu_start
    eval_env = _make_envs(env_id, 1, seed + EVAL_SEED_OFFSET, kwargs["gamma"], spec["normalize"], train_env)
    start = time.perf_counter()
    returns = evaluate(model, eval_env, eval_episodes)
    eval_seconds = time.perf_counter() - start
    train_env.close()
    eval_env.close()
    return {
        "env": env_id, "seed": seed, "steps": int(model.num_timesteps), "eval_mean": float(np.mean(returns)),
        "eval_std": float(np.std(returns)), "eval_returns": returns, "train_seconds": round(train_seconds, 2),
        "train_cpu_seconds": round(train_cpu, 2), "eval_seconds": round(eval_seconds, 2),
    }


def run_ours(env_id: str, model: str, seed: int, total_steps: int, eval_episodes: int = 20, threads: int = 1,
             overrides: dict[str, Any] | None = None, preset: str | None = None) -> dict:
    """Train one of our models with ``preset`` (None: the env's default) plus ``overrides``
    (``{"algo.gamma": 0.98}``) and evaluate it like the peer (fresh beliefs)."""
    import tempfile

    import dpfrl

    with tempfile.TemporaryDirectory() as tmp:
        start, cpu_start = time.perf_counter(), time.process_time()
        run = dpfrl.train(env_id, model=model, total_steps=total_steps, seed=seed, run_dir=Path(tmp) / "run",
                          torch_threads=threads, eval_episodes=0, preset=preset,
                          **{key.replace(".", "__"): value for key, value in (overrides or {}).items()})
        train_seconds, train_cpu = time.perf_counter() - start, time.process_time() - cpu_start
        start = time.perf_counter()
        result = run.evaluate(episodes=eval_episodes)
        eval_seconds = time.perf_counter() - start
    return {"model": model, "env": env_id, "seed": seed, "steps": int(run.summary["step"]), "eval_mean": result["mean"],
            "eval_std": result["std"], "eval_returns": result["returns"], "train_seconds": round(train_seconds, 2),
            "train_cpu_seconds": round(train_cpu, 2), "eval_seconds": round(eval_seconds, 2)}


def _by_model(runs: list[dict]) -> dict:
    """Per model: mean over seeds of the evaluation mean, its standard error over seeds, and the mean wall-clock and
    CPU time of training."""
    out = {}
    for model in dict.fromkeys(r["model"] for r in runs):
        means = np.array([r["eval_mean"] for r in runs if r["model"] == model])
        seconds = [r["train_seconds"] for r in runs if r["model"] == model]
        cpu = [r["train_cpu_seconds"] for r in runs if r["model"] == model]
        out[model] = {"seeds": len(means), "eval_mean": float(means.mean()),
                      "eval_se": float(means.std(ddof=1) / np.sqrt(len(means))) if len(means) > 1 else None,
                      "per_seed": means.tolist(), "train_seconds_mean": float(np.mean(seconds)),
                      "train_cpu_seconds_mean": float(np.mean(cpu))}
    return out


def _parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="CartPoleNoVel-v1", choices=sorted(ZOO_PPO_LSTM))
    parser.add_argument("--seeds", default="0", help="comma-separated seeds, e.g. 0,1,2")
    parser.add_argument("--steps", type=int, default=None, help="env steps per seed (default: the zoo's n_timesteps)")
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--models", default="recurrent-ppo,gru,dpfrl",
                        help="comma-separated: recurrent-ppo (the peer) and any of our models (the env's default preset)")
    parser.add_argument("--json", default=None, help="write all runs here (must not exist)")
    parser.add_argument("--preset", default=None, help="our models' preset (default: the env's, from its action space)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="a preset override for our models (VALUE in JSON), e.g. algo.gamma=0.98")
    return parser.parse_args(argv)


def default_preset_of(env_id: str) -> str:
    """The preset ``dpfrl.train(env_id)`` trains with (chosen from the env's action space)."""
    from dpfrl.experiments.runspec import RunSpec, spec_preset

    return spec_preset(RunSpec(None, None, None, env=env_id))


def parse_overrides(flags: list[str], models: list[str], env_id: str = "CartPoleNoVel-v1",
                    preset: str | None = None) -> dict[str, Any]:
    """``["algo.gamma=0.98"]`` -> ``{"algo.gamma": 0.98}``: applied to the default preset of ``env_id`` for each of
    our ``models`` as ``dpfrl train --set`` applies them, and read back typed; raises ValueError with one line
    naming the flag."""
    from dpfrl.errors import ConfigError
    from dpfrl.experiments.presets import resolve
    from dpfrl.training.config import apply_overrides, parse_override_flags

    data: dict[str, Any] = {}
    try:
        overrides = parse_override_flags(flags)
        for model in [m for m in models if m != "recurrent-ppo"] or ["gru"]:
            data = apply_overrides(resolve(preset or default_preset_of(env_id), model), overrides).to_dict()
    except (ConfigError, ValueError) as exc:
        raise ValueError(f"--set: {exc}") from None
    out: dict[str, Any] = {}
    for key in overrides:
        node: Any = data
        for part in key.split("."):
            node = node[part]
        out[key] = node
    return out


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit status."""
    args = _parse(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        print(f"peer_pomdp: --seeds must be comma-separated ints, got {args.seeds!r}; pass e.g. --seeds 0,1,2", file=sys.stderr)
        return 2
    if not seeds or (args.steps is not None and args.steps < 1) or args.eval_episodes < 1 or args.threads < 1:
        print("peer_pomdp: --seeds needs at least one seed and --steps/--eval-episodes/--threads must be >= 1", file=sys.stderr)
        return 2
    if args.json and os.path.exists(args.json):
        print(f"peer_pomdp: {args.json} exists; pass a new --json path (results are never overwritten)", file=sys.stderr)
        return 2
    models = [m for m in args.models.split(",") if m.strip()]
    try:
        overrides = parse_overrides(args.overrides, models, args.env, args.preset)
    except ValueError as exc:
        print(f"peer_pomdp: {exc}", file=sys.stderr)
        return 2
    try:
        import sb3_contrib  # noqa: F401
    except ImportError:
        print(INSTALL_HINT, file=sys.stderr)
        return 2
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    steps = args.steps or ZOO_PPO_LSTM[args.env]["n_timesteps"]
    runs = []
    for seed in seeds:
        for model in models:
            if model == "recurrent-ppo":
                runs.append({"model": model, **run_recurrent_ppo(args.env, seed, steps, args.eval_episodes, args.threads)})
            else:
                runs.append(run_ours(args.env, model, seed, steps, args.eval_episodes, args.threads, overrides, args.preset))
            print(json.dumps({k: v for k, v in runs[-1].items() if k != "eval_returns"}), flush=True)
    summary = {"env": args.env, "peer": "sb3_contrib.RecurrentPPO, rl-baselines3-zoo ppo_lstm hyperparameters",
               "ours": f"dpfrl {args.preset or default_preset_of(args.env)} preset", "overrides": overrides,
               "requested_steps": steps, "seeds": seeds,
               "eval_episodes": args.eval_episodes,
               "threads": args.threads, "by_model": _by_model(runs), "runs": runs}
    print(json.dumps(summary["by_model"]), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
