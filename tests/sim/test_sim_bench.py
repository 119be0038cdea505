"""`vlnav bench sim` end to end with tiny settings: every row present, ratios computed from measurements."""

import math

import pytest

from vlnav.services.bench import sim as bench
from vlnav.services.bench.config import SimBench


@pytest.mark.slow
def test_bench_sim_measures_every_row():
    result = bench.run(SimBench(num_envs=2, seconds=0.3, image_px=32, rounds=1, latency_ms=20.0, state_envs=4))
    rows = result["rows"]
    assert [r["what"] for r in rows].count("worker over zenoh") == 7
    assert any(r["envs"] == 4 and r["what"] == "worker over zenoh" for r in rows)
    for row in rows:
        assert row["env_steps_per_s"] > 0 and row["steps"] > 0, row
    zenoh = [r for r in rows if r["what"] == "worker over zenoh" and r["actor_latency_ms"] == 0.0 and r["envs"] == 2]
    assert all(math.isfinite(r["vs_in_process"]) and r["cpu_vs_in_process"] > 0 for r in zenoh)
    pixels = next(r for r in zenoh if r["obs_mode"] == "pixels" and r["splits"] == 1)
    assert result["ratio"]["value"] == pixels["cpu_vs_in_process"]
    assert result["wall_ratio_pixels"] == pixels["vs_in_process"]
    assert result["double_buffering_gain"] > 0
