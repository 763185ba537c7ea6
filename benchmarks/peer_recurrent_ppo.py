"""Peer benchmark: our end-to-end training throughput vs sb3-contrib's RecurrentPPO on the same Flickering Atari env.

    python benchmarks/peer_recurrent_ppo.py [--seconds 60] [--rounds 3] [--threads 1] [--game Pong] [--env-groups 1]
                                            [--json out.json]

Both sides train on the same env configuration -- our :class:`~dpfrl.envs.atari.FlickeringAtariVecEnv`
(ale-py's batched C++ vector env, one 84x84 gray frame, flicker probability 0.5, sticky actions, 16 envs)
-- in one process, taking turns in ``--rounds`` rounds of ``--seconds / --rounds`` each:

* ours: the ``flickering-atari-<Game>`` preset (A2C, 16 envs x 5 steps, DPFRL K=15 H=256 by default), the
  same loop as ``dpfrl bench``'s end-to-end figure (``trainer.update(trainer.collect())``).
* peer: ``RecurrentPPO("CnnLstmPolicy")`` with 16 envs, 32-step rollouts and 1 epoch over the rollout as
  one minibatch (``--batch-size``, default 16*32: one gradient step per rollout, as A2C takes), its other
  settings at their defaults (NatureCNN + LSTM 256), through :class:`SB3FlickeringAtari`.

Figures are agent steps (summed over envs) per second of wall time over ``--seconds`` each (all rounds
together), after one warm-up rollout+update each. The JSON line holds both, their ratio (ours / peer), every
round's figures and the thread settings.
``--threads N`` sets ``torch.set_num_threads(N)`` and the C++ env's worker threads for both sides.

Needs the ``peers`` extra (``pip install 'dpfrl[peers]'``); without it the script says so and exits 2.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from typing import Any

import numpy as np
import torch

INSTALL_HINT = "peer_recurrent_ppo: sb3-contrib is not installed; install it with: pip install 'dpfrl[peers]'"


def _sb3():
    try:
        import sb3_contrib
        import stable_baselines3
        from stable_baselines3.common.vec_env import VecEnv
    except ImportError:
        return None
    return sb3_contrib, stable_baselines3, VecEnv


def make_adapter(vec_env_base):
    """The SB3 VecEnv adapter class, built on SB3's ``VecEnv`` (imported lazily, as SB3 is optional)."""

    class SB3FlickeringAtari(vec_env_base):
        """SB3 ``VecEnv`` over a gymnasium NEXT_STEP vector env that reports the dpfrl info arrays.

        SB3 resets an env inside the step that ends its episode; NEXT_STEP envs return the terminal
        observation at that step and the reset observation one step later (ignoring that step's
        action, reward 0). A batched C++ env cannot step one env alone, so this adapter keeps the
        env's timing: at a done step ``obs[i]`` is the terminal observation, also given as
        ``infos[i]["terminal_observation"]`` (with ``TimeLimit.truncated``), and the next step, whose
        action the env ignores, brings the reset observation with reward 0 and no done. That costs the
        peer one ignored action per training episode (Pong has no lives: about one step in 800-4000),
        and keeps the env work -- the thing a throughput comparison needs equal -- the same as ours.
        ``infos[i]["episode"]`` carries the unclipped full-game return and length (SB3's Monitor keys).
        Observations are uint8 ``[N, 1, 84, 84]`` (channel first), actions discrete.
        """

        def __init__(self, env):
            self.env = env
            super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)
            self._actions = None

        def reset(self):
            seed = self._seeds[0] if getattr(self, "_seeds", None) else None
            obs, _ = self.env.reset(seed=seed)
            self._reset_seeds()
            return obs

        def step_async(self, actions) -> None:
            self._actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)

        def step_wait(self):
            obs, reward, terminated, truncated, info = self.env.step(self._actions)
            dones = terminated | truncated
            infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = obs[i]
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            for i in np.flatnonzero(info["episode_done"]):
                infos[i]["episode"] = {"r": float(info["episode_return"][i]), "l": int(info["episode_length"][i])}
            return obs, reward.astype(np.float32), dones, infos

        def close(self) -> None:
            self.env.close()

        def get_attr(self, attr_name, indices=None):
            return [getattr(self.env, attr_name, None) for _ in self._get_indices(indices)]

        def set_attr(self, attr_name, value, indices=None) -> None:
            setattr(self.env, attr_name, value)

        def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
            return [getattr(self.env, method_name)(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False for _ in self._get_indices(indices)]

        def _get_indices(self, indices):
            if indices is None:
                return range(self.num_envs)
            return [indices] if isinstance(indices, int) else list(indices)

    return SB3FlickeringAtari


class Ours:
    """Our trainer on the ``flickering-atari-<game>`` preset; ``run(seconds)`` times whole collect+update cycles."""

    def __init__(self, game: str, model: str, threads: int | None, num_envs: int, env_groups: int = 1):
        from dpfrl.experiments.presets import resolve
        from dpfrl.training.config import apply_overrides
        from dpfrl.training.trainer import Trainer

        overrides = {"algo.num_envs": num_envs, "env.options.env_groups": env_groups}
        if threads:
            overrides.update({"torch_threads": threads, "env.options.num_threads": threads})
        self.config = config = apply_overrides(resolve(f"flickering-atari-{game}", model), overrides)
        self._tmp = tempfile.TemporaryDirectory()
        self.trainer = Trainer(config, self._tmp.name, progress=False)
        self.trainer.update(self.trainer.collect())  # warm-up
        self.steps, self.seconds, self.updates, self.rounds = 0, 0.0, 0, []
        a = config.algo
        self.info = {"algo": a.name, "model": config.model.kind, "num_envs": a.num_envs, "num_steps": a.num_steps,
                     "hidden_size": config.model.hidden_size, "env_groups": env_groups,
                     "num_particles": config.model.belief.num_particles if model == "dpfrl" else None}

    def run(self, seconds: float) -> None:
        a = self.config.algo
        calls, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            self.trainer.update(self.trainer.collect())
            calls += 1
        elapsed = time.perf_counter() - start
        self.steps, self.seconds, self.updates = self.steps + calls * a.num_envs * a.num_steps, \
            self.seconds + elapsed, self.updates + calls
        self.rounds.append(calls * a.num_envs * a.num_steps / elapsed)

    def close(self) -> None:
        self.trainer.env.close()
        self._tmp.cleanup()


class Peer:
    """sb3-contrib RecurrentPPO on the same env; ``run(seconds)`` times whole rollout+update cycles."""

    def __init__(self, game: str, threads: int | None, num_envs: int, n_steps: int, batch_size: int,
                 n_epochs: int):
        sb3_contrib, _, vec_env_base = _sb3()
        from stable_baselines3.common.callbacks import BaseCallback

        from dpfrl.envs.atari import FlickeringAtariVecEnv

        class Timer(BaseCallback):
            """Records rollout starts; stops learn() once ``budget`` seconds passed since the first one."""

            def __init__(self):
                super().__init__()
                self.starts: list[tuple[float, int]] = []
                self.budget = 0.0

            def _on_rollout_start(self) -> None:
                self.starts.append((time.perf_counter(), self.num_timesteps))

            def _on_step(self) -> bool:
                return len(self.starts) < 2 or time.perf_counter() - self.starts[0][0] < self.budget

        env = FlickeringAtariVecEnv(game, num_envs=num_envs, seed=0, flicker_prob=0.5, num_threads=threads)
        self.venv = make_adapter(vec_env_base)(env)
        self.model = sb3_contrib.RecurrentPPO("CnnLstmPolicy", self.venv, n_steps=n_steps, batch_size=batch_size,
                                              n_epochs=n_epochs, learning_rate=1e-4, gamma=0.99, seed=0,
                                              device="cpu", verbose=0)
        self.timer = Timer()
        self._learn(0.0)  # warm-up: one rollout+update
        self.steps, self.seconds, self.updates, self.rounds = 0, 0.0, 0, []
        self.info = {"algo": "RecurrentPPO", "policy": "CnnLstmPolicy", "num_envs": num_envs, "n_steps": n_steps,
                     "n_epochs": n_epochs, "batch_size": batch_size,
                     "lstm_hidden_size": self.model.policy.lstm_actor.hidden_size}

    def _learn(self, seconds: float) -> None:
        self.timer.starts, self.timer.budget = [], seconds
        self.model.learn(total_timesteps=10**12, callback=self.timer, reset_num_timesteps=False)

    def run(self, seconds: float) -> None:
        """Whole cycles from the first rollout start of this call to the start of the one learn() stopped in."""
        self._learn(seconds)
        (t0, s0), (t1, s1) = self.timer.starts[0], self.timer.starts[-1]
        self.steps, self.seconds = self.steps + s1 - s0, self.seconds + t1 - t0
        self.updates += len(self.timer.starts) - 1
        self.rounds.append((s1 - s0) / (t1 - t0))

    def close(self) -> None:
        self.venv.close()


def _summary(side) -> dict[str, Any]:
    return {"sps": side.steps / side.seconds, "updates": side.updates, "seconds": side.seconds,
            "per_round_sps": side.rounds, "config": side.info}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="measurement time per side (over all rounds)")
    parser.add_argument("--rounds", type=int, default=3, help="the two sides take turns in this many rounds")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads and C++ env threads for both sides (default: the libraries' defaults)")
    parser.add_argument("--game", default="Pong")
    parser.add_argument("--model", default="dpfrl", help="our policy kind (dpfrl or gru)")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--n-steps", type=int, default=32, help="peer rollout length")
    parser.add_argument("--n-epochs", type=int, default=1, help="peer epochs per rollout")
    parser.add_argument("--batch-size", type=int, default=None, help="peer minibatch (default num_envs*n_steps)")
    parser.add_argument("--env-groups", type=int, default=1,
                        help="our env split into this many pipelined groups (env.options.env_groups)")
    parser.add_argument("--json", help="also write the result here (a new file)")
    args = parser.parse_args(argv)
    if _sb3() is None:
        print(INSTALL_HINT, file=sys.stderr)
        return 2
    from dpfrl.envs.atari import resolve_game

    try:
        resolve_game(args.game)
    except ValueError as exc:
        print(f"peer_recurrent_ppo: {exc}", file=sys.stderr)
        return 2
    if args.num_envs % max(args.env_groups, 1) or args.env_groups < 1:
        print(f"peer_recurrent_ppo: --env-groups must divide --num-envs ({args.num_envs}), got {args.env_groups}",
              file=sys.stderr)
        return 2
    if args.rounds < 1 or args.seconds <= 0:
        print(f"peer_recurrent_ppo: --rounds must be >= 1 and --seconds > 0, got {args.rounds} and {args.seconds}",
              file=sys.stderr)
        return 2
    if args.json and os.path.exists(args.json):
        print(f"peer_recurrent_ppo: {args.json} exists; pass a new --json path", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    ours = Ours(args.game, args.model, args.threads, args.num_envs, args.env_groups)
    peer = Peer(args.game, args.threads, args.num_envs, args.n_steps, args.batch_size or args.num_envs * args.n_steps,
                args.n_epochs)
    for _ in range(args.rounds):  # take turns, so that both sides see the same drift of the machine's speed
        ours.run(args.seconds / args.rounds)
        peer.run(args.seconds / args.rounds)
    ours.close()
    peer.close()
    ours, peer = _summary(ours), _summary(peer)
    _, sb3, _ = _sb3()
    import sb3_contrib

    result = {
        "env": f"flickering-atari-{args.game}", "seconds_per_measurement": args.seconds, "rounds": args.rounds,
        "ours_sps": ours["sps"], "peer_sps": peer["sps"], "ours_over_peer": ours["sps"] / peer["sps"],
        "ours": ours, "peer": peer,
        "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(), "env_threads": args.threads,
                    "torch": torch.__version__, "stable_baselines3": sb3.__version__,
                    "sb3_contrib": sb3_contrib.__version__, "python": platform.python_version()},
    }
    text = json.dumps(result)
    print(text)
    if args.json:
        with open(args.json, "x") as handle:
            handle.write(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
