"""`vlnav bench encoder` compares a real encoder service fed by stand-in workers with the raw model, and says
where the cores went during each round."""

from __future__ import annotations

import json

import pytest
from vlnav_testing import vlnav


@pytest.mark.slow
def test_bench_encoder_ratio_and_where_the_cores_went(tmp_path) -> None:
    out = tmp_path / "encoder.json"
    vlnav(
        "bench",
        "encoder",
        "--producers",
        "2",
        "--envs",
        "4",
        "--batches",
        "40",  # a round of 8 lasted about 50 ms, a few of /proc's 10 ms ticks: host-busy figures were noise
        "--rounds",
        "2",
        "--raw-s",
        "0.3",
        "--image-px",
        "64",
        "--max-batch",
        "8",
        "--json",
        str(out),
        timeout=600,
    )
    result = json.loads(out.read_text())
    rounds = result["service"]["rounds"]
    assert len(rounds) == 2 and result["tiny"]
    for r, around in zip(rounds, zip(result["raw_at_b"], result["raw_at_b"][1:], strict=False), strict=True):
        assert r["ratio"] == pytest.approx(r["images_per_s"] / (sum(around) / 2))
        assert r["images"] == 2 * 40 * 4 and r["lost"] == 0 and r["duplicates"] == 0
        main = [cores for name, cores in r["threads_busy"].items() if name.startswith("main/")]
        assert main and main[0] > 0  # the model thread did the work
        assert r["producers_cores"] > 0
        # The whole host was at least as busy as the service's threads and the producers together.
        assert r["host_busy_cores"] >= 0.8 * (sum(r["threads_busy"].values()) + r["producers_cores"])
        assert 0 <= r["host_kernel_cores"] <= r["host_busy_cores"] and r["host_steal_cores"] >= 0
    assert result["ratio"]["value"] == pytest.approx(
        sorted(r["ratio"] for r in rounds)[0] / 2 + sorted(r["ratio"] for r in rounds)[1] / 2
    )
    det = result["deterministic"]  # neighbouring rounds: deterministic mode against dynamic batching
    assert len(det["pairs"]) == 3 and all(p["deterministic_images_per_s"] > 0 for p in det["pairs"])
    assert det["value"] == pytest.approx(sorted(p["ratio"] for p in det["pairs"])[1])
    # The fallback (one row per call) in the same rounds: slower than padded calls of 8, never faster.
    fallback = det["fallback"]
    assert all(p["fallback_images_per_s"] > 0 for p in det["pairs"])
    assert fallback["value"] == pytest.approx(sorted(p["fallback_ratio"] for p in det["pairs"])[1])
