"""`vlnav bench dagger` alternates expert-driven collection with DAgger collection (student driving, expert
labelling and mixed in) on the pipeline's own stages, and compares each DAgger phase with its neighbours."""

from __future__ import annotations

import json

import pytest
from vlnav_testing import vlnav


@pytest.mark.slow
def test_bench_dagger_compares_each_dagger_phase_with_the_expert_phases_around_it(tmp_path) -> None:
    out = tmp_path / "dagger.json"
    vlnav(
        "bench", "dagger", "--episodes", "2", "--workers", "1", "--rounds", "1", "--beta", "0.5",
        "--log-dir", str(tmp_path / "run"), "--json", str(out), timeout=900,
    )  # fmt: skip
    result = json.loads(out.read_text())
    phases = result["rows"]
    assert [p["collection"].split()[0] for p in phases] == ["expert", "DAgger", "expert"]
    assert all(p["episodes"] == 2 and p["env steps"] > 0 and p["env steps/s"] > 0 for p in phases)
    rates = [p["env steps/s"] for p in phases]
    assert result["ratio"]["value"] == pytest.approx(rates[1] / ((rates[0] + rates[2]) / 2))
    # Each phase was recorded like a pipeline stage, the DAgger one with the student driving.
    logs = tmp_path / "run" / "logs"
    dagger_sim = [p for p in logs.glob("*bench1*.log") if "sim" in p.name]
    assert dagger_sim and "driver student" in dagger_sim[0].read_text()
    assert all(list((tmp_path / "run" / "recordings" / f"phase{i}").glob("*.mcap")) for i in range(3))


def test_bench_dagger_refuses_a_beta_outside_0_1_before_running() -> None:
    result = vlnav("bench", "dagger", "--beta", "1.5", check=False, timeout=60)
    assert result.returncode == 2 and "beta must be in [0, 1], got 1.5" in result.stderr


@pytest.mark.slow
def test_bench_dagger_online_runs_the_learner_in_its_dagger_phases(tmp_path) -> None:
    out = tmp_path / "dagger.json"
    vlnav(
        "bench", "dagger", "--online", "--episodes", "2", "--workers", "1", "--rounds", "1",
        "--log-dir", str(tmp_path / "run"), "--json", str(out), timeout=900,
    )  # fmt: skip
    result = json.loads(out.read_text())
    assert [p["collection"].split()[0] for p in result["rows"]] == ["expert", "online", "expert"]
    assert "online DAgger" in result["ratio"]["of"] and result["ratio"]["value"] > 0
    # The DAgger phase's learner joined the phase's labelled steps, published, and saved its final policy.
    learner_logs = [p for p in (tmp_path / "run" / "logs").glob("*bench1*.log") if "learner" in p.name]
    assert learner_logs and "published policy v" in learner_logs[0].read_text()
    assert (tmp_path / "run" / "learner" / "phase1" / "model.safetensors").is_file()
