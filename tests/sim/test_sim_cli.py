"""`vlnav sim` command line: profile printing, option errors, and one real worker + actor process pair."""

import json
import os
import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

from common import bus
from services.cli import app

VLNAV = str(Path(sys.executable).with_name("vlnav"))


def test_show_profile_prints_the_task_with_overrides():
    result = CliRunner().invoke(app, ["sim", "--show-profile", "--profile", "reference",
                                      "--task", "prompt_style=color-only", "--task", "max_steps=50"])
    assert result.exit_code == 0, result.output
    task = json.loads(result.output)
    assert task["name"] == "reference" and task["success_radius_m"] == 0.3
    assert task["prompt_style"] == "color-only" and task["max_steps"] == 50


def test_bad_settings_fail_with_the_value_quoted():
    result = CliRunner().invoke(app, ["sim", "--show-profile", "--obs-mode", "video"])
    assert result.exit_code == 2 and "'video'" in result.output
    result = CliRunner().invoke(app, ["sim", "--show-profile", "--worker-index", "2", "--num-workers", "2"])
    assert result.exit_code == 2 and "worker_index" in result.output


def test_sim_and_scripted_actor_processes_finish_the_run(tmp_path):
    hub = bus.free_tcp_endpoint()
    env = {**os.environ, "MUJOCO_GL": "egl"}
    common = ["--run", "clitest", "--mode", "peer"]
    actor = subprocess.Popen([VLNAV, "scripted-actor", *common, "--connect", hub, "--listen", "tcp/127.0.0.1:0",
                              "--policy", "pursuit", "--log-level", "warning"], env=env)
    try:
        sim = subprocess.run([VLNAV, "sim", *common, "--listen", hub, "--obs-mode", "state", "--envs", "2",
                              "--episodes", "3", "--worker-index", "0", "--num-workers", "1",
                              "--resend-after-s", "1"], env=env, capture_output=True, text=True, timeout=120)
    finally:
        actor.terminate()
        actor.wait(20)
    assert sim.returncode == 0, sim.stderr[-2000:]
    assert "'episodes': 3" in sim.stderr and "'success': 3" in sim.stderr
    assert actor.returncode == 0  # SIGTERM is a clean stop
