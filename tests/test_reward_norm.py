"""Reward normalisation (``algo.normalize_reward``): golden values against a direct computation, resets at
episode ends, the rollout's rewards in training, and bit-for-bit resume of its statistics."""

import dataclasses

import numpy as np
import pytest
import torch

from dpfrl.training.checkpoint import load_checkpoint
from dpfrl.training.config import AlgoConfig, ConfigError
from dpfrl.training.reward_norm import RewardNormalizer
from dpfrl.training.trainer import Trainer
from tests.helpers import tiny_config, train_stopped_after


def direct(rewards: np.ndarray, dones: np.ndarray, gamma: float) -> np.ndarray:
    """VecNormalize's reward rule written out: the variance of every discounted return seen so far, with the
    running statistics' prior of count 1e-4 at mean 0 and variance 1."""
    seen, out = [], []
    ret = np.zeros(rewards.shape[1])
    for r, d in zip(rewards, dones, strict=True):
        ret = ret * gamma + r
        seen.extend(ret)
        data = np.asarray(seen)
        count = 1e-4 + data.size
        m2 = 1e-4 * 1.0 + ((data - data.mean()) ** 2).sum() + (data.mean() ** 2) * 1e-4 * data.size / count
        out.append(np.clip(r / np.sqrt(m2 / count + 1e-8), -10, 10))
        ret[d] = 0.0
    return np.asarray(out)


def test_matches_a_direct_computation_and_restarts_returns_at_episode_ends():
    rng = np.random.default_rng(0)
    rewards = rng.normal(-3.0, 2.0, size=(40, 3))
    dones = rng.random((40, 3)) < 0.1
    norm = RewardNormalizer(3, gamma=0.9)
    got = np.asarray([norm(r, d) for r, d in zip(rewards, dones, strict=True)])
    np.testing.assert_allclose(got, direct(rewards, dones, 0.9), rtol=1e-9, atol=1e-12)
    assert np.all(norm.returns[dones[-1]] == 0.0)


def test_first_step_golden_value():
    norm = RewardNormalizer(2, gamma=0.99)
    out = norm(np.array([1.0, 3.0]), np.array([False, False]))
    # returns [1, 3]: with the prior (count 1e-4, mean 0, var 1) the variance is about 1 (mean 2, n 2)
    count = 2 + 1e-4
    mean = 4.0 / count
    var = (1e-4 + 2.0 + 4.0 * 1e-4 * 2 / count) / count
    assert mean == pytest.approx(2.0, abs=1e-3)
    np.testing.assert_allclose(out, np.array([1.0, 3.0]) / np.sqrt(var + 1e-8), rtol=1e-12)


def test_clip_and_scale_order():
    norm = RewardNormalizer(1, gamma=0.0)
    for _ in range(50):  # returns all equal: variance tends to 0, the ratio is clipped at 10
        out = norm(np.array([0.5]), np.array([False]))
    assert out[0] == 10.0


def test_training_rewards_are_normalised_and_scores_are_not(tmp_path):
    config = tiny_config("gru", "ppo", total_steps=64, log_interval=32, checkpoint_interval=64)
    plain = Trainer(config, tmp_path / "plain", progress=False)
    normed_config = dataclasses.replace(config, algo=dataclasses.replace(config.algo, normalize_reward=True))
    normed = Trainer(normed_config, tmp_path / "normed", progress=False)
    raw, scaled = plain.collect(), normed.collect()
    assert torch.equal(raw.obs, scaled.obs)  # same seed, same actions on the first rollout
    expected = RewardNormalizer(config.algo.num_envs, config.algo.gamma)
    done = (raw.terminated | raw.truncated).numpy()
    want = np.stack([expected(r, d) for r, d in zip(raw.rewards.double().numpy(), done, strict=True)])
    np.testing.assert_allclose(scaled.rewards.double().numpy(), want, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(raw.rewards, scaled.rewards)


def test_statistics_resume_bit_for_bit(tmp_path):
    base = tiny_config("gru", "ppo", total_steps=128, log_interval=32, checkpoint_interval=64)
    config = dataclasses.replace(base, algo=dataclasses.replace(base.algo, normalize_reward=True))
    full = Trainer(config, tmp_path / "full", progress=False)
    full.train()
    assert train_stopped_after(config, tmp_path / "split")["step"] == 64
    split = Trainer(config, tmp_path / "split", resume=load_checkpoint(tmp_path / "split"), progress=False)
    split.train()
    a, b = load_checkpoint(tmp_path / "full"), load_checkpoint(tmp_path / "split")
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert torch.equal(a["reward_norm"]["returns"], b["reward_norm"]["returns"])
    assert float(a["reward_norm"]["stats"]["count"]) > 100
    assert torch.equal(a["reward_norm"]["stats"]["var"], b["reward_norm"]["stats"]["var"])


def test_bad_value_is_refused():
    with pytest.raises(ConfigError, match="normalize_reward"):
        from dpfrl.training.config import TrainConfig, config_from_dict

        config_from_dict(TrainConfig, {"algo": {"normalize_reward": "yes"}})
    assert AlgoConfig(normalize_reward=True).normalize_reward
