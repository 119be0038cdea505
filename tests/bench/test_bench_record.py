"""`vlnav bench record` alternates phases without and with a real recorder and compares neighbours in time."""

from __future__ import annotations

import json

import pytest
from vlnav_testing import vlnav


@pytest.mark.slow
def test_bench_record_pairs_each_recording_phase_with_its_neighbours(tmp_path) -> None:
    out = tmp_path / "record.json"
    vlnav("bench", "record", "--envs", "2", "--steps", "20", "--rounds", "2", "--json", str(out), timeout=600)
    result = json.loads(out.read_text())
    phases = [r for r in result["rows"] if r["phase"].startswith(("on", "off"))]
    assert [p["phase"].split()[0] for p in phases] == ["off", "on", "off", "on", "off"]
    assert result["priority"] == "idle"  # the recorder's default
    off = [p["steps_per_s"] for p in phases if p["phase"].startswith("off")]
    on = [p["steps_per_s"] for p in phases if p["phase"].startswith("on")]
    expected = [on[r] / ((off[r] + off[r + 1]) / 2) for r in range(2)]
    assert result["ratio"]["rounds"] == pytest.approx(expected)
    assert result["ratio"]["value"] == pytest.approx(sum(expected) / 2)  # median of two
    # Every published observation batch was recorded, in every recording phase.
    assert all(p["obs_recorded"] == 20 for p in phases if p["phase"].startswith("on"))


def test_bench_record_refuses_an_unknown_priority_before_running() -> None:
    result = vlnav("bench", "record", "--priority", "high", check=False, timeout=60)
    assert result.returncode == 2 and "'high'" in result.stderr
