"""A child that someone else stops with SIGTERM, and that exits cleanly, fails its stage at once, naming it.

The signal is real: a ``sitecustomize`` module on PYTHONPATH, acting only in the launcher's children (they
alone have VLNAV_PARENT_PID) and only in the named command, makes that child send SIGTERM to itself once it
is at work (the sim after its 20th observation batch, the encoder after its 10th model call, the recorder
after its 50th record); its own
handler (common.bus) then stops it the graceful way, as a `kill PID` or an orchestrator would. Before, the
stage waited out its whole timeout (the demos stage 1800 s, an evaluation 900 s) for episodes that no one
would run, and an evaluation whose recorder was stopped passed with a quarter of its recording.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from vlnav_testing import tiny_checkpoint

INJECT = """
import os, signal, sys, time
from pathlib import Path

target = os.environ.get("VLNAV_TEST_TERM")
if os.environ.get("VLNAV_PARENT_PID") and sys.argv[1:2] == [target]:
    calls = [0]

    def counted(fn, after):
        def wrapper(*args, **kwargs):
            calls[0] += 1
            if calls[0] == after:
                Path(os.environ["VLNAV_TEST_TERM_AT"]).write_text(str(time.time()))
                os.kill(os.getpid(), signal.SIGTERM)
            return fn(*args, **kwargs)
        return wrapper

    if target == "sim":
        import vlnav.services.sim.service as sim_service

        sim_service.BatchLoop._send = counted(sim_service.BatchLoop._send, 20)
    elif target == "record":
        import vlnav.services.recorder.writer as writer

        writer.Recording.write = counted(writer.Recording.write, 50)
    else:
        import vlnav.services.encoder.backends as backends

        backends.Encoder.encode = counted(backends.Encoder.encode, 10)
"""

EXPECTED = {
    "sim": "exited with status 3: ",  # services.sim.service.STOPPED_EARLY_STATUS
    "encoder": "exited (status 0) before its work was done: ",
    "record": "exited (status 0) before its work was done: ",
}


def _commands(tmp: Path) -> dict[str, list[str]]:
    return {
        "pipeline": [
            "pipeline",
            "--model",
            "tiny-siglip",
            "--train-episodes",
            "4",
            "--eval-episodes",
            "4",
            "--bc-seeds",
            "1",
            "--no-controls",
            "--out",
            str(tmp / "pipeline"),
        ],
        "evaluate": [
            "evaluate",
            "--driver",
            "student",
            "--checkpoint",
            str(tiny_checkpoint(tmp / "ckpt")),
            "--model",
            "tiny-siglip",
            "--episodes",
            "4",
            "--out",
            str(tmp / "evaluate"),
            "--record",
            str(tmp / "recording"),
        ],
    }


@pytest.mark.parametrize(
    ("command", "child"),
    [
        ("pipeline", "sim"),
        ("pipeline", "encoder"),
        ("pipeline", "record"),
        ("evaluate", "sim"),
        ("evaluate", "encoder"),
        ("evaluate", "record"),
    ],
)
@pytest.mark.slow
def test_a_child_stopped_by_someone_else_fails_the_stage_at_once(tmp_path: Path, command: str, child: str) -> None:
    inject = tmp_path / "inject"
    inject.mkdir()
    (inject / "sitecustomize.py").write_text(INJECT)
    stamp = tmp_path / "term_at"
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(inject), *filter(None, [os.environ.get("PYTHONPATH")])]),
        "VLNAV_TEST_TERM": child,
        "VLNAV_TEST_TERM_AT": str(stamp),
    }
    env.pop("VLNAV_PARENT_PID", None)  # the command itself is no child: only its children act
    argv = [sys.executable, "-c", "from vlnav.services.cli import main; main()", *_commands(tmp_path)[command]]
    done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    ended = time.time()
    assert stamp.exists(), f"the {child} was never stopped: {done.stderr[-2000:]}"
    assert done.returncode != 0, done.stdout + done.stderr
    errors = [ln for ln in done.stderr.splitlines() if ln.startswith("error:")]
    assert errors and child in errors[-1] and EXPECTED[child] in errors[-1], done.stderr[-3000:]
    assert ended - float(stamp.read_text()) < 20.0, f"noticed {ended - float(stamp.read_text()):.0f} s after"


def test_a_recorder_expected_to_answer_the_barrier_and_gone_fails_it() -> None:
    """The window the launcher cannot watch: every episode ended, then the run's own recorder went away
    before the barrier. Its missing answer is a recording nobody confirmed, not "no recorder, nothing to wait
    for"."""
    from vlnav.services.stack.evaluate import RecordingIncomplete, drain_recorders
    from vlnav.services.stack.launcher import hub_session

    records = [{"worker": "sim0", "episode": 0, "steps": 3}]
    with hub_session() as (session, _hub):
        assert not drain_recorders(session, "gone", records, ("obs",), timeout_s=1).replies  # none in the run
        with pytest.raises(RecordingIncomplete, match="rec0: no answer to the flush request"):
            drain_recorders(session, "gone", records, ("obs",), timeout_s=1, expect=["rec0"])
