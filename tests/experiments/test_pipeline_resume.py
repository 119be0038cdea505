"""Experiments as files: a run directory is never written over unasked, --resume reuses the finished stages
whose inputs are unchanged and redoes the others, the resolved config is kept and --demos reuses a recording."""

from __future__ import annotations

import json

import pytest
from vlnav_testing import run_pipeline, small_pipeline


@pytest.mark.slow
@pytest.mark.timeout(2700)  # the shared run directory's steps, DAgger's included, when this test is the first to ask
def test_resume_skips_finished_stages_and_redoes_changed_ones(resumed_run, tmp_path):
    # The steps ran in the shared directory (vlnav_testing.resumed_run); each is read as it left it.
    first, saved = resumed_run.first, resumed_run.saved
    assert (saved.train_episodes, saved.bc_seeds, saved.controls, saved.resume) == (3, 1, False, False)

    refused = resumed_run.refused
    assert refused.returncode == 2 and "already holds a run" in refused.stderr and "--overwrite" in refused.stderr

    again = resumed_run.again
    assert sorted(again["stages_reused"]) == sorted(
        ["demos-spatial", "train-joint-spatial-seed0", "eval-expert", "eval-joint-spatial-seed0"]
    )
    assert resumed_run.again_report["fingerprints"] == first["fingerprints"]
    # Every stage reused: the first run's stage times, date and wall time stand (they were 0.0 s, the resume's
    # date and its 0.1 s), the resume's own beside them.
    times = first["extras"]["stage_times_s"]
    assert resumed_run.again_report["extras"]["stage_times_s"] == times and times["evaluate expert"] > 1
    assert resumed_run.again_report["meta"]["date"] == first["meta"]["date"]
    assert again["wall_time_s"] == first["extras"]["wall_time_s"] > again["resumed"]["wall_time_s"]

    # Another epoch count: the demonstrations and the expert's evaluation stand, the student is redone.
    changed = resumed_run.changed
    assert sorted(changed["stages_reused"]) == ["demos-spatial", "eval-expert"]
    assert changed["pipeline_config"]["epochs"] == 3
    assert changed["stage_times_s"]["evaluate expert"] == times["evaluate expert"]  # reused: the first run's

    # Another run learns from this run's demonstrations without recording any.
    other = tmp_path / "other"
    run_pipeline(*small_pipeline(), "--out", str(other), "--demos", str(resumed_run.out / "demos"))
    doc = json.loads((other / "report.json").read_text())
    assert not (other / "demos").exists()
    assert doc["fingerprints"]["demonstrations"] == first["fingerprints"]["demonstrations"]


def test_bad_demos_and_both_flags_are_one_line_errors(tmp_path):
    for args, words in (
        (("--demos", str(tmp_path / "none")), "demos must be an MCAP file or a folder of them"),
        (("--resume", "--overwrite"), "choose one of resume and overwrite"),
    ):
        proc = run_pipeline(*args, "--out", str(tmp_path / "x"), ok=False)
        assert proc.returncode == 2 and words in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
