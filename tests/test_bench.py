"""`dpfrl bench` reports the three throughput figures and their ratios."""

from dpfrl.bench import run_bench


def test_bench_reports_all_figures():
    result = run_bench("cue-memory", ["dpfrl", "gru"], 0.2, ["torch_threads=1"])
    for kind in ("dpfrl", "gru"):
        r = result["results"][kind]
        for key in ("env_only_sps", "policy_only_sps", "end_to_end_sps"):
            assert r[key] > 0
        assert abs(r["end_to_end_over_env_only"] - r["end_to_end_sps"] / r["env_only_sps"]) < 1e-9
