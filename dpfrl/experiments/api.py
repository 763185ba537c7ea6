"""The Python API: ``dpfrl.train(env, ...) -> Run``, ``dpfrl.load(run_dir) -> Run`` and ``Run.policy.predict``.

    import dpfrl

    run = dpfrl.train("CartPoleNoVel-v1", model="gru", total_steps=100_000, algo__lr=1e-3)
    print(run.summary["eval"]["mean"], run.evaluate(episodes=20)["mean"])
    run = dpfrl.load(run.run_dir)
    action, state = run.policy.predict(obs, state=None, episode_start=None, deterministic=True)

**env** is one of

* an env family of ours (``"cue-memory"``, ``"mountain-hike"``, ...), trained with its own preset;
* a registered Gymnasium id (``"CartPoleNoVel-v1"``), Gymnasium's ``"module:EnvId"`` (the module is imported
  first, as ``gymnasium.make`` does), ``"gym:<id>"``, or ``"popgym:<Name>"`` (POPGym's ``popgym-<Name>-v0``),
  trained with the ``generic`` preset unless ``preset`` names another;
* a callable returning a ``gymnasium.Env``: it is registered in this process under a generated id
  (``dpfrl-user/<name>-v0``) and the run's config names that id. A callable cannot be saved in config.json,
  so such a run is evaluated in-process, and ``load(run_dir, env=the_same_callable)`` loads it back;
* a Gymnasium ``SyncVectorEnv``/``AsyncVectorEnv``: used as a recipe, not stepped: its first ``env_fns`` entry
  is registered as above and the run uses ``num_envs`` copies of it (``algo.num_envs`` = its ``num_envs``), with
  the same caveat. A vector env of one of our families runs as that family (saveable).

**Overrides**: every other keyword is a config field path with ``__`` (or ``.``) between the parts and a
Python value: ``algo__lr=3e-4``, ``model__belief__num_particles=8``, ``env__options__delay=3``,
``env__wrappers=[{"name": "flicker", "p": 0.5}]``; a dict works too: ``dpfrl.train(env, **{"algo.lr": 3e-4})``.
They are applied after the preset, ``model`` and ``algo`` (as the CLI's ``--set``). ``dpfrl train
--print-config`` shows every key.

**Errors**: bad input raises a ``ValueError`` with one line (:class:`~dpfrl.errors.ConfigError` for the
config, :class:`~dpfrl.errors.EnvError` for the env, :class:`~dpfrl.errors.RunDirError` for a ``run_dir`` that
exists, unless ``overwrite=True`` and it holds a dpfrl run, or one another process is writing); a run stopped on a
non-finite value raises :class:`~dpfrl.errors.NonFiniteError` naming the checkpoint that was kept. ``predict``
raises a one-line ValueError for an observation that does not fit the observation space or a state that is not
this policy's for the batch; ``load`` a ConfigError for a device other than cpu, cuda or cuda:N.

**predict** follows sb3-contrib's ``RecurrentPPO.predict``: ``obs`` is a batch ``[n_envs, ...]`` or one
observation; ``state=None`` starts fresh beliefs; ``episode_start`` (``[n_envs]`` bools, default: all true when
``state`` is None, else all false) marks envs whose episode starts with this observation, whose belief is
reset. Pass the returned state back with ``episode_start = terminated | truncated`` of the previous step.

**POPGym**: for ``popgym-*`` envs the summary also holds ``mmer``, POPGym's max-mean episodic return
(:func:`max_mean_episodic_return`).
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from dpfrl.checks import check_int
from dpfrl.envs.factory import ENV_FAMILIES, canonical_env_name, check_gym_id, env_class
from dpfrl.errors import EXIT_NON_FINITE, ConfigError, EnvError, NonFiniteError
from dpfrl.experiments.lifecycle import run_training
from dpfrl.experiments.popgym import is_popgym, max_mean_episodic_return
from dpfrl.experiments.run_dir import default_run_dir, env_label, read_json, read_summary, saved_preset
from dpfrl.experiments.runspec import RunSpec, resolve_config, spec_preset
from dpfrl.models.actor_critic import ActorCritic, PolicyState
from dpfrl.training.checkpoint import checkpoint_config, find_checkpoint, load_checkpoint
from dpfrl.training.config import TrainConfig, merge_overrides, stored_config
from dpfrl.training.evaluation import DEFAULT_EVAL_SEED, evaluate, load_policy
from dpfrl.training.trainer import resolve_device

__all__ = ["CALLABLE_NAMESPACE", "Policy", "Run", "is_popgym", "load", "max_mean_episodic_return", "train"]

CALLABLE_NAMESPACE = "dpfrl-user"
"""Gymnasium namespace of the ids under which callables passed as ``env`` are registered."""


class Policy:
    """A trained policy acting outside training, in sb3-contrib's recurrent convention (see the module docstring).

    Parameters
    ----------
    model : ActorCritic
        The trained model (put in evaluation mode).
    seed : int
        Seeds the generator of the belief noise and of sampled actions, so equal calls give equal actions.

    Attributes
    ----------
    observation_space, action_space : gymnasium.Space
        The spaces the model was trained on (the observation space after flattening).
    """

    def __init__(self, model: ActorCritic, seed: int = 0):
        self.model = model.eval()
        self.observation_space, self.action_space = model.obs_space, model.action_space
        self.generator = torch.Generator(device=model.critic[-1].weight.device)  # type: ignore[arg-type]
        self.seed(seed)

    def seed(self, seed: int) -> None:
        """Restart the generator of the belief noise and sampled actions."""
        self.generator.manual_seed(int(seed))

    def initial_state(self, n_envs: int = 1) -> PolicyState:
        """Fresh beliefs for ``n_envs`` envs (what ``state=None`` means)."""
        return self.model.initial_state(n_envs)

    def predict(self, obs: Any, state: PolicyState | None = None, episode_start: Any = None,
                deterministic: bool = False) -> tuple[np.ndarray, PolicyState]:
        """The actions for ``obs`` and the next recurrent state.

        Parameters
        ----------
        obs : array-like
            A batch of observations ``[n_envs, ...]``, or one observation (which gives one action).
        state : PolicyState or None
            The state returned by the previous call; None starts fresh beliefs for every env.
        episode_start : array-like of bool, optional
            ``[n_envs]``: True where this observation starts an episode (that env's belief is reset). Default:
            all True when ``state`` is None, else all False. Pass ``terminated | truncated`` of the previous step.
        deterministic : bool
            Take the most likely action instead of sampling one.

        Returns
        -------
        action : numpy.ndarray
            In the env's own units, ready for ``env.step``: Discrete and MultiDiscrete indices shifted by the
            space's ``start``, MultiBinary as int8, and Box actions mapped onto the space's bounds when the model
            was trained with ``model.action_scaling``.
        state : PolicyState
            The state to pass to the next call.

        Raises
        ------
        ValueError
            One line, for an observation that does not fit the observation space (shape, numbers) or a state
            that is not this policy's for ``n_envs`` envs (what ``predict`` returned for such a batch).
        """
        obs_arr, single = self._observations(obs)
        n = obs_arr.shape[0]
        if state is not None:
            problem = _state_problem(self.model.initial_state(n), state, "state")
            if problem is not None:
                raise ValueError(f"{problem}; pass the state predict returned for this policy and a batch of {n} "
                                 f"observation{'s' if n != 1 else ''}, or state=None for fresh beliefs")
        if episode_start is None:
            start = np.full(n, state is None, dtype=bool)
        else:
            try:
                start = np.asarray(episode_start, dtype=bool).reshape(-1)
            except (TypeError, ValueError):
                raise ValueError(f"episode_start: expected {n} bools (one per env), got {episode_start!r}") from None
            if start.shape[0] != n:
                raise ValueError(f"episode_start: expected {n} values (one per env), got {start.shape[0]}")
        action, state = self.model.act(obs_arr, state, start, deterministic, self.generator)
        env_action = self.model.env_action(torch.as_tensor(action))
        return (env_action[0] if single else env_action), state

    def _observations(self, obs: Any) -> tuple[np.ndarray, bool]:
        """``(obs [n, *shape], single)``: ``obs`` checked against the observation space."""
        space = self.observation_space
        shape = tuple(space.shape or ())
        layout = getattr(space, "layout", None)
        if layout is not None and isinstance(obs, (dict, tuple)):
            try:
                flat = layout.flatten(obs)
            except (KeyError, IndexError, TypeError, ValueError) as exc:
                shown = getattr(space, "source", space)
                raise ValueError(f"obs: does not fit the observation space {shown} ({_first_line(exc)})") from None
            obs = flat
        try:
            arr = np.asarray(obs)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"obs: not an array of numbers ({_first_line(exc)}); expected shape {shape} or "
                             f"(n_envs, {', '.join(map(str, shape))})") from None
        if arr.dtype.kind not in "biuf":
            raise ValueError(f"obs: expected numbers for the observation space {space}, got an array of dtype {arr.dtype}")
        if arr.shape == shape:
            return arr[None], True
        if arr.ndim == len(shape) + 1 and arr.shape[1:] == shape and arr.shape[0] >= 1:
            return arr, False
        raise ValueError(f"obs: expected shape {shape} (one observation) or (n_envs, {', '.join(map(str, shape))}) "
                         f"for the observation space {space}, got shape {arr.shape}")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _state_problem(expected: Any, given: Any, path: str) -> str | None:
    """Where ``given`` differs from ``expected`` (a fresh state of the same batch) in structure, shape or
    dtype; None when it fits."""
    if expected is None or given is None:
        return None if expected is given else f"{path}: expected {'None' if expected is None else 'a tensor state'}, got " \
                                             f"{type(given).__name__}"
    if isinstance(expected, torch.Tensor):
        if not isinstance(given, torch.Tensor):
            return f"{path}: expected a tensor, got {type(given).__name__}"
        if given.shape != expected.shape or given.dtype != expected.dtype:
            return (f"{path}: has shape {tuple(given.shape)} ({given.dtype}), but this policy and batch need "
                    f"{tuple(expected.shape)} ({expected.dtype})")
        return None
    if isinstance(expected, tuple):
        if type(given) is not type(expected) or len(given) != len(expected):
            return f"{path}: expected a {type(expected).__name__} of {len(expected)} parts, got {type(given).__name__}"
        fields = getattr(expected, "_fields", None) or [f"[{i}]" for i in range(len(expected))]
        for name, e, g in zip(fields, expected, given, strict=True):
            found = _state_problem(e, g, f"{path}.{name}" if not name.startswith("[") else f"{path}{name}")
            if found is not None:
                return found
        return None
    return None if type(given) is type(expected) else f"{path}: expected {type(expected).__name__}, got {type(given).__name__}"


@dataclasses.dataclass
class Run:
    """A finished (or loaded) training run, as :func:`train` and :func:`load` return it."""

    config: TrainConfig
    """The run's full config (as saved in config.json and the checkpoint)."""
    run_dir: Path
    """Where its metrics, checkpoint, config.json and summary.json are."""
    summary: dict[str, Any]
    """summary.json: status, steps, wall-clock, training return, the final evaluation (``eval``), POPGym's ``mmer``."""
    policy: Policy
    """The trained policy (:meth:`Policy.predict`)."""
    preset: str | None = None
    """The preset the run started from."""

    def evaluate(self, episodes: int = 20, deterministic: bool = True, seed: int = DEFAULT_EVAL_SEED) -> dict[str, Any]:
        """Score the policy on fresh episodes (see :func:`dpfrl.training.evaluation.evaluate`).

        Parameters
        ----------
        episodes : int
            How many episodes to score (>= 1); each starts with a fresh belief.
        deterministic : bool
            Take the most likely action instead of sampling one.
        seed : int
            Seed of the new evaluation env (distinct from the training seeds by default).

        Returns
        -------
        dict
            ``mean``, ``std``, ``min``, ``max``, ``returns`` (one per episode) and further statistics.
        """
        check_int("episodes", episodes, 1)
        return evaluate(self.policy.model, self.config, episodes, seed=seed, deterministic=deterministic,
                        device=self.config.device)


# ----------------------------------------------------------------------------- train
def train(env: Any, model: str = "dpfrl", algo: str | None = None, total_steps: int | None = None,
          run_dir: str | Path | None = None, seed: int = 0, preset: str | None = None, overwrite: bool = False,
          progress: bool = False, **overrides: Any) -> Run:
    """Train ``model`` on ``env`` and return the finished :class:`Run`.

    Parameters
    ----------
    env : str, callable or gymnasium vector env
        What to train on: one of our env families (``"mountain-hike"``, ``"cue-memory"``, ...), a Gymnasium id
        (``"CartPoleNoVel-v1"``, ``"module:EnvId"``, ``"gym:<id>"``), ``"popgym:<Name>"``, a callable returning a
        ``gymnasium.Env``, or a Sync/AsyncVectorEnv used as a recipe (see the module docstring).
    model : str
        A named model (``dpfrl models``): ``"dpfrl"``, ``"gru"``, ``"lstm"``, ``"dvrl"``, ``"ff"``, or an ablation.
    algo : str, optional
        ``"a2c"`` or ``"ppo"``; None keeps the preset's algorithm.
    total_steps : int, optional
        Agent steps summed over the envs; None keeps the preset's budget.
    run_dir : str or Path, optional
        Where the run is written; default ``runs/<env>-<model>-<algo>-s<seed>``.
    seed : int
        Seed of the envs, the initialisation and the noise.
    preset : str, optional
        A preset (``dpfrl presets``) to start from; None uses the env's own preset, else ``generic``.
    overwrite : bool
        Replace an existing run in ``run_dir`` (a directory that holds no dpfrl run is never replaced).
    progress : bool
        Show a progress bar.
    **overrides
        Config fields, as ``algo__lr=3e-4`` or ``**{"algo.lr": 3e-4}`` (``dpfrl train --print-config`` lists
        them), applied after the preset, ``model`` and ``algo``.

    Returns
    -------
    Run
        The run with its config, summary (including the final evaluation) and trained :class:`Policy`.

    Raises
    ------
    ValueError
        Bad input, with one line: :class:`~dpfrl.errors.ConfigError` (config), :class:`~dpfrl.errors.EnvError`
        (env) or :class:`~dpfrl.errors.RunDirError` (``run_dir`` exists and ``overwrite`` is False).
    NonFiniteError
        Training stopped on a non-finite value; the message names the checkpoint that was kept.
    """
    env_name, env_flags = _env_name(env)
    spec = RunSpec(preset, model, algo, seed, total_steps, env=env_name,
                   overrides=tuple(merge_overrides(env_flags, _typed_overrides(overrides)).items()))
    config, preset = resolve_config(spec), spec_preset(spec)
    path = Path(run_dir) if run_dir is not None else default_run_dir(env_label(env_name), model, config)
    code = run_training(config, path, None, progress, preset, overwrite=overwrite)
    summary = read_summary(path)
    if code == EXIT_NON_FINITE:
        raise NonFiniteError(f"{summary.get('error', 'non-finite value')} (run directory {path}; see summary.json)")
    model_, _, _ = load_policy(path, device=config.device)
    policy = Policy(model_, seed=config.seed)
    return Run(config, path, summary, policy, preset)


def _env_name(env: Any) -> tuple[str, dict[str, Any]]:
    """``(env.name, extra overrides)`` for the ``env`` argument; checks it now (one-line EnvError)."""
    if isinstance(env, str):
        name = canonical_env_name(env)
        if name.startswith("gym:"):
            check_gym_id(name[4:])
        else:
            env_class(name)
        return name, {}
    if isinstance(env, gym.vector.VectorEnv):
        family = _family_of(env)
        if family is not None:
            return family, {"algo.num_envs": env.num_envs}
        fns = getattr(env, "env_fns", None)
        if not fns:
            raise EnvError(f"env: a {type(env).__name__} cannot be rebuilt; pass a callable that returns one "
                           "gymnasium.Env, or a SyncVectorEnv/AsyncVectorEnv")
        return f"gym:{register_callable(fns[0])}", {"algo.num_envs": env.num_envs}
    if isinstance(env, gym.Env):
        raise EnvError(f"env: got a {type(env).__name__} instance; pass a callable that returns one "
                       "(e.g. lambda: MyEnv()), since training builds num_envs copies")
    if callable(env):
        return f"gym:{register_callable(env)}", {}
    raise EnvError(f"env: expected an env id, an env family ({', '.join(ENV_FAMILIES)}), a callable returning a "
                   f"gymnasium.Env or a gymnasium vector env, got {type(env).__name__}")


def _family_of(env: gym.vector.VectorEnv) -> str | None:
    target = f"{type(env.unwrapped).__module__}:{type(env.unwrapped).__qualname__}"
    return next((name for name, family in ENV_FAMILIES.items() if family.target == target), None)


def register_callable(fn: Callable[..., gym.Env], env_id: str | None = None) -> str:
    """Register ``fn`` (a callable returning a gymnasium.Env) with Gymnasium in this process; return its id.

    Without ``env_id`` the id is ``dpfrl-user/<fn's name>-v0`` (a suffix keeps different callables apart)."""
    if env_id is None:
        stem = re.sub(r"[^A-Za-z0-9_]+", "_", getattr(fn, "__qualname__", None) or type(fn).__name__).strip("_") or "env"
        env_id, n = f"{CALLABLE_NAMESPACE}/{stem}-v0", 1
        while env_id in gym.registry and gym.registry[env_id].entry_point is not fn:
            n += 1
            env_id = f"{CALLABLE_NAMESPACE}/{stem}_{n}-v0"
    if env_id in gym.registry and gym.registry[env_id].entry_point is fn:
        return env_id
    if env_id in gym.registry:
        del gym.registry[env_id]
    gym.register(id=env_id, entry_point=fn)
    return env_id


def _typed_overrides(overrides: dict[str, Any]) -> dict[str, Any]:
    """``train``'s ``**overrides`` with dotted keys (``algo__lr`` is ``algo.lr``); a value must be JSON data."""
    out = {}
    for key, value in overrides.items():
        path = key.replace("__", ".")
        try:
            json.dumps(value)
        except (TypeError, ValueError):
            raise ConfigError(f"override {path}: expected a number, string, bool, list or dict, got "
                              f"{type(value).__name__}") from None
        out[path] = value
    return out


# ----------------------------------------------------------------------------- load
def load(run_dir: str | Path, env: Any = None, device: str = "cpu", seed: int = 0) -> Run:
    """The run in ``run_dir`` (or a checkpoint file) with its trained policy.

    Parameters
    ----------
    run_dir : str or Path
        A run directory written by ``dpfrl train``, ``dpfrl demo``, ``dpfrl sweep`` or :func:`train`, or one of
        its checkpoint files (``checkpoints/last.pt``).
    env : callable or gymnasium vector env, optional
        Needed only for a run trained from a callable or vector env: pass the same one again (it is registered
        under the run's saved id).
    device : str
        Where to load the model (``"cpu"``, ``"cuda"``).
    seed : int
        Seeds the :class:`Policy`'s generator of belief noise and sampled actions.

    Returns
    -------
    Run
        The run's config, summary and trained :class:`Policy`.

    Raises
    ------
    CheckpointError
        The checkpoint is missing or does not match (one line naming the file).
    EnvError
        ``env`` is missing for a run trained on a callable, or given for one that was not.
    """
    path = Path(run_dir)
    if not isinstance(device, str):
        raise ConfigError(f"device: expected cpu, cuda or cuda:N, got {device!r}")
    resolve_device(device)  # an unknown or missing device is one ConfigError line
    saved = stored_config(checkpoint_config(load_checkpoint(find_checkpoint(path))))
    env_id = saved.env.name.removeprefix("gym:")
    if env is not None:
        fn = env
        if isinstance(env, gym.vector.VectorEnv) and getattr(env, "env_fns", None):
            fn = env.env_fns[0]  # type: ignore[attr-defined]  # a SyncVectorEnv
        if not callable(fn) or isinstance(fn, (gym.Env, gym.vector.VectorEnv)):
            raise EnvError("load: env: expected the callable (or Sync/AsyncVectorEnv) the run was trained with")
        if not saved.env.name.startswith(f"gym:{CALLABLE_NAMESPACE}/"):
            raise EnvError(f"load: the run was trained on {saved.env.name!r}, not on a callable; drop env=")
        register_callable(fn, env_id)
    elif saved.env.name.startswith(f"gym:{CALLABLE_NAMESPACE}/") and env_id not in gym.registry:
        raise EnvError(f"load: the run in {path} was trained on a callable env ({env_id}); pass the same callable: "
                       "dpfrl.load(run_dir, env=make_env)")
    model, config, _ = load_policy(path, device=device)
    run_root = path if path.is_dir() else path.parent.parent
    summary = read_json(run_root / "summary.json") or {}
    return Run(config, run_root, summary, Policy(model, seed=seed), saved_preset(run_root))


# ----------------------------------------------------------------------------- POPGym
