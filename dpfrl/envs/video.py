"""Videos of a vector env: env 0's frames over its first episode, written as a .gif or an .mp4.

Where env 0's frames come from (:func:`frame_source`), first match:

* ``"own"``: the env draws them itself, ``env.video_frame(i)`` an RGB uint8 ``[H, W, 3]`` image of env ``i`` now
  (navigation: the view and depth beside a top-down map; Mountain Hike: the true path so far and the observations
  over the reward map; two-doors: the corridor and the exact belief);
* ``"image"``: envs observing images show the policy's observation, upscaled (:func:`image_frame`), with the clean
  frame to its left where the step's ``info["raw_frame"]`` holds it (Atari's ``return_clean_frame``);
* ``"render"``: ``env.render()`` (env 0's image where the env returns one per sub-env).

An env with none of these has no frames (``None``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["VIDEO_FPS", "VIDEO_SUFFIXES", "FrameRecorder", "check_video_path", "frame_source", "image_frame",
           "write_video"]

VIDEO_SUFFIXES = (".gif", ".mp4")
VIDEO_FPS = 10


def check_video_path(video_path: str | Path | None) -> Path | None:
    """``video_path`` as a Path (None stays None); ValueError for another suffix, FileExistsError for an existing
    file (videos never overwrite anything)."""
    if video_path is None:
        return None
    path = Path(video_path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"video: expected a .gif or .mp4 path, got {str(path)!r}")
    if path.exists():
        raise FileExistsError(f"video: {path} already exists; refusing to overwrite it (remove it or pick a new name)")
    return path


def frame_source(env: gym.vector.VectorEnv) -> str | None:
    """Where env 0's frames come from: ``"own"``, ``"image"`` or ``"render"`` (see the module docstring), or None."""
    if callable(getattr(env, "video_frame", None)):
        return "own"
    if len(env.single_observation_space.shape or ()) == 3:
        return "image"
    return "render" if _render(env) is not None else None


class FrameRecorder:
    """The frames of env 0 of a vector env from a reset until its first scoring episode ends (frame 0: the reset)."""

    def __init__(self, env: gym.vector.VectorEnv, source: str, obs: np.ndarray, info: dict[str, Any]):
        self.env, self.source = env, source
        self.frames: list[np.ndarray] = []
        self.finished = False
        """Env 0's first scoring episode has ended: no more frames are recorded."""
        self.add(obs, info, False)

    @classmethod
    def start(cls, env: gym.vector.VectorEnv, obs: np.ndarray, info: dict[str, Any]) -> FrameRecorder | None:
        """A recorder of env 0 from the reset that returned ``(obs, info)``; None for an env without frames."""
        source = frame_source(env)
        return None if source is None else cls(env, source, obs, info)

    def add(self, obs: np.ndarray, info: dict[str, Any], done: bool) -> None:
        """The frame after a step that returned ``obs`` and ``info``; ``done``: env 0's scoring episode ended on it."""
        if self.finished:
            return
        if self.source == "own":
            frame = self.env.video_frame(0)  # type: ignore[attr-defined]  # the protocol frame_source checked
        elif self.source == "image":
            raw = info.get("raw_frame") if isinstance(info, dict) else None
            frame = image_frame(obs[0], None if raw is None else raw[0])
        else:
            frame = _render(self.env)
        self.frames.append(frame)
        self.finished = done


def _render(env: gym.vector.VectorEnv) -> np.ndarray | None:
    """``env.render()`` as one RGB uint8 image (env 0's of a tuple), or None where the env renders none."""
    try:
        frame: Any = env.render()
    except (NotImplementedError, AttributeError, TypeError):
        return None
    if isinstance(frame, (list, tuple)) and frame:
        frame = frame[0]
    return np.asarray(frame, np.uint8) if isinstance(frame, np.ndarray) and frame.ndim == 3 else None


def _to_rgb(image: np.ndarray) -> np.ndarray:
    """``[C, H, W]`` (C = 1 or 3; otherwise the last channel) or ``[H, W]`` uint8 -> ``[H, W, 3]``."""
    image = np.asarray(image)
    if image.ndim == 3:
        image = np.transpose(image, (1, 2, 0)) if image.shape[0] == 3 else image[-1]
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    return np.clip(image, 0, 255).astype(np.uint8)


def image_frame(policy_view: np.ndarray, raw_frame: np.ndarray | None = None, scale: int = 3) -> np.ndarray:
    """The policy's observation upscaled ``scale`` times, with the clean frame (if any) to its left."""
    views = [_to_rgb(policy_view)] if raw_frame is None else [_to_rgb(raw_frame), _to_rgb(policy_view)]
    frame = np.concatenate(views, axis=1)
    return np.repeat(np.repeat(frame, scale, axis=0), scale, axis=1)


def write_video(path: Path, frames: list[np.ndarray]) -> None:
    """Write RGB uint8 frames at :data:`VIDEO_FPS` as a .gif (looping) or an .mp4 (odd sizes padded to even), creating
    the parent directories."""
    import imageio.v2 as iio2
    import imageio.v3 as iio3

    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        iio3.imwrite(path, np.stack(frames), duration=1000 // VIDEO_FPS, loop=0)
        return
    h, w = frames[0].shape[:2]  # yuv420p needs even sizes
    padded = [np.pad(f, ((0, h % 2), (0, w % 2), (0, 0))) for f in frames]
    iio2.mimwrite(path, padded, format="FFMPEG", fps=VIDEO_FPS, macro_block_size=1)  # type: ignore[arg-type]
