"""Tests for the cue memory task (dpfrl.envs.cue_memory)."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import dpfrl.envs  # noqa: F401  (registers the envs)
from dpfrl.envs.cue_memory import CueMemoryEnv, CueMemoryVecEnv, observe, respond


def _run_episode(env: CueMemoryEnv, answer):
    """Play one single-env episode answering ``answer(cue)`` at the query; returns obs, rewards, infos."""
    obs, _ = env.reset()
    observations, rewards, infos = [obs], [], []
    terminated = False
    while not terminated:
        action = answer(env.cue) if obs[-1] == 1.0 else 0
        obs, reward, terminated, truncated, info = env.step(action)
        assert not truncated
        observations.append(obs)
        rewards.append(reward)
        infos.append(info)
    return observations, rewards, infos


def test_env_checker():
    env = CueMemoryEnv(delay=3, num_cues=3)
    check_env(env, skip_render_check=True)
    check_env(CueMemoryEnv(delay=2, obs_noise=0.1), skip_render_check=True)


def test_registered_ids():
    env = gymnasium.make("dpfrl/CueMemory-v0", delay=2)
    assert env.unwrapped.delay == 2
    env.close()
    venv = gymnasium.make_vec("dpfrl/CueMemory-v0", num_envs=3, delay=2)
    assert isinstance(venv.unwrapped, CueMemoryVecEnv) and venv.num_envs == 3


@pytest.mark.parametrize("delay", [0, 1, 4])
def test_observation_sequence_and_length(delay):
    env = CueMemoryEnv(delay=delay, num_cues=3)
    env.reset(seed=0)
    observations, rewards, infos = _run_episode(env, answer=lambda cue: cue)
    assert len(rewards) == delay + 2
    cue = env.cue
    cue_obs = np.zeros(5, np.float32)
    cue_obs[cue] = 1.0
    np.testing.assert_array_equal(observations[0], cue_obs)
    for obs in observations[1 : delay + 1]:
        np.testing.assert_array_equal(obs, [0, 0, 0, 1, 0])  # wait: no cue information
    np.testing.assert_array_equal(observations[delay + 1], [0, 0, 0, 0, 1])  # query
    assert rewards == [0.0] * (delay + 1) + [1.0]
    assert infos[-1] == {"episode_return": 1.0, "episode_done": True, "episode_length": delay + 2}
    assert all(not info["episode_done"] for info in infos[:-1])
    with pytest.raises(RuntimeError):
        env.step(0)


def test_cue_only_at_step_zero_for_every_cue():
    obs = observe(np.array([0, 0, 1, 2, 3, 4]), np.array([0, 1, 0, 1, 0, 1]), num_cues=2, delay=2)
    np.testing.assert_array_equal(
        obs, [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0]]
    )


def test_reward_correct_and_wrong():
    reward, terminated = respond(np.array([3, 3, 0, 2]), np.array([1, 1, 1, 1]), np.array([1, 0, 1, 1]), delay=2)
    np.testing.assert_array_equal(reward, [1.0, -1.0, 0.0, 0.0])
    np.testing.assert_array_equal(terminated, [True, True, False, False])
    env = CueMemoryEnv(delay=1)
    env.reset(seed=3)
    _, rewards, infos = _run_episode(env, answer=lambda cue: 1 - cue)
    assert rewards == [0.0, 0.0, -1.0] and infos[-1]["episode_return"] == -1.0


def test_vec_spaces_and_metadata():
    venv = CueMemoryVecEnv(num_envs=5, delay=2, num_cues=3, seed=0)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert venv.single_observation_space == gymnasium.spaces.Box(0, 1, (5,), np.float32)
    assert venv.single_action_space == gymnasium.spaces.Discrete(3)
    assert venv.observation_space.shape == (5, 5)
    assert venv.action_space == gymnasium.spaces.MultiDiscrete([3] * 5)
    obs, info = venv.reset()
    assert obs.dtype == np.float32 and obs in venv.observation_space and info == {}
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros(4, np.int64))
    with pytest.raises(ValueError, match="lie in"):
        venv.step(np.full(5, 3))


def test_vec_next_step_autoreset():
    delay, n = 2, 4
    venv = CueMemoryVecEnv(num_envs=n, delay=delay, seed=1)
    obs, _ = venv.reset()
    cues = venv.cue
    actions = np.array([cues[0], 1 - cues[1], cues[2], 1 - cues[3]])
    for t in range(delay + 2):
        obs, reward, term, trunc, info = venv.step(actions)
        last = t == delay + 1
        assert term.tolist() == [last] * n and not trunc.any()
        assert info["episode_done"].tolist() == [last] * n
    np.testing.assert_array_equal(reward, [1, -1, 1, -1])
    np.testing.assert_array_equal(info["episode_return"], [1, -1, 1, -1])
    np.testing.assert_array_equal(info["episode_length"], [delay + 2] * n)
    assert info["episode_return"].dtype == np.float64 and info["episode_done"].dtype == bool
    np.testing.assert_array_equal(obs, 0.0)  # final observation
    # autoreset step: action ignored, reset (cue) observation, reward 0, no done
    obs, reward, term, trunc, info = venv.step(1 - actions)
    np.testing.assert_array_equal(obs[:, :2], np.eye(2)[venv.cue])
    np.testing.assert_array_equal(obs[:, 2:], 0.0)
    assert not reward.any() and not term.any() and not trunc.any() and not info["episode_done"].any()
    np.testing.assert_array_equal(info["episode_length"], 0)
    # the new episode then runs its full length again
    for _ in range(delay + 1):
        assert not venv.step(actions)[2].any()
    assert venv.step(actions)[2].all()


def _rollout(venv: CueMemoryVecEnv, steps: int, rng: np.random.Generator) -> list[np.ndarray]:
    obs, _ = venv.reset()
    out = [obs]
    for _ in range(steps):
        out.append(venv.step(rng.integers(0, venv.num_cues, venv.num_envs))[0])
    return out


@pytest.mark.parametrize("obs_noise", [0.0, 0.2])
def test_seeding_determinism(obs_noise):
    def run(seed):
        return np.stack(_rollout(CueMemoryVecEnv(8, delay=1, obs_noise=obs_noise, seed=seed), 300,
                                 np.random.default_rng(0)))

    np.testing.assert_array_equal(run(7), run(7))
    assert not np.array_equal(run(7), run(8))
    venv = CueMemoryVecEnv(8, delay=1, obs_noise=obs_noise, seed=123)
    first = np.stack(_rollout(venv, 20, np.random.default_rng(0)))
    assert all(obs in venv.observation_space for obs in first)
    again = [venv.reset(seed=123)[0]]  # reseeding reproduces the episode stream
    again += [venv.step(a)[0] for a in np.random.default_rng(0).integers(0, 2, (20, 8))]
    np.testing.assert_array_equal(first, np.stack(again))
    single = CueMemoryEnv(delay=1, obs_noise=obs_noise)
    assert np.array_equal(single.reset(seed=5)[0], single.reset(seed=5)[0])


def test_envs_are_independent():
    """Per-env generators: env i's stream does not depend on how many envs run beside it."""
    small = np.stack(_rollout(CueMemoryVecEnv(2, delay=0, obs_noise=0.3, seed=[11, 12]), 50,
                              np.random.default_rng(0)))
    large = np.stack(_rollout(CueMemoryVecEnv(3, delay=0, obs_noise=0.3, seed=[11, 12, 13]), 50,
                              np.random.default_rng(0)))
    np.testing.assert_array_equal(small[:, :2], large[:, :2])  # actions don't affect observations


def _mean_query_reward(policy, steps: int = 1200, delay: int = 3, num_envs: int = 64) -> tuple[float, int]:
    """Mean return and count of the episodes finished by ``policy(obs, memory) -> (actions, memory)``."""
    venv = CueMemoryVecEnv(num_envs=num_envs, delay=delay, seed=0)
    obs, _ = venv.reset()
    memory = np.zeros(num_envs, np.int64)
    returns = []
    for _ in range(steps):
        actions, memory = policy(obs, memory)
        obs, _, _, _, info = venv.step(actions)
        returns.append(info["episode_return"][info["episode_done"]])
    return float(np.concatenate(returns).mean()), int(sum(len(r) for r in returns))


def test_memoryless_vs_memory_oracle():
    def memoryless(obs, memory):
        # best a reactive policy can do: the query observation is the same for every cue
        return np.zeros(len(obs), np.int64), memory

    def remembering(obs, memory):
        shows_cue = obs[:, :2].any(axis=1)
        memory = np.where(shows_cue, obs[:, :2].argmax(axis=1), memory)
        return memory, memory

    mean_memoryless, episodes = _mean_query_reward(memoryless)
    assert episodes > 10_000
    assert abs(mean_memoryless) < 0.05  # ~0 expected reward, 50 % success
    assert _mean_query_reward(remembering)[0] == 1.0
