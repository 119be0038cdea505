"""A recorder killed and restarted with --resume (docs/recording.md, "Restarting a recorder"), and the check
a sim worker asks about its own publications (docs/protocol.md, "The drain barrier"). Real `vlnav record`
processes on a peer mesh, fed by the stepping publisher of services/bench/recorder.py; files read back with
the independent `mcap` reader."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

from mcap.reader import make_reader

from vlnav.common import bus, drain
from vlnav.services.bench import recorder as bench
from vlnav.services.bench.procs import stop_child

RUN = "resume"
STEPS = 12
ENVS = 2
STREAMS = ("obs", "emb", "act/expert")
# At its default SCHED_IDLE a recorder gets next to no CPU while the suite's other tests fill both cores, and
# these flush requests wait 5 s: the test is about what the files hold, not about the priority
# (test_recorder_priority is).
NORMAL = ("--priority", "normal")


def _check(session, first: int, last: int, events=(), tries: int = 4) -> dict:
    """The recorder's answer to a sim worker's check; asked again when none came, as a worker does (it treats
    no answer as nothing confirmed and asks at its next record_check_s: services/sim/unrecorded.py)."""
    check = drain.Check("w0", first, last, tuple(events))
    for _ in range(tries):
        result = drain.request_flush(session, RUN, drain.FlushRequest(streams=STREAMS, timeout_s=5, check=check))
        assert list(result.replies) == ["recorder"], result.replies
        if "unwritten" in result.replies["recorder"]:  # an answer, not request_flush's "no answer" entry
            return result.replies["recorder"]
    raise AssertionError(f"no answer to {tries} checks: {result.replies}")


def test_a_killed_recorder_restarted_with_resume_counts_what_its_files_hold(tmp_path: Path) -> None:
    hub = bus.free_tcp_endpoint()
    out = tmp_path / "out"
    with bus.open_session(bus.embedded_config(hub, listen_hub=True)) as session:
        first = bench.start_recorder(hub, RUN, out, *NORMAL, log_file=open(tmp_path / "first.log", "wb"))
        try:
            assert bench.wait_alive(session, RUN, "recorder", timeout_s=60), (tmp_path / "first.log").read_text()
            bench.drive(session, RUN, envs=ENVS, steps=STEPS, image_px=32, episode_len=5, wait_matching_s=20)
            # Answered right after a chunk went to disk: what it says is written survives a SIGKILL.
            answer = _check(session, 0, STEPS + 2, [(0, "start"), (0, "end"), (99, "end")])
            assert answer["unwritten"] == {"seqs": [STEPS, STEPS + 1, STEPS + 2], "events": [[99, "end"]]}, answer
            assert answer["complete"] is False and answer["queued"] == 0
        finally:
            os.kill(first.pid, signal.SIGKILL)
            first.wait()
        with bus.LivenessWatch(session, RUN, "recorder") as watch:  # its token goes with its session
            assert watch.wait_for(lambda ids: not ids, 30)

        second = bench.start_recorder(hub, RUN, out, "--resume", *NORMAL, log_file=open(tmp_path / "second.log", "wb"))
        try:
            assert bench.wait_alive(session, RUN, "recorder", timeout_s=60), (tmp_path / "second.log").read_text()
            again = _check(session, 0, STEPS - 1, [(0, "start"), (0, "end")])
            assert again["unwritten"] == {"seqs": [], "events": []} and again["complete"] is True, again
            assert again["resumed"]["files"] == 1 and again["resumed"]["messages"] > 3 * STEPS, again
        finally:
            printed = stop_child(second)
    assert second.returncode == 0, (tmp_path / "second.log").read_text()
    summary = json.loads(printed)
    # Never overwritten: the killed recorder's file stays, the new one takes the next index.
    assert sorted(p.name for p in out.glob("*.mcap")) == [f"{RUN}_000.mcap", f"{RUN}_001.mcap"]
    assert [Path(f).name for f in summary["files"]] == [f"{RUN}_001.mcap"]
    with open(out / f"{RUN}_001.mcap", "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta["vlnav.recording"]["file_index"] == "1"


def test_a_malformed_check_is_answered_with_one_line_and_the_recorder_keeps_going(tmp_path: Path) -> None:
    hub = bus.free_tcp_endpoint()
    with bus.open_session(bus.embedded_config(hub, listen_hub=True)) as session:
        proc = bench.start_recorder(hub, RUN, tmp_path / "out", *NORMAL, log_file=open(tmp_path / "rec.log", "wb"))
        try:
            assert bench.wait_alive(session, RUN, "recorder", timeout_s=60)
            for bad, why in (
                ({"worker": "w0", "seqs": [5, 2]}, "check.seqs must be"),
                ({"worker": "w0", "seqs": [True, 3]}, "check.seqs must be"),
                ({"worker": "w0", "seqs": [0, 10**7]}, "spans more than"),
                ({"worker": "w0", "seqs": [], "events": [[1, "middle"]]}, "check.events"),
                ({"seqs": [0, 1]}, "with a worker"),
            ):
                replies = list(session.get(f"vlnav/{RUN}/recorder/*/flush", payload=json.dumps({"check": bad})))
                body = json.loads(replies[0].ok.payload.to_string())
                assert body["complete"] is False and len(body["missing"]) == 1, body
                assert body["missing"][0].startswith("malformed flush request: ") and why in body["missing"][0]
                assert "\n" not in body["missing"][0]
            assert _check(session, 0, 0)["unwritten"] == {"seqs": [0], "events": []}  # still answering
        finally:
            stop_child(proc)
    assert proc.returncode == 0
