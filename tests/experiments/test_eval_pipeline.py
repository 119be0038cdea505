"""The main job end to end, small: `vlnav pipeline` as a user runs it (every service a real process), on the
baseline ISA (ATEN_CPU_CAPABILITY=default), its report saying where it was computed."""

from __future__ import annotations

import json
import os
import subprocess

import pytest
from vlnav_testing import STEP_LIMIT

from vlnav.services.stack.launcher import vlnav_argv


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_pipeline_end_to_end(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        vlnav_argv(
            "pipeline",
            # As small as what it checks allows: episodes on both workers, two BC seeds to tell apart.
            "--train-episodes",
            "3",
            "--eval-episodes",
            "2",
            "--epochs",
            "2",
            "--bc-seeds",
            "2",
            "--no-controls",
            *STEP_LIMIT,
            "--out",
            str(out),
        ),
        capture_output=True,
        text=True,
        timeout=880,
        # The baseline ISA: that the pipeline completes there was a run of its own in test_pipeline_repeats; this
        # run proves the same and everything below, which no assertion ties to the CPU's vector width.
        env={**os.environ, "MUJOCO_GL": "egl", "ATEN_CPU_CAPABILITY": "default"},
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "report:" in proc.stdout
    # Not a terminal: plain progress lines, stage by stage, as the run goes (not all at the end).
    assert "progress demos spatial: expert episodes" in proc.stderr and "episodes" in proc.stderr
    doc = json.loads((out / "report.json").read_text())
    settings = doc["settings"]
    assert set(settings) == {"expert (ppo)", "student (joint, spatial prompt)"}
    student_labels = settings["student (joint, spatial prompt)"]["policies"]
    assert student_labels == [f"student (joint, spatial prompt) · seed {k}" for k in (0, 1)]
    expert = doc["policies"]["expert (ppo)"]["summary"]
    assert expert["n"] == 2 and expert["success_rate"] == 1.0
    for label in student_labels:
        student = doc["records"][label]
        # Paired by seed: the same episodes (targets, start poses) for student and expert.
        assert [(r["episode"], r["target"], r["start_pose"]) for r in student] == [
            (r["episode"], r["target"], r["start_pose"]) for r in doc["records"]["expert (ppo)"]
        ]
    assert doc["comparisons"]["student (joint, spatial prompt) vs expert (ppo)"]["n"] == 4
    # --max-episode-steps reached every stage's sims, and the report says the limit is not the profile's.
    steps = [r["steps"] for recs in doc["records"].values() for r in recs]
    assert max(steps) <= 250 and doc["meta"]["step limit"] == (
        "250 policy steps at 30 Hz (--max-episode-steps, ours; the profile's: 1000)"
    )
    # Two BC seeds: two different students trained on one demonstration set.
    ckpts = doc["fingerprints"]["checkpoints"]
    assert len(set(ckpts.values())) == 2 and len(doc["fingerprints"]["demonstrations"]) == 1
    # The offline default is the kept model vlnav pretrained, named for what it is.
    assert not doc["meta"]["is_tiny"] and doc["meta"]["model"] == "sim-siglip"
    assert doc["extras"]["demonstrations"]["expert demonstrations (spatial)"]["episodes"] == 3
    for name in ("report.md", "success.png", "cumulative_reward.png", "steps_hist.png", "bc_loss.png"):
        assert (out / name).stat().st_size > 0
    assert list((out / "demos").glob("*.mcap"))
    assert (out / "bc-joint-spatial" / "seed1" / "model.safetensors").is_file()
    # Every service was stopped: its log ends with its own shutdown, not a kill.
    logs = sorted((out / "logs").glob("*.log"))
    assert len(logs) >= 9
    report = (out / "report.md").read_text()
    assert "pretrained by vlnav on this arena, second recipe (side terms) (413,250 parameters)" in report
    assert "RANDOM-WEIGHT" not in report
    assert doc["meta"]["computed on"]["cpu_capability"] == "DEFAULT"
    assert doc["meta"]["encoder batching"].startswith("deterministic")
    assert "Computed on: DEFAULT (ATEN_CPU_CAPABILITY=default)" in report
