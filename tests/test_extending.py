"""Extending dpfrl: a new memory core, a new belief component and a new env family are one class and one registry
entry each.

These are the examples of docs/extending.md, run for real: an LSTM core (a copy of the built-in one, as a user
would write it) registered under its own name with ``register_core``, a transition cell registered with
``register_cell`` and a toy env family registered with ``register_env``, each trained for a few updates by the
ordinary trainer.
"""

from __future__ import annotations

from typing import NamedTuple

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from torch import nn

from dpfrl.belief.transition import CELLS, PFGRUCell, TransitionCell, register_cell
from dpfrl.envs.factory import ENV_FAMILIES, make_vec_env, register_env
from dpfrl.errors import ConfigError
from dpfrl.experiments.models import check_options
from dpfrl.models.cores import CORES, Core, CoreOutput, register_core
from dpfrl.training.config import apply_overrides
from dpfrl.training.trainer import Trainer
from tests.helpers import tiny_config


class LSTMState(NamedTuple):
    h: torch.Tensor
    c: torch.Tensor


class LSTMCore(Core):
    """An LSTM policy core: ``(h, c) = LSTMCell([enc(o_t), enc(a_{t-1})], (h, c))``."""

    def __init__(self, hidden_size: int, obs_size: int, action_size: int):
        super().__init__()
        self.cell = nn.LSTMCell(obs_size + action_size, hidden_size)
        self.feature_size = hidden_size

    @classmethod
    def from_config(cls, config, inputs):
        return cls(config.hidden_size, inputs.obs_size, inputs.action_size)

    def initial_state(self, num_envs: int) -> LSTMState:
        zeros = torch.zeros(num_envs, self.feature_size, dtype=self.cell.weight_ih.dtype)
        return LSTMState(zeros, zeros.clone())

    def reset(self, state: LSTMState, mask: torch.Tensor) -> LSTMState:
        keep = (~mask.to(torch.bool)).to(state.h.dtype)[:, None]
        return LSTMState(state.h * keep, state.c * keep)

    def step(self, state, obs_code, action_code, noise, obs=None) -> CoreOutput:
        h, c = self.cell(torch.cat([obs_code, action_code], dim=-1), tuple(state))
        return CoreOutput(LSTMState(h, c), h, torch.ones(h.shape[0], dtype=h.dtype))


class ReLUPFGRUCell(PFGRUCell):
    """PF-GRU with a ReLU candidate always: it reads no ``activation`` option."""

    options = {}  # not PFGRUCell's: this cell does not read activation
    reasons = {"activation": "activation applies to cell 'pfgru' only (pfgru-relu always uses ReLU)"}

    @classmethod
    def from_options(cls, input_size: int, hidden_size: int, min_std: float, activation: str = "tanh",
                     num_particles: int | None = None) -> TransitionCell:
        return cls(input_size, hidden_size, min_std=min_std, activation="relu")


class ParityVecEnv(VectorEnv):
    """Two-step episodes: a random bit is shown, then a blank; the action must repeat the bit (+1, else -1)."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int, seed: int, length: int = 2):
        self.num_envs, self.length = num_envs, length
        self.single_observation_space = gym.spaces.Box(0.0, 1.0, (2,), np.float32)
        self.single_action_space = gym.spaces.Discrete(2)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.rng = np.random.default_rng(seed)
        self.t = np.zeros(num_envs, np.int64)
        self.bit = np.zeros(num_envs, np.int64)
        self.ret = np.zeros(num_envs)
        self.autoreset = np.zeros(num_envs, bool)

    def _obs(self) -> np.ndarray:
        obs = np.zeros((self.num_envs, 2), np.float32)
        first = self.t == 0
        obs[first, 0] = self.bit[first]
        obs[first, 1] = 1.0
        return obs

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.t[:], self.ret[:], self.autoreset[:] = 0, 0.0, False
        self.bit = self.rng.integers(0, 2, self.num_envs)
        return self._obs(), {}

    def step(self, actions):
        actions = np.asarray(actions)
        last = self.t == self.length - 1
        reward = np.where(last & ~self.autoreset, np.where(actions == self.bit, 1.0, -1.0), 0.0)
        self.ret += reward
        terminated = last & ~self.autoreset
        info = {"episode_done": terminated.copy(), "episode_return": np.where(terminated, self.ret, 0.0),
                "episode_length": np.where(terminated, self.length, 0)}
        restart = self.autoreset
        self.t = np.where(restart, 0, self.t + 1)
        self.ret[restart] = 0.0
        self.bit[restart] = self.rng.integers(0, 2, int(restart.sum()))
        self.autoreset = terminated
        return self._obs(), reward, terminated, np.zeros(self.num_envs, bool), info


@pytest.fixture
def lstm_core():
    register_core("my-lstm")(LSTMCore)
    yield
    CORES.pop("my-lstm")


@pytest.fixture
def relu_cell():
    register_cell("pfgru-relu")(ReLUPFGRUCell)
    yield
    CELLS.pop("pfgru-relu")


@pytest.fixture
def parity_env():
    register_env("parity", f"{__name__}:ParityVecEnv")
    yield
    ENV_FAMILIES.pop("parity")


def test_a_registered_core_builds_resumes_and_trains(lstm_core, tmp_path) -> None:
    config = apply_overrides(tiny_config("gru", total_steps=200), {"model.kind": "my-lstm"})
    trainer = Trainer(config, tmp_path / "run", progress=False)
    assert isinstance(trainer.model.core, LSTMCore)
    before = [p.detach().clone() for p in trainer.model.core.parameters()]
    summary = trainer.train()
    assert summary["status"] == "finished" and summary["step"] == 200
    assert all(not torch.equal(a, b) for a, b in zip(before, trainer.model.core.parameters(), strict=True))
    resumed = Trainer(config, tmp_path / "run", resume=torch.load(tmp_path / "run/checkpoints/last.pt", weights_only=True))
    assert torch.equal(resumed.collector.state.policy.core.c, trainer.collector.state.policy.core.c)


def test_an_unregistered_kind_is_refused() -> None:
    with pytest.raises(ConfigError, match="model.kind: expected one of"):
        apply_overrides(tiny_config("gru"), {"model.kind": "my-lstm"})


def test_a_registered_cell_trains_and_its_options_are_checked(relu_cell, tmp_path) -> None:
    config = apply_overrides(tiny_config(total_steps=200), {"model.belief.cell": "pfgru-relu"})
    trainer = Trainer(config, tmp_path / "run", progress=False)
    assert type(trainer.model.core.filter.transition) is ReLUPFGRUCell
    assert trainer.train()["status"] == "finished"
    changed = apply_overrides(config, {"model.belief.activation": "relu"})
    with pytest.raises(ConfigError, match=r"\(activation applies to cell 'pfgru' only \(pfgru-relu always uses ReLU\)\)"):
        check_options(config.model, changed.model)


def test_a_registered_env_family_trains_with_its_options(parity_env, tmp_path) -> None:
    env = make_vec_env("parity", {"length": 3}, 4, 0)
    assert isinstance(env, ParityVecEnv) and env.length == 3
    config = apply_overrides(tiny_config("gru", total_steps=200), {"env.name": "parity", "env.options": {"length": 2}})
    summary = Trainer(config, tmp_path / "run", progress=False).train()
    assert summary["status"] == "finished" and summary["episodes"] > 0


def test_an_unknown_env_option_names_the_known_ones(parity_env) -> None:
    from dpfrl.errors import EnvError

    with pytest.raises(EnvError, match="known options: length"):
        make_vec_env("parity", {"lenght": 2}, 2, 0)
