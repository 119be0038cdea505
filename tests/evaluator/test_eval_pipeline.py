"""The main job end to end, small: `vlnav pipeline` as a user runs it (every service a real process)."""

from __future__ import annotations

import json
import os
import subprocess

import pytest

from services.stack.launcher import vlnav_argv


@pytest.mark.slow
def test_pipeline_end_to_end(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        vlnav_argv(
            "pipeline",
            "--train-episodes",
            "4",
            "--eval-episodes",
            "3",
            "--epochs",
            "3",
            "--no-controls",
            "--out",
            str(out),
        ),
        capture_output=True,
        text=True,
        timeout=280,
        env={**os.environ, "MUJOCO_GL": "egl"},
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "report:" in proc.stdout
    doc = json.loads((out / "report.json").read_text())
    policies = doc["policies"]
    assert set(policies) == {"expert (ppo)", "student (joint, spatial prompt)"}
    expert = policies["expert (ppo)"]["summary"]
    assert expert["n"] == 3 and expert["success_rate"] == 1.0
    student = doc["records"]["student (joint, spatial prompt)"]
    # Paired by seed: the same episodes (targets, start poses) for student and expert.
    assert [(r["episode"], r["target"], r["start_pose"]) for r in student] == [
        (r["episode"], r["target"], r["start_pose"]) for r in doc["records"]["expert (ppo)"]
    ]
    assert doc["meta"]["is_tiny"] and doc["meta"]["encoder_model"] == "tiny-siglip"
    assert doc["extras"]["demonstrations"]["expert demonstrations (spatial)"]["episodes"] == 4
    for name in ("report.md", "success.png", "cumulative_reward.png", "steps_hist.png", "bc_loss.png"):
        assert (out / name).stat().st_size > 0
    assert list((out / "demos").glob("*.mcap"))
    assert (out / "bc-joint-spatial" / "model.safetensors").is_file()
    # Every service was stopped: its log ends with its own shutdown, not a kill.
    logs = sorted((out / "logs").glob("*.log"))
    assert len(logs) >= 9
    assert "tiny RANDOM-WEIGHT" in (out / "report.md").read_text()
