"""`vlnav bench transport` runs two real processes and writes both transports' figures and their ratio."""

from __future__ import annotations

import json

from vlnav_testing import vlnav


def test_bench_transport_writes_json(tmp_path) -> None:
    out = tmp_path / "transport.json"
    proc = vlnav("bench", "transport", "--n", "30", "--json", str(out), timeout=120)
    assert "ratio" in proc.stdout
    result = json.loads(out.read_text())
    rows = {r["payload"]: r for r in result["rows"]}
    assert set(rows) == {"64 B", "obs batch 8x256x256x3"}
    for row in rows.values():
        assert 0 < row["zenoh_p50_us"] <= row["zenoh_p99_us"] and 0 < row["pipe_p50_us"] <= row["pipe_p99_us"]
        assert abs(row["ratio_p50"] - row["zenoh_p50_us"] / row["pipe_p50_us"]) < 1e-9
    assert rows["obs batch 8x256x256x3"]["bytes"] > 8 * 256 * 256 * 3
    assert result["machine"]["cpus"] >= 1
