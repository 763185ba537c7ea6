"""Mountain Hike (DPFRL, ICLR 2020): a noisy 2-D navigation POMDP with optional noise observations.

The agent walks on a map with three Gaussian "ridges"; reward is highest on the top-right ridge.
All dynamics work in a box ``[-1, 1]^2`` ("box units"); observations are multiplied by 10, giving
the paper's 20x20 map. Outside the box the reward is a flat -6 (the position is never clipped).

Randomness: env ``i`` draws *all* of its randomness (start, transition noise, observation noise,
noise vector) from its own ``np.random.Generator``. To keep stepping vectorised, each generator
pre-draws a block of up to 256 rows at a time (a Python loop over generators once per block, never
per step); every env consumes exactly one row per ``reset``/``step`` call, so one shared cursor
serves all envs and env ``i``'s trajectory depends only on its own generator and its own actions
(for a given block size, which is fixed by ``num_envs`` and ``noise_length``).

``noise_vector`` (vector env option): ``"independent"`` (default) gives every env its own noise vector;
``"shared"`` gives all envs of the vector env the same vector at each step, env 0's draw (as the authors'
forked workers do, whose noise comes from numpy's global RNG copied into every worker). Every env still
draws its own values, so start, transition and observation noise are the same in both modes.
"""

from __future__ import annotations

from functools import lru_cache

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from dpfrl.checks import check_choice, check_int, check_number, is_int
from dpfrl.envs.seeding import env_generators
from dpfrl.envs.state import Unsaved

START_POSITIONS = np.array([[-0.85, -0.85], [0.85, -0.85], [0.85, 0.85]])
START_STD = 0.1
MAX_SPEED = 0.05
ACTION_COST = 0.1
OBS_SCALE = 10.0
OUTSIDE_REWARD = -6.0
PEAK_MEANS = np.array([[0.5, 0.5], [0.0, 0.2], [-0.375, -0.5]])
PEAK_STDS = np.array([[0.75, 0.1], [0.1, 0.75], [0.75, 0.1]])
PEAK_WEIGHTS = np.array([1.0, 0.8, 0.55])
REWARD_PEAK = (0.81, 0.51)  # approximate argmax of reward_map, used by the oracle policy
RENDER_EXTENT = 1.2
RENDER_SIZE = 256

_INV_STDS = 1.0 / PEAK_STDS
_LOG_NORMS = np.log(PEAK_WEIGHTS / (2.0 * np.pi * PEAK_STDS[:, 0] * PEAK_STDS[:, 1]))
_BUFFER_VALUES = 1 << 20  # cap on pre-drawn values held per env batch
_MAX_BLOCK = 256
NOISE_VECTORS = ("independent", "shared")
NOISE_LENGTH_MAX = 1 << 20
"""The largest ``noise_length`` (the paper's is at most 100)."""


def check_options(noise_length, obs_noise_std=0.1, transition_noise_std=0.025, max_steps=75) -> None:
    """ValueError (one line naming the option) for options out of their range."""
    integral = is_int(noise_length, (int, np.integer)) or (isinstance(noise_length, float) and noise_length.is_integer())
    if not integral or not 0 <= noise_length <= NOISE_LENGTH_MAX:
        raise ValueError(f"noise_length: expected an integer in [0, {NOISE_LENGTH_MAX}], got {noise_length!r}")
    for name, value in (("obs_noise_std", obs_noise_std), ("transition_noise_std", transition_noise_std)):
        check_number(name, value, lambda v: v >= 0, expected="a finite number >= 0", kinds=(int, float, np.number),
                     error=ValueError)
    check_int("max_steps", max_steps, 1, kinds=(int, np.integer), error=ValueError)


def position_reward(pos: np.ndarray) -> np.ndarray:
    """Position reward for box positions ``pos`` ``[..., 2]`` (the fast path of :func:`reward_map`)."""
    x, y = pos[..., 0], pos[..., 1]
    dx = (x[..., None] - PEAK_MEANS[:, 0]) * _INV_STDS[:, 0]
    dy = (y[..., None] - PEAK_MEANS[:, 1]) * _INV_STDS[:, 1]
    z = np.exp((_LOG_NORMS - 0.5 * (dx * dx + dy * dy)).max(axis=-1)) * (1.0 / 3.0)
    w = 1.0 - z
    w *= w
    r = 0.25 * (x + y) - 0.5 - 4.0 * w * w  # = 4 (1 - (1 - z)^4) - 4.5 + (x + y) / 4
    return np.where((np.abs(x) <= 1.0) & (np.abs(y) <= 1.0), r, OUTSIDE_REWARD)


def reward_map(x, y) -> np.ndarray:
    """Position reward at box coordinates ``(x, y)`` (broadcastable arrays), before action cost.

    ``Z = max_k c_k N2(x, y; mu_k, diag(s_k^2)) / 3`` and ``r = 4 (1 - (1 - Z)^4) - 4.5 + (x + y) / 4``
    inside ``|x|, |y| <= 1``; ``-6`` outside.
    """
    x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
    return position_reward(np.stack([x, y], axis=-1))


def clip_action(actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(moves, costs)``: actions rescaled to L2 norm <= 0.05, and 0.1 * |raw action|."""
    norm = np.hypot(actions[..., 0], actions[..., 1])
    scale = MAX_SPEED / np.maximum(norm, MAX_SPEED)
    return actions * scale[..., None], ACTION_COST * norm


class _HikeCore:
    """Batched Mountain Hike dynamics shared by the single and the vector env.

    Every call of :meth:`advance` consumes one pre-drawn row per env (whether it steps or resets), so
    the rows of all envs stay aligned under one cursor. Row ``t`` of env ``i`` holds: uniform start
    choice + 2 start normals (used only on reset), 2 transition normals (used only on a step),
    2 observation normals and ``noise_length`` U(-1, 1) values, all from generator ``i``.
    """

    def __init__(self, num_envs, noise_length, obs_noise_std, transition_noise_std, noise_vector="independent"):
        check_choice("noise_vector", noise_vector, NOISE_VECTORS, error=ValueError)
        self.shared_noise = noise_vector == "shared"
        self.num_envs = num_envs
        self.noise_length = int(noise_length)
        self.obs_noise_std = float(obs_noise_std)
        self.transition_noise_std = float(transition_noise_std)
        values = num_envs * (7 + self.noise_length)
        self.block = int(np.clip(_BUFFER_VALUES // values, 1, _MAX_BLOCK))
        self.pos = np.zeros((num_envs, 2))
        self.generators: list[np.random.Generator] | None = None

    def set_generators(self, generators: list[np.random.Generator]) -> None:
        """Use these generators (one per env) from now on, discarding pre-drawn values."""
        self.generators = generators
        self._cursor = self.block

    def _refill(self) -> None:
        """Draw the next ``block`` rows (two calls per generator) and pre-process them, ``[N, B, ...]``."""
        n, b, length = self.num_envs, self.block, self.noise_length
        normal, uniform = np.empty((n, b, 6)), np.empty((n, b, 1 + length), np.float32)
        assert self.generators is not None, "set_generators() comes first"
        for i, g in enumerate(self.generators):
            g.standard_normal(out=normal[i])
            g.random(out=uniform[i], dtype=np.float32)
        idx = np.minimum((uniform[..., 0] * len(START_POSITIONS)).astype(np.int64), len(START_POSITIONS) - 1)
        self._start = START_POSITIONS[idx] + START_STD * normal[..., 0:2]
        self._trans = self.transition_noise_std * normal[..., 2:4]
        self._obs = np.empty((n, b, 2 + length), np.float32)
        self._obs[..., :2] = (OBS_SCALE * self.obs_noise_std) * normal[..., 4:6]
        np.multiply(uniform[..., 1:], 2.0 * OBS_SCALE, out=self._obs[..., 2:])
        self._obs[..., 2:] -= OBS_SCALE  # U(-1, 1) * 10
        if self.shared_noise:  # every env gets env 0's noise vector at each step
            self._obs[1:, :, 2:] = self._obs[0, :, 2:]
        self._cursor = 0

    def advance(self, actions, reset_mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Reset envs in ``reset_mask`` (reward 0), step the others; return ``(obs, reward)``.

        ``reset_mask=None`` means that no env resets (the common case, skipping the masking work).
        """
        if self._cursor >= self.block:
            self._refill()
        t = self._cursor
        self._cursor += 1
        if reset_mask is not None and reset_mask.all():
            self.pos, reward = self._start[:, t].copy(), np.zeros(self.num_envs)
        else:
            moves, costs = clip_action(np.asarray(actions, np.float64).reshape(self.num_envs, 2))
            new_pos = self.pos + moves + self._trans[:, t]
            reward = position_reward(new_pos) - costs
            if reset_mask is not None and reset_mask.any():
                new_pos = np.where(reset_mask[:, None], self._start[:, t], new_pos)
                reward = np.where(reset_mask, 0.0, reward)
            self.pos = new_pos
        obs = self._obs[:, t].copy()
        obs[:, :2] += OBS_SCALE * self.pos
        return obs, reward


def _spaces(noise_length: int) -> tuple[spaces.Box, spaces.Box]:
    obs_space = spaces.Box(-np.inf, np.inf, (2 + int(noise_length),), np.float32)
    return obs_space, spaces.Box(-MAX_SPEED, MAX_SPEED, (2,), np.float32)


# ----------------------------------------------------------------------------- rendering (numpy only)
_CMAP = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], np.float64)


def _to_pixels(xy: np.ndarray, size: int) -> np.ndarray:
    """Box coordinates ``[..., 2]`` -> integer ``(row, col)`` pixels (y axis up)."""
    xy = np.asarray(xy, np.float64)
    col = (xy[..., 0] + RENDER_EXTENT) / (2 * RENDER_EXTENT) * size
    row = (RENDER_EXTENT - xy[..., 1]) / (2 * RENDER_EXTENT) * size
    return np.floor(np.stack([row, col], axis=-1)).astype(np.int64)


@lru_cache(maxsize=4)
def _background(size: int = RENDER_SIZE) -> np.ndarray:
    """Reward map over ``[-1.2, 1.2]^2`` as RGB (viridis-like inside the box, grey outside)."""
    centres = (np.arange(size) + 0.5) / size * 2 * RENDER_EXTENT - RENDER_EXTENT
    x, y = np.meshgrid(centres, -centres)
    r = reward_map(x, y)
    inside = (np.abs(x) <= 1.0) & (np.abs(y) <= 1.0)
    t = (r - r[inside].min()) / (r[inside].max() - r[inside].min())
    knots = np.linspace(0.0, 1.0, len(_CMAP))
    rgb = np.stack([np.interp(t, knots, _CMAP[:, c]) for c in range(3)], axis=-1)
    rgb[~inside] = 60.0
    img = rgb.astype(np.uint8)
    img.flags.writeable = False
    return img


def _draw_points(img: np.ndarray, xy: np.ndarray, color, radius: int, square: bool = False) -> None:
    """Draw filled discs (or squares) at box positions ``xy`` ``[K, 2]``, in place.

    Centres outside the rendered region are clamped to the image border, so off-map agents stay visible.
    """
    size = img.shape[0]
    d = np.arange(-radius, radius + 1)
    dr, dc = (a.ravel() for a in np.meshgrid(d, d, indexing="ij"))
    if not square:
        keep = dr * dr + dc * dc <= radius * radius
        dr, dc = dr[keep], dc[keep]
    pix = np.clip(_to_pixels(np.reshape(xy, (-1, 2)), size), 0, size - 1)
    rows, cols = (pix[:, :1] + dr).ravel(), (pix[:, 1:] + dc).ravel()
    ok = (rows >= 0) & (rows < size) & (cols >= 0) & (cols < img.shape[1])
    img[rows[ok], cols[ok]] = color


def _densify(xy: np.ndarray, per_segment: int = 6) -> np.ndarray:
    """Points along the polyline ``xy`` ``[T, 2]``, ``per_segment`` samples per segment."""
    xy = np.reshape(np.asarray(xy, np.float64), (-1, 2))
    if len(xy) < 2:
        return xy
    t = np.linspace(0.0, 1.0, per_segment, endpoint=False)[None, :, None]
    pts = xy[:-1, None] + t * (xy[1:, None] - xy[:-1, None])
    return np.concatenate([pts.reshape(-1, 2), xy[-1:]])


def render_frame(true_position, observed_position=None, size: int = RENDER_SIZE) -> np.ndarray:
    """RGB uint8 ``[size, size, 3]``: reward map, true position (red disc), observation (white square)."""
    img = _background(size).copy()
    _draw_points(img, true_position, (230, 30, 30), 4)
    if observed_position is not None:  # drawn on top, black-rimmed, so it stays visible when overlapping
        _draw_points(img, observed_position, (0, 0, 0), 3, square=True)
        _draw_points(img, observed_position, (255, 255, 255), 2, square=True)
    return img


def render_trajectory(true_positions, observed_positions=None, size: int = RENDER_SIZE) -> np.ndarray:
    """RGB uint8 image of a trajectory (box units, ``[T, 2]`` each) over the reward map.

    True path: red line ending in a red disc; observations: white dots; start: black square.
    """
    img = _background(size).copy()
    true_positions = np.reshape(np.asarray(true_positions, np.float64), (-1, 2))
    if observed_positions is not None:
        _draw_points(img, observed_positions, (255, 255, 255), 1)
    _draw_points(img, _densify(true_positions), (230, 30, 30), 1)
    if len(true_positions):
        _draw_points(img, true_positions[0], (0, 0, 0), 3, square=True)
        _draw_points(img, true_positions[-1], (230, 30, 30), 4)
    return img


class _EpisodePaths(Unsaved):
    """Every env's true positions and observations since its episode began (what ``video_frame`` draws).

    One entry per step ``(true [N, 2], observed [N, 2])`` since the oldest running episode began; ``start[i]``
    is the entry of env ``i``'s first step. Entries no episode needs any more are dropped at episode starts.
    """

    def __init__(self, num_envs: int):
        self.steps: list[tuple[np.ndarray, np.ndarray]] = []
        self.start = np.zeros(num_envs, np.int64)

    def restart(self, true: np.ndarray, obs: np.ndarray) -> None:
        """Every env begins an episode at ``true`` (box units) with observations ``obs``."""
        self.steps = [(true, obs[:, :2].copy())]
        self.start[:] = 0

    def append(self, true: np.ndarray, obs: np.ndarray, begun: np.ndarray | None) -> None:
        """One step; ``begun`` (bool [N] or None for none) marks the envs whose episode begins with it."""
        if begun is not None:
            self.start[begun] = len(self.steps)
            unused = int(self.start.min())
            if unused:
                del self.steps[:unused]
                self.start -= unused
        self.steps.append((true, obs[:, :2].copy()))

    def of(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Env ``index``'s true and observed positions ``[T, 2]`` (box units, float64) over its episode so far."""
        steps = self.steps[self.start[index]:]
        true = np.stack([t[index] for t, _ in steps])
        observed = np.stack([np.asarray(o[index], np.float64) / OBS_SCALE for _, o in steps])
        return true, observed


# ----------------------------------------------------------------------------- environments
class MountainHikeVecEnv(VectorEnv):
    """Natively vectorised Mountain Hike with NEXT_STEP autoreset.

    ``step`` info: ``episode_return`` (float64 [N]), ``episode_done`` (bool [N]) and ``episode_length``
    (int64 [N]), non-zero only where an episode ended at this step. ``render()`` always returns an
    RGB image of env 0 (whatever ``render_mode``); ``video_frame(i)`` draws env ``i``'s episode so far.

    ``noise_vector``: ``"independent"`` (default, each env its own U(-10, 10) noise vector) or ``"shared"``
    (one vector per step for all envs, env 0's; the authors' code's workers in effect do this).
    """

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    @staticmethod
    def observation_size(options) -> tuple[int, str]:
        """``(2 + noise_length, "env.options.noise_length")`` for these options, checking ``noise_length``."""
        length = options.get("noise_length", 0)
        check_options(length)
        return 2 + int(length), "env.options.noise_length"

    def __init__(
        self,
        num_envs: int = 16,
        noise_length: int = 0,
        obs_noise_std: float = 0.1,
        max_steps: int = 75,
        seed=None,
        render_mode: str | None = None,
        transition_noise_std: float = 0.025,
        noise_vector: str = "independent",
    ):
        check_options(noise_length, obs_noise_std, transition_noise_std, max_steps)
        check_int("num_envs", num_envs, 1, kinds=(int, np.integer), error=ValueError)
        self.num_envs = int(num_envs)
        self.max_steps = int(max_steps)
        self.render_mode = render_mode
        self.single_observation_space, self.single_action_space = _spaces(noise_length)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._core = _HikeCore(self.num_envs, noise_length, obs_noise_std, transition_noise_std, noise_vector)
        self._core.set_generators(env_generators(seed, self.num_envs))
        self._needs_reset: np.ndarray | None = np.ones(self.num_envs, bool)
        self._length = np.zeros(self.num_envs, np.int64)
        self._return = np.zeros(self.num_envs)
        self._last_obs: np.ndarray | None = None
        self._paths = _EpisodePaths(self.num_envs)

    def reset(self, *, seed=None, options=None):
        """Reset all envs; an int ``seed`` (or one seed per env) reseeds the per-env generators."""
        if seed is not None:
            self._core.set_generators(env_generators(seed, self.num_envs))
        obs, _ = self._core.advance(None, np.ones(self.num_envs, bool))
        self._needs_reset = None
        self._length[:] = 0
        self._return[:] = 0.0
        self._last_obs = obs
        self._paths.restart(self._core.pos, obs)
        return obs, {}

    def step(self, actions):
        """Step all envs; envs that ended on the previous step reset instead (reward 0, action ignored)."""
        reset_mask = self._needs_reset  # None when no env ended on the previous step
        obs, reward = self._core.advance(actions, reset_mask)
        if reset_mask is None:
            self._length += 1
            self._return += reward
        else:
            self._length = np.where(reset_mask, 0, self._length + 1)
            self._return = np.where(reset_mask, 0.0, self._return + reward)
        truncated = self._length >= self.max_steps
        terminated = np.zeros(self.num_envs, bool)  # Mountain Hike never terminates
        self._needs_reset = truncated.copy() if truncated.any() else None
        self._last_obs = obs
        self._paths.append(self._core.pos, obs, reset_mask)
        return obs, reward, terminated, truncated, self._episode_info(truncated)

    def _episode_info(self, done: np.ndarray) -> dict[str, np.ndarray]:
        if self._needs_reset is None:
            zeros = np.zeros(self.num_envs)
            return {"episode_return": zeros, "episode_done": done.copy(), "episode_length": zeros.astype(np.int64)}
        return {
            "episode_return": np.where(done, self._return, 0.0),
            "episode_done": done.copy(),
            "episode_length": np.where(done, self._length, 0),
        }

    @property
    def true_position(self) -> np.ndarray:
        """True positions ``[N, 2]`` (float64, box units)."""
        return self._core.pos.copy()

    def video_frame(self, index: int = 0) -> np.ndarray:
        """Env ``index``'s episode so far as RGB uint8 ``[256, 256, 3]`` (:func:`render_trajectory`): its true path
        ending at the current position, and its observations, over the reward map. Saved env states
        (:mod:`dpfrl.envs.state`) leave the paths out: a restored env draws whole paths from each env's next episode."""
        return render_trajectory(*self._paths.of(index))

    def render(self) -> np.ndarray:  # type: ignore[override]  # one frame of env 0
        """RGB uint8 image of env 0: reward map, true position and latest observed position."""
        observed = None if self._last_obs is None else self._last_obs[0, :2] / OBS_SCALE
        return render_frame(self._core.pos[0], observed)


class MountainHikeEnv(gymnasium.Env):
    """Single Mountain Hike env (same dynamics as :class:`MountainHikeVecEnv`), seeded by ``reset``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        noise_length: int = 0,
        obs_noise_std: float = 0.1,
        max_steps: int = 75,
        render_mode: str | None = None,
        transition_noise_std: float = 0.025,
    ):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        check_options(noise_length, obs_noise_std, transition_noise_std, max_steps)
        self.render_mode = render_mode
        self.max_steps = int(max_steps)
        self.observation_space, self.action_space = _spaces(noise_length)
        self._core = _HikeCore(1, noise_length, obs_noise_std, transition_noise_std)
        self._length = 0
        self._last_obs: np.ndarray | None = None

    def reset(self, *, seed=None, options=None):
        """Start a new episode; all randomness comes from ``self.np_random`` (reseeded by ``seed``)."""
        super().reset(seed=seed)
        if self._core.generators is None or self._core.generators[0] is not self.np_random:
            self._core.set_generators([self.np_random])
        obs, _ = self._core.advance(None, np.ones(1, bool))
        self._length = 0
        self._last_obs = obs[0]
        return obs[0], {}

    def step(self, action):
        """Move by the norm-clipped action; truncates after ``max_steps`` steps (never terminates)."""
        obs, reward = self._core.advance(np.asarray(action).reshape(1, 2), None)
        self._length += 1
        self._last_obs = obs[0]
        return obs[0], float(reward[0]), False, self._length >= self.max_steps, {}

    @property
    def true_position(self) -> np.ndarray:
        """True position ``[2]`` (float64, box units)."""
        return self._core.pos[0].copy()

    def render(self):
        """RGB uint8 image (``render_mode="rgb_array"``), else ``None``."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with render_mode=None")
            return None
        observed = None if self._last_obs is None else self._last_obs[:2] / OBS_SCALE
        return render_frame(self._core.pos[0], observed)
