"""Finished-episode statistics of a vector env, read from the info arrays every env of ours reports.

:func:`finished_episodes` is the one reader of those arrays (``info["episode_done"]``, ``["episode_return"]``
and any extra metric ``["episode_<name>"]``); training's :class:`EpisodeStats`, evaluation and the belief
pictures all read the episodes that ended on a step through it.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["EpisodeStats", "FinishedEpisodes", "finished_episodes"]

CORE_KEYS = ("episode_return", "episode_done", "episode_length")
"""The info arrays every env reports; any other ``episode_<name>`` array is an extra per-episode metric."""
METRIC_PREFIX = "episode_"


@dataclass(frozen=True)
class FinishedEpisodes:
    """The scoring episodes that ended on one step of a vector env, in env order."""

    envs: np.ndarray
    """int64 ``[k]``: the envs whose episode ended, ascending."""
    returns: np.ndarray
    """float64 ``[k]``: their returns."""
    metrics: dict[str, np.ndarray] = field(default_factory=dict)
    """Extra per-episode metrics by name (``success`` for ``info["episode_success"]``), float64 ``[k]`` each."""

    def __len__(self) -> int:
        return len(self.envs)

    def return_of(self, env: int) -> float | None:
        """The return of env ``env``'s episode if it ended on this step, else None."""
        hit = np.flatnonzero(self.envs == env)
        return float(self.returns[hit[0]]) if hit.size else None


def finished_episodes(info: dict[str, Any]) -> FinishedEpisodes:
    """The episodes that ended on the step that returned ``info`` (none where it has no ``episode_done``)."""
    done = np.asarray(info.get("episode_done", ()), dtype=bool)
    envs = np.flatnonzero(done)
    if not envs.size:
        return FinishedEpisodes(envs, np.zeros(0))
    returns = np.asarray(info["episode_return"], dtype=np.float64)[done]
    metrics = {key[len(METRIC_PREFIX):]: np.asarray(value, dtype=np.float64)[done] for key, value in info.items()
               if key.startswith(METRIC_PREFIX) and key not in CORE_KEYS}
    return FinishedEpisodes(envs, returns, metrics)


class EpisodeStats:
    """Finished scoring episodes: a window of recent returns and the last return of every env, plus a window
    of any extra per-episode metric the env reports as ``info["episode_<name>"]`` (navigation: success, SPL)."""

    def __init__(self, num_envs: int, window: int = 100):
        self.window = window
        self.recent: deque[float] = deque(maxlen=window)
        self.extras: dict[str, deque[float]] = {}
        """Windows of the extra metrics, keyed ``episode_<name>`` as the env reports them."""
        self.last = np.full(num_envs, np.nan)
        self.episodes = 0

    def add(self, info: dict[str, Any]) -> None:
        """Count the episodes that ended on the step that returned ``info``."""
        ended = finished_episodes(info)
        if not len(ended):
            return
        self.recent.extend(ended.returns.tolist())
        self.last[ended.envs] = ended.returns
        self.episodes += len(ended)
        for name, values in ended.metrics.items():
            self.extras.setdefault(METRIC_PREFIX + name, deque(maxlen=self.window)).extend(values.tolist())

    def mean_recent(self) -> float | None:
        return float(np.mean(self.recent)) if self.recent else None

    def mean_extras(self, prefix: str = "") -> dict[str, float]:
        """Window means of the extra metrics, keyed ``<prefix>episode_<name>``."""
        return {prefix + key: float(np.mean(values)) for key, values in sorted(self.extras.items()) if values}

    def score(self) -> float | None:
        """The paper's score: mean over envs of each env's last completed episode."""
        seen = ~np.isnan(self.last)
        return float(self.last[seen].mean()) if seen.any() else None

    def state_dict(self) -> dict[str, Any]:
        return {"recent": list(self.recent), "last": self.last.tolist(), "episodes": self.episodes,
                "extras": {key: list(values) for key, values in self.extras.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.recent.clear()
        self.recent.extend(state["recent"])
        self.last = np.asarray(state["last"], dtype=np.float64)
        self.episodes = int(state["episodes"])
        self.extras = {key: deque(values, maxlen=self.window) for key, values in state.get("extras", {}).items()}
