"""Tests for the Mountain Hike environment (dpfrl.envs.mountain_hike)."""

import math

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import dpfrl.envs  # noqa: F401  (registers dpfrl/MountainHike-v0)
from dpfrl.envs.mountain_hike import (
    REWARD_PEAK,
    START_POSITIONS,
    MountainHikeEnv,
    MountainHikeVecEnv,
    _HikeCore,
    render_trajectory,
    reward_map,
)

PEAK = np.array(REWARD_PEAK)


def hand_reward(x, y):
    """The specification's formula, written out term by term."""
    if abs(x) > 1 or abs(y) > 1:
        return -6.0
    peaks = [((0.5, 0.5), (0.75, 0.1), 1.0), ((0.0, 0.2), (0.1, 0.75), 0.8), ((-0.375, -0.5), (0.75, 0.1), 0.55)]
    dens = [
        c / (2 * math.pi * sx * sy) * math.exp(-0.5 * ((x - mx) ** 2 / sx**2 + (y - my) ** 2 / sy**2))
        for (mx, my), (sx, sy), c in peaks
    ]
    z = max(dens) / 3
    return 4 * (1 - (1 - z) ** 4) - 4.5 + (x + y) / 4


def run_policy(env, policy, steps):
    """Step ``env`` from reset; return (obs, rewards, terminated, truncated, infos) lists."""
    out = [env.reset()[0]], [], [], [], []
    for _ in range(steps):
        obs, rew, term, trunc, info = env.step(policy(env))
        for lst, v in zip(out, (obs, rew, term, trunc, info), strict=True):
            lst.append(v)
    return out


@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value")
@pytest.mark.parametrize("noise_length", [0, 50])
def test_check_env(noise_length):
    env = gymnasium.make("dpfrl/MountainHike-v0", noise_length=noise_length)
    check_env(env.unwrapped)
    assert env.observation_space.shape == (2 + noise_length,)


def test_make_vec_uses_native_vector_env():
    env = gymnasium.make_vec("dpfrl/MountainHike-v0", num_envs=3, noise_length=5)
    assert isinstance(env, MountainHikeVecEnv)
    assert env.observation_space.shape == (3, 7) and env.action_space.shape == (3, 2)
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP


def test_reward_map_hand_values():
    z = 1 / (2 * math.pi * 0.75 * 0.1) / 3
    assert reward_map(0.5, 0.5) == pytest.approx(4 * (1 - (1 - z) ** 4) - 4.5 + 0.25, abs=1e-12)
    for x, y in [(0.5, 0.5), (0.0, 0.2), (0.81, 0.51), (-0.375, -0.5), (1.0, -1.0), (-0.3, 0.9)]:
        assert reward_map(x, y) == pytest.approx(hand_reward(x, y), abs=1e-12), (x, y)
    assert reward_map(1.5, 0.0) == -6.0 and reward_map(0.0, -1.01) == -6.0
    xs, ys = np.meshgrid(np.linspace(-1.2, 1.2, 7), np.linspace(-1.2, 1.2, 5))
    expected = np.vectorize(hand_reward)(xs, ys)
    np.testing.assert_allclose(reward_map(xs, ys), expected, atol=1e-12)


def test_action_norm_clipping_and_cost():
    env = MountainHikeVecEnv(num_envs=3, obs_noise_std=0.0, transition_noise_std=0.0, seed=0)
    env.reset()
    before = env.true_position
    actions = np.array([[0.6, 0.8], [0.05, 0.05], [0.01, 0.0]])
    obs, rew, *_ = env.step(actions)
    moved = env.true_position - before
    np.testing.assert_allclose(moved[0], [0.03, 0.04], atol=1e-15)
    np.testing.assert_allclose(moved[1], [0.05 / math.sqrt(2)] * 2, atol=1e-15)  # norm, not per-axis
    np.testing.assert_allclose(moved[2], [0.01, 0.0], atol=1e-15)
    costs = 0.1 * np.array([1.0, math.hypot(0.05, 0.05), 0.01])
    pos = env.true_position
    np.testing.assert_allclose(rew, reward_map(pos[:, 0], pos[:, 1]) - costs, atol=1e-12)
    np.testing.assert_allclose(obs[:, :2], 10 * pos, rtol=1e-6)


def test_observation_scaling_and_noise_vector():
    env = MountainHikeVecEnv(num_envs=4, noise_length=100, obs_noise_std=0.0, seed=1)
    obs, _ = env.reset()
    assert obs.dtype == np.float32 and obs.shape == (4, 102)
    np.testing.assert_allclose(obs[:, :2], 10 * env.true_position, rtol=1e-6)
    noise = np.concatenate([env.step(np.zeros((4, 2)))[0][:, 2:] for _ in range(20)])
    assert noise.min() >= -10 and noise.max() <= 10
    assert noise.min() < -9.5 and noise.max() > 9.5 and abs(noise.mean()) < 0.3
    noisy = MountainHikeVecEnv(num_envs=2000, seed=2)
    err = noisy.reset()[0][:, :2] / 10 - noisy.true_position
    assert err.std() == pytest.approx(0.1, rel=0.05)


def test_start_distribution():
    env = MountainHikeVecEnv(num_envs=3000, seed=3)
    env.reset()
    dist = np.linalg.norm(env.true_position[:, None] - START_POSITIONS[None], axis=-1)
    nearest = dist.argmin(axis=1)
    assert np.bincount(nearest, minlength=3).min() > 850
    offsets = env.true_position - START_POSITIONS[nearest]
    assert offsets.std() == pytest.approx(0.1, rel=0.05)


def test_truncation_single_env():
    env = MountainHikeEnv(noise_length=3)
    env.reset(seed=0)
    for t in range(1, 76):
        obs, rew, term, trunc, _ = env.step(np.zeros(2, np.float32))
        assert term is False and trunc == (t == 75)
        assert obs.shape == (5,) and isinstance(rew, float)


def test_next_step_autoreset_and_episode_info():
    env = MountainHikeVecEnv(num_envs=4, max_steps=3, seed=4)
    _, rews, terms, truncs, infos = run_policy(env, lambda e: np.full((4, 2), 0.05), 7)
    truncs, terms, rews = np.array(truncs), np.array(terms), np.array(rews)
    assert not terms.any()
    assert truncs[:, 0].tolist() == [False, False, True, False, False, False, True]
    # step 4 (index 3) is the autoreset step: reward 0, flags False, fresh start position
    assert (rews[3] == 0).all() and not truncs[3].any()
    for t, info in enumerate(infos):
        assert info["episode_done"].tolist() == truncs[t].tolist()
        expected = rews[0:3].sum(0) if t == 2 else rews[4:7].sum(0) if t == 6 else np.zeros(4)
        np.testing.assert_allclose(info["episode_return"], expected, atol=1e-12)
        assert info["episode_length"].tolist() == [3 * truncs[t, 0]] * 4
    env.step(np.full((4, 2), 1e6))  # action ignored on the autoreset step
    assert np.linalg.norm(env.true_position[:, None] - START_POSITIONS, axis=-1).min(1).max() < 0.6


def test_partial_reset_in_core():
    core = _HikeCore(4, 0, 0.0, 0.0)
    core.set_generators([np.random.default_rng(i) for i in range(4)])
    core.advance(None, np.ones(4, bool))
    before = core.pos.copy()
    mask = np.array([True, False, True, False])
    _, rew = core.advance(np.full((4, 2), 0.01), mask)
    assert (rew[mask] == 0).all() and (rew[~mask] != 0).all()
    np.testing.assert_allclose(core.pos[~mask] - before[~mask], 0.01, atol=1e-15)
    assert not np.allclose(core.pos[mask], before[mask] + 0.01)


def test_episode_return_over_full_episode():
    env = MountainHikeVecEnv(num_envs=8, noise_length=10, seed=5)
    rng = np.random.default_rng(0)
    _, rews, _, truncs, infos = run_policy(env, lambda e: rng.uniform(-0.05, 0.05, (8, 2)), 75)
    assert truncs[-1].all() and not np.array(truncs[:-1]).any()
    np.testing.assert_allclose(infos[-1]["episode_return"], np.sum(rews, axis=0), atol=1e-10)
    assert (infos[-1]["episode_length"] == 75).all()


def test_per_env_seeding():
    def trajectory(env, actions):
        obs = [env.reset(seed=11)[0]] + [env.step(actions)[0] for _ in range(80)]
        return np.stack(obs)

    zeros, other = np.zeros((3, 2)), np.array([[0.0, 0.0], [0.05, 0.0], [-1.0, 1.0]])
    a = trajectory(MountainHikeVecEnv(num_envs=3, noise_length=4), zeros)
    b = trajectory(MountainHikeVecEnv(num_envs=3, noise_length=4, seed=99), zeros)
    np.testing.assert_array_equal(a, b)
    c = MountainHikeVecEnv(num_envs=3, noise_length=4, seed=11)
    np.testing.assert_array_equal(c.reset()[0], a[0])  # constructor seed == reset(seed=...)
    assert not np.allclose(a[:, 0], a[:, 1]) and not np.allclose(a[:, 1], a[:, 2])
    d = trajectory(MountainHikeVecEnv(num_envs=3, noise_length=4), other)
    np.testing.assert_array_equal(d[:, 0], a[:, 0])  # env 0 unaffected by the other envs' actions
    np.testing.assert_array_equal(d[:, 1:, 2:], a[:, 1:, 2:])  # noise vectors depend only on the seed
    other_seed = MountainHikeVecEnv(num_envs=3, noise_length=4, seed=12).reset()[0]
    assert not np.allclose(other_seed, a[0])


def _oracle(env):
    delta = PEAK - env.true_position
    return 0.05 * delta / np.linalg.norm(delta, axis=1, keepdims=True)


def _random_direction(env, rng=np.random.default_rng(0)):  # noqa: B008  (one stream for the test)
    theta = rng.uniform(0, 2 * np.pi, env.num_envs)
    return 0.05 * np.stack([np.cos(theta), np.sin(theta)], axis=1)


@pytest.mark.parametrize(
    ("name", "policy", "reference", "tol"),
    [
        ("oracle", _oracle, -87.5, 4.0),
        ("zero", lambda e: np.zeros((e.num_envs, 2)), -352.0, 8.0),
        ("random", _random_direction, -361.0, 8.0),
    ],
)
def test_reference_returns(name, policy, reference, tol):
    """Means over 2,000 episodes; the per-episode std is ~41 (oracle) and ~77 (zero action)."""
    env = MountainHikeVecEnv(num_envs=2000, seed=2020)
    *_, infos = run_policy(env, policy, 75)
    assert infos[-1]["episode_done"].all()
    assert infos[-1]["episode_return"].mean() == pytest.approx(reference, abs=tol), name


def test_rendering():
    env = MountainHikeVecEnv(num_envs=2, seed=6)
    env.reset()
    img = env.render()
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8

    def pixel(xy):
        return int((1.2 - xy[1]) / 2.4 * 256), int((xy[0] + 1.2) / 2.4 * 256)

    row, col = pixel(env.true_position[0])
    assert ((img[row - 4 : row + 5, col - 4 : col + 5] == [230, 30, 30]).all(-1)).any()
    row, col = pixel(env._last_obs[0, :2] / 10)
    assert img[row, col].tolist() == [255, 255, 255]
    single = MountainHikeEnv(render_mode="rgb_array")
    single.reset(seed=0)
    assert single.render().shape == (256, 256, 3)
    true = np.linspace([-0.85, -0.85], [0.8, 0.5], 40)
    traj = render_trajectory(true, true + 0.05)
    assert traj.shape == (256, 256, 3) and traj.dtype == np.uint8
    assert (traj != render_trajectory(true[:1], true[:1])).any(axis=-1).sum() > 100


def test_video_frame_draws_each_envs_episode_so_far():
    """video_frame(i): env i's true path and observations since its episode began (across autoresets), as
    render_trajectory draws them from positions and observations recorded outside the env."""
    env = MountainHikeVecEnv(num_envs=3, seed=4, max_steps=4)
    obs, _ = env.reset()
    rng = np.random.default_rng(0)
    true, observed = [env.true_position], [obs[:, :2] / 10.0]
    for step in range(11):  # two episodes of 4 steps, the reset steps after them, and 1 step into the third
        if step in (4, 9):  # NEXT_STEP autoreset: this step returns each env's reset observation
            true, observed = [], []
        obs, *_ = env.step(rng.uniform(-0.05, 0.05, (3, 2)))
        true.append(env.true_position)
        observed.append(np.asarray(obs[:, :2], np.float64) / 10.0)
        for i in range(3):
            frame = env.video_frame(i)
            assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8
            expected = render_trajectory(np.stack([t[i] for t in true]), np.stack([o[i] for o in observed]))
            np.testing.assert_array_equal(frame, expected)
    assert len(true) == 2 and not np.array_equal(env.video_frame(0), env.video_frame(1))


def test_saved_env_state_leaves_the_video_paths_out():
    from dpfrl.envs.state import env_state, load_env_state

    env = MountainHikeVecEnv(num_envs=2, seed=1)
    env.reset()
    for _ in range(5):
        env.step(np.zeros((2, 2)))
    state = env_state(env)
    assert state is not None and "_paths" not in state
    fresh = MountainHikeVecEnv(num_envs=2, seed=1)
    fresh.reset()
    load_env_state(fresh, state)
    np.testing.assert_array_equal(fresh.true_position, env.true_position)
    assert fresh.video_frame(0).shape == (256, 256, 3)


def test_episode_paths_of_envs_whose_episodes_begin_at_different_steps():
    from dpfrl.envs.mountain_hike import _EpisodePaths

    paths = _EpisodePaths(2)
    point = [np.full((2, 2), float(t)) for t in range(6)]
    paths.restart(point[0], 10 * point[0])
    paths.append(point[1], 10 * point[1], None)
    paths.append(point[2], 10 * point[2], np.array([True, False]))  # env 0 begins a new episode
    paths.append(point[3], 10 * point[3], np.array([False, True]))  # then env 1: the first two steps are dropped
    assert len(paths.steps) == 2
    paths.append(point[4], 10 * point[4], None)
    for env, first in ((0, 2), (1, 3)):
        true, observed = paths.of(env)
        np.testing.assert_array_equal(true[:, 0], np.arange(first, 5))
        np.testing.assert_array_equal(observed, true)  # observations are 10x positions
