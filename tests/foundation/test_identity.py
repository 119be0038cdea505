"""Identity: a second service of one kind and id in a run refuses to start with a one-line error naming the
live one; so does a second student of one actor name, whatever its id (both would answer every batch)."""

from __future__ import annotations

import json
import time

import pytest
from vlnav_testing import vlnav

PEER = ("--mode", "peer")


def _wait_alive(endpoint: str, run: str, service: str, ident: str, svc, timeout_s: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        rows = json.loads(vlnav("status", "--run", run, "--json", "--connect", endpoint).stdout)
        row = next((r for r in rows if (r["service"], r["id"]) == (service, ident) and "pid" in r), None)
        if row is not None:
            return row
        assert svc.proc.poll() is None, svc.log()
        assert time.monotonic() < deadline, f"{service}/{ident} never came up: {rows}"
        time.sleep(0.5)


def _refused(*args: str) -> str:
    done = vlnav(*args, check=False, timeout=180)
    assert done.returncode == 2, (done.returncode, done.stdout, done.stderr)
    lines = [ln for ln in done.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, done.stderr
    return lines[0]


@pytest.mark.slow
def test_a_second_encoder_with_the_same_id_is_refused(endpoint: str, start_service) -> None:
    start_service("router", "--listen", endpoint, "--run", "id1")
    first = start_service("encoder", "--run", "id1", "--id", "enc0", "--model", "tiny-siglip", "--connect", endpoint)
    row = _wait_alive(endpoint, "id1", "encoder", "enc0", first)
    line = _refused("encoder", "--run", "id1", "--id", "enc0", "--model", "tiny-siglip", "--connect", endpoint)
    assert "an encoder" in line or "a encoder" in line
    assert "'enc0' is already live in run 'id1'" in line and f"pid {row['pid']}" in line, line
    assert first.proc.poll() is None  # the live one carries on
    # Another id is welcome.
    other = start_service("encoder", "--run", "id1", "--id", "enc1", "--model", "tiny-siglip", "--connect", endpoint)
    _wait_alive(endpoint, "id1", "encoder", "enc1", other)


def test_a_second_service_of_any_kind_with_the_same_id_is_refused(endpoint: str, start_service) -> None:
    start_service("router", "--listen", endpoint, "--run", "id2")
    first = start_service("scripted-actor", "--run", "id2", "--id", "a", "--connect", endpoint, *PEER)
    _wait_alive(endpoint, "id2", "expert", "a", first)
    line = _refused("scripted-actor", "--run", "id2", "--id", "a", "--connect", endpoint, *PEER)
    assert "'a' is already live in run 'id2'" in line, line
    # In another run the same id is no clash.
    second = start_service("scripted-actor", "--run", "id2b", "--id", "a", "--connect", endpoint, *PEER)
    _wait_alive(endpoint, "id2b", "expert", "a", second)


def test_one_student_per_worker(endpoint: str, start_service) -> None:
    start_service("router", "--listen", endpoint, "--run", "id3")
    args = ("student", "--run", "id3", "--follow", "id3", "--first-policy-timeout-s", "0", "--connect", endpoint)
    first = start_service(*args, "--id", "s1")
    _wait_alive(endpoint, "id3", "student", "s1", first)
    line = _refused(*args, "--id", "s2")
    assert "student 's1'" in line and "one student per worker" in line, line
    line = _refused(*args, "--id", "s1")
    assert "'s1' is already live" in line, line
    # A student of another actor name drives other workers: no clash.
    other = start_service(*args, "--id", "s3", "--actor", "student-b")
    _wait_alive(endpoint, "id3", "student", "s3", other)


def test_a_refused_second_recorder_writes_nothing(endpoint: str, start_service, tmp_path) -> None:
    start_service("router", "--listen", endpoint, "--run", "id4")
    out = tmp_path / "rec"
    first = start_service("record", "--run", "id4", "--id", "r0", "--out", str(out), "--connect", endpoint, *PEER)
    _wait_alive(endpoint, "id4", "recorder", "r0", first)
    before = sorted(p.name for p in out.iterdir())
    line = _refused("record", "--run", "id4", "--id", "r0", "--out", str(out), "--connect", endpoint, *PEER)
    assert "'r0' is already live in run 'id4'" in line, line
    assert sorted(p.name for p in out.iterdir()) == before == ["id4_000.mcap"]  # no second, empty file
    assert first.proc.poll() is None
