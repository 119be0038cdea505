"""`vlnav bench pipeline` drives real services (sim -> encoder -> student) and reports consistent figures."""

from __future__ import annotations

import json

import pytest
from vlnav_testing import vlnav


@pytest.mark.slow
def test_bench_pipeline_smoke(tmp_path) -> None:
    out = tmp_path / "pipeline.json"
    vlnav(
        "bench",
        "pipeline",
        "--workers",
        "1",
        "--envs",
        "4",
        "--seconds",
        "3",
        "--warmup-s",
        "2",
        "--log-dir",
        str(tmp_path / "logs"),
        "--json",
        str(out),
        timeout=600,
    )
    result = json.loads(out.read_text())
    parts = result["parts_alone"]
    assert parts["sim env steps/s"] > 0 and parts["encoder images/s"] > 0
    # Each part measured before and after the sweep; the limit uses their means.
    assert abs(parts["sim env steps/s"] - sum(parts["sim before/after"]) / 2) < 1e-6 * parts["sim env steps/s"]
    assert abs(parts["encoder images/s"] - sum(parts["encoder before/after"]) / 2) < 1e-6 * parts["encoder images/s"]
    sim, enc, cores = parts["sim env steps/s"], parts["encoder images/s"], parts["cores"]
    limit = min(cores / (cores / sim + min(1, cores) / enc), sim, enc)  # one encoder thread by default
    assert abs(parts["shared-core limit steps/s"] - limit) < 1e-6 * limit
    rows = {r["splits"]: r for r in result["rows"]}
    best = max(rows.values(), key=lambda r: r["pipeline env steps/s"])
    assert set(rows) == {1, 2}  # double buffering measured before and after, same run
    for row in rows.values():
        assert row["pipeline env steps/s"] > 0 and row["encoder mean batch"] >= 1
    assert abs(result["ratio"]["value"] - best["pipeline env steps/s"] / limit) < 1e-9
    assert result["headline_splits"] == best["splits"]
    stages = {s["stage"] for s in result["stages"]}
    assert {"encoder (obs published -> emb published)", "student (emb -> act)", "sim (act -> next obs)"} <= stages
