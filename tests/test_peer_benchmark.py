"""benchmarks/peer_recurrent_ppo.py: both sides measured in turns (needs the `peers` extra; slow)."""

import json

import pytest

from tests.helpers import load_benchmark

pytestmark = pytest.mark.slow


def _load():
    return load_benchmark("peer_recurrent_ppo")


def test_peer_benchmark_takes_turns_and_writes_both_figures(tmp_path):
    pytest.importorskip("sb3_contrib")
    pytest.importorskip("ale_py")
    out = tmp_path / "peer.json"
    assert _load().main(["--seconds", "2", "--rounds", "2", "--threads", "1", "--model", "gru",
                         "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["rounds"] == 2
    for side in ("ours", "peer"):
        assert len(result[side]["per_round_sps"]) == 2 and result[side]["sps"] > 0
    assert result["ours_over_peer"] == pytest.approx(result["ours_sps"] / result["peer_sps"])
    assert _load().main(["--seconds", "1", "--json", str(out)]) == 2  # an existing result is never overwritten
    assert _load().main(["--rounds", "0"]) == 2
