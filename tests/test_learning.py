"""Short learning tests on a task a memoryless policy cannot solve."""

import pytest

from dpfrl.experiments.presets import resolve
from dpfrl.training.config import apply_overrides
from dpfrl.training.trainer import Trainer


def train_cue(kind, tmp_path):
    config = apply_overrides(resolve("cue-memory", kind), {"torch_threads": 1})
    return Trainer(config, tmp_path / kind, progress=False).train()


def test_dpfrl_remembers_the_cue_and_a_memoryless_policy_cannot(tmp_path):
    """Cue shown at step 0, answer asked 3 steps later: +1 right, -1 wrong (memoryless optimum: 0)."""
    dpfrl = train_cue("dpfrl", tmp_path)["episode_return"]
    ff = train_cue("ff", tmp_path)["episode_return"]
    assert dpfrl > 0.8, dpfrl
    assert ff < 0.4, ff
    assert dpfrl - ff > 0.5


@pytest.mark.slow
def test_gru_remembers_the_cue(tmp_path):
    assert train_cue("gru", tmp_path)["episode_return"] > 0.8
