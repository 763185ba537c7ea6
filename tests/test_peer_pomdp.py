"""benchmarks/peer_pomdp.py: RecurrentPPO with the zoo's ppo_lstm settings on the NoVel ids (needs the `peers` extra; slow)."""

from __future__ import annotations

import json

import pytest

from tests.helpers import load_benchmark

pytestmark = pytest.mark.slow


def _load():
    return load_benchmark("peer_pomdp")


def test_schedules_follow_the_zoo():
    peer = _load()
    kwargs = peer.algorithm_kwargs("CartPoleNoVel-v1")
    assert kwargs["learning_rate"](1.0) == pytest.approx(1e-3) and kwargs["learning_rate"](0.0) == 0.0
    assert kwargs["clip_range"](0.5) == pytest.approx(0.1)
    assert peer.algorithm_kwargs("PendulumNoVel-v1")["learning_rate"] == 1e-3


def test_a_tiny_run_is_repeatable_and_never_overwrites(tmp_path):
    pytest.importorskip("sb3_contrib")
    peer = _load()
    first = peer.run_recurrent_ppo("CartPoleNoVel-v1", seed=3, total_steps=256, eval_episodes=2)
    second = peer.run_recurrent_ppo("CartPoleNoVel-v1", seed=3, total_steps=256, eval_episodes=2)
    assert first["steps"] == 256 and len(first["eval_returns"]) == 2
    assert first["eval_returns"] == second["eval_returns"]
    out = tmp_path / "peer.json"
    assert peer.main(["--steps", "256", "--eval-episodes", "1", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["runs"][0]["env"] == "CartPoleNoVel-v1"
    assert peer.main(["--steps", "256", "--json", str(out)]) == 2
    assert peer.main(["--seeds", "a,b"]) == 2


def test_overrides_are_parsed_checked_and_refused_with_one_line(capsys):
    peer = _load()
    assert peer.parse_overrides(["algo.gamma=0.98", "algo.gae_lambda=0.9"], ["recurrent-ppo", "gru"]) == {
        "algo.gamma": 0.98, "algo.gae_lambda": 0.9}
    for flag in ("algo.gamma", "algo.gamma=x", "algo.nope=1", 'algo.gamma="a"'):
        with pytest.raises(ValueError, match="--set"):
            peer.parse_overrides([flag], ["gru"])
    assert peer.main(["--set", "algo.nope=1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "algo.nope" in err[0]
