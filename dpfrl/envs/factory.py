"""Build the training vector env named by an EnvConfig, with the info convention the trainer reads.

Every vector env the trainer uses follows gymnasium's NEXT_STEP autoreset and reports finished
*scoring* episodes in ``info["episode_return"]``, ``info["episode_done"]`` and ``info["episode_length"]``
(arrays over envs). Our own envs do so natively; ``gym:<id>`` envs get :class:`EpisodeStatistics`.
Every vector env observes one Box: an env with any other observation space (Dict, Tuple, Discrete, ...)
returns flat vectors (:func:`dpfrl.envs.spaces.flatten_observations`); an unsupported space raises EnvError.

Gymnasium ids: ``gym:<id>`` takes any registered id, and Gymnasium's ``module:EnvId`` convention
(``gym:my_pkg.envs:MyEnv-v0`` imports ``my_pkg.envs`` first, whose import registers ``MyEnv-v0``).
POPGym's ids (``popgym-<Name>-v0``) import ``popgym`` on first use; ``popgym:<Name>`` is short for
``gym:popgym-<Name>-v0`` (:func:`canonical_env_name`). ``wrappers`` (specs of
:data:`dpfrl.envs.wrappers.WRAPPERS`) wrap every sub-env of a ``gym:`` env; our own env families are
natively vectorised and take none (they are also registered as ``gym:dpfrl/...`` ids, which do).
"""

from __future__ import annotations

import functools
import importlib
import inspect
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from dpfrl.envs.spaces import flatten_observations
from dpfrl.errors import EnvError

__all__ = ["ENV_FAMILIES", "EnvFamily", "EpisodeStatistics", "accepts_option", "canonical_env_name", "check_gym_id", "env_class",
           "make_vec_env", "register_env"]

POPGYM_PREFIX = "popgym-"
POPGYM_HINT = "POPGym envs need the popgym extra: pip install 'dpfrl[popgym]'"

@dataclass(frozen=True)
class EnvFamily:
    """A registered env family: its vector env class as ``"module:Class"`` (imported when first used) and the
    pip extra that brings its dependencies, if any."""

    target: str
    extra: str | None = None


ENV_FAMILIES: dict[str, EnvFamily] = {
    "mountain-hike": EnvFamily("dpfrl.envs.mountain_hike:MountainHikeVecEnv"),
    "cue-memory": EnvFamily("dpfrl.envs.cue_memory:CueMemoryVecEnv"),
    "two-doors": EnvFamily("dpfrl.envs.two_doors:TwoDoorsVecEnv"),
    "flickering-atari": EnvFamily("dpfrl.envs.atari:FlickeringAtariVecEnv", extra="atari"),
    "navigation": EnvFamily("dpfrl.envs.navigation.env:NavigationVecEnv", extra="navigation"),
}
"""The env families ``env.name`` takes besides ``gym:<id>``; a new one is one entry (or :func:`register_env`)."""


def register_env(name: str, target: str, extra: str | None = None) -> None:
    """Register the vector env class ``target`` (``"module:Class"``) as env family ``name``.

    The class takes ``num_envs`` and ``seed`` keyword arguments plus its options, follows NEXT_STEP autoreset
    and reports finished episodes in ``info["episode_return"]``, ``["episode_done"]`` and ``["episode_length"]``.
    """
    if name.startswith("gym:") or not name:
        raise EnvError(f"env family name {name!r}: must be non-empty and not start with 'gym:'")
    ENV_FAMILIES[name] = EnvFamily(target, extra)


def env_class(name: str):
    """The vector env class of env family ``name`` (imports its module)."""
    if name not in ENV_FAMILIES:
        raise EnvError(f"unknown env {name!r}; known: {', '.join([*ENV_FAMILIES, 'gym:<id>'])}")
    family = ENV_FAMILIES[name]
    module, _, attr = family.target.partition(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except ImportError as exc:
        if family.extra is None:
            raise
        raise EnvError(f"{name} needs the {family.extra} extra: pip install 'dpfrl[{family.extra}]' ({exc})") from None


def check_options(cls, options: dict[str, Any], name: str) -> None:
    params = inspect.signature(cls.__init__).parameters
    known = [p for p in params if p not in ("self", "num_envs", "seed")]
    for key in options:
        if key not in known:
            raise EnvError(f"unknown option {key!r} for env {name!r}; known options: {', '.join(known)}")


def observation_size(name: str, options: dict[str, Any]) -> tuple[int, str] | None:
    """``(size, option)``: the flat observation size the options of env family ``name`` give, and the option
    that sets it, computed without building the env (checking that option's range); None where the family
    does not say (``observation_size`` of its class) or ``name`` is a ``gym:`` id."""
    if name.startswith("gym:"):
        return None
    size = getattr(env_class(name), "observation_size", None)
    if size is None:
        return None
    try:
        return size(options)
    except (TypeError, ValueError) as exc:
        raise EnvError(f"env.options.{exc} (env {name!r})") from None


def accepts_option(name: str, option: str) -> bool:
    """Whether env family ``name`` takes the keyword option ``option`` (False for ``gym:<id>`` and unknown names)."""
    if name.startswith("gym:"):
        return False
    try:
        cls = env_class(name)
    except EnvError:
        return False
    return option in inspect.signature(cls.__init__).parameters


def canonical_env_name(name: str) -> str:
    """The ``env.name`` for a user's env string: an env family as it is, ``gym:...`` as it is, ``popgym:<Name>`` as
    ``gym:popgym-<Name>-v0``, anything else (a Gymnasium id or ``module:EnvId``) as ``gym:<name>``."""
    if not isinstance(name, str) or not name.strip():
        raise EnvError(f"env: expected an env family ({', '.join(ENV_FAMILIES)}) or a Gymnasium id, got {name!r}")
    name = name.strip()
    if name in ENV_FAMILIES or name.startswith("gym:"):
        return name
    if name.startswith("popgym:"):
        return f"gym:{POPGYM_PREFIX}{name[len('popgym:'):]}-v0"
    return f"gym:{name}"


def check_gym_id(env_id: str) -> str:
    """Import the module of a ``module:EnvId`` id (and POPGym for ``popgym-`` ids); return the registered id.

    Raises a one-line :class:`EnvError` naming the module and its ImportError, or the unregistered id."""
    import dpfrl.envs  # noqa: F401  (registers dpfrl/* and the NoVel ids)

    module, sep, bare = env_id.partition(":")
    if not sep:
        module, bare = "", env_id
    if sep and (not module or not bare):
        raise EnvError(f"Gymnasium id {env_id!r}: expected <id> or <module>:<id>, e.g. my_pkg.envs:MyEnv-v0")
    if module:
        _import_env_module(module, env_id)
    if bare not in gym.registry and bare.startswith(POPGYM_PREFIX):
        try:
            importlib.import_module("popgym")
        except ImportError as exc:
            raise EnvError(f"Gymnasium id {bare!r}: {POPGYM_HINT} ({exc})") from None
    if bare not in gym.registry:
        where = f" after importing {module!r}" if module else ""
        raise EnvError(f"unknown Gymnasium id {bare!r}{where}; list the registered ids with "
                       "`python -c 'import gymnasium; gymnasium.pprint_registry()'`")
    return bare


@functools.lru_cache(maxsize=64)
def gym_action_space(env_id: str) -> gym.Space | None:
    """The action space of the Gymnasium env ``env_id`` (``<id>`` or ``module:<id>``), made once per process with
    its registered defaults and closed; None when it cannot be made so (the run's own env construction then
    reports why, in one line)."""
    bare = check_gym_id(env_id)
    try:
        env = gym.make(bare)
    except Exception:  # an env that needs options: the caller falls back, the real construction explains
        return None
    try:
        return env.action_space
    finally:
        env.close()


def _import_env_module(module: str, env_id: str) -> None:
    try:
        importlib.import_module(module)
    except ImportError as exc:
        raise EnvError(f"env gym:{env_id}: cannot import module {module!r}: {type(exc).__name__}: {exc}") from None
    except Exception as exc:  # a user module that fails while registering its envs
        message = str(exc).splitlines()[0] if str(exc) else ""
        raise EnvError(f"env gym:{env_id}: importing module {module!r} failed: {type(exc).__name__}: {message}") from None


def make_vec_env(name: str, options: dict[str, Any], num_envs: int, seed: int,
                 wrappers: Sequence[Mapping[str, Any]] = ()) -> gym.vector.VectorEnv:
    """The vector env for ``name`` with ``options``; ``seed`` seeds every env's own generator.

    ``wrappers`` (``[{"name": "flicker", "p": 0.5}, ...]``, first innermost) wrap every sub-env of a ``gym:`` env.
    """
    if name.startswith("gym:"):
        return _flat(_make_gym(name[4:], options, num_envs, wrappers))
    if wrappers:
        raise EnvError(f"env.wrappers: env family {name!r} is natively vectorised and takes no wrappers; "
                       "wrap a gym:<id> env instead (ours are registered as gym:dpfrl/MountainHike-v0, gym:dpfrl/CueMemory-v0)")
    cls = env_class(name)
    check_options(cls, options, name)
    try:
        env = cls(num_envs=num_envs, seed=seed, **options)
    except (TypeError, ValueError) as exc:
        raise EnvError(f"env {name!r}: {exc}") from None
    return _flat(env)


def _flat(env: gym.vector.VectorEnv) -> gym.vector.VectorEnv:
    """``env`` observing one Box (see the module docstring); closes it when its space is unsupported."""
    try:
        return flatten_observations(env)
    except EnvError:
        env.close()
        raise


def _make_gym(env_id: str, options: dict[str, Any], num_envs: int,
              wrappers: Sequence[Mapping[str, Any]] = ()) -> gym.vector.VectorEnv:
    from dpfrl.envs.wrappers import apply_wrappers

    bare = check_gym_id(env_id)
    specs = [dict(spec) for spec in wrappers]
    wrap = [lambda env: apply_wrappers(env, specs)] if specs else None
    try:
        env = gym.make_vec(bare, num_envs=num_envs, vectorization_mode="sync", wrappers=wrap,  # type: ignore[arg-type]
                           **options)
    except (TypeError, ValueError) as exc:
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise EnvError(f"env gym:{env_id}: {message}") from None
    return EpisodeStatistics(env)


class EpisodeStatistics(gym.vector.VectorWrapper):
    """Adds the episode_return / episode_done / episode_length info arrays (NEXT_STEP autoreset)."""

    def __init__(self, env: gym.vector.VectorEnv):
        super().__init__(env)
        self._returns = np.zeros(env.num_envs)
        self._lengths = np.zeros(env.num_envs, dtype=np.int64)
        self._autoreset = np.zeros(env.num_envs, dtype=bool)

    def reset(self, **kwargs):
        self._returns[:] = 0
        self._lengths[:] = 0
        self._autoreset[:] = False
        return self.env.reset(**kwargs)

    def step(self, actions):
        obs, rew, term, trunc, info = self.env.step(actions)
        live = ~self._autoreset
        self._returns = np.where(live, self._returns + rew, 0.0)
        self._lengths = np.where(live, self._lengths + 1, 0)
        done = (term | trunc) & live
        info = dict(info)
        info["episode_return"] = np.where(done, self._returns, 0.0)
        info["episode_done"] = done
        info["episode_length"] = np.where(done, self._lengths, 0)
        self._autoreset = term | trunc
        return obs, rew, term, trunc, info
