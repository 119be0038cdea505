"""`vlnav status` sees services of other processes and drops killed ones; services stop cleanly on SIGTERM."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import subprocess
import time

from vlnav_testing import VLNAV, vlnav

from common import bus


def _presence(connect: str, ident: str) -> None:
    """A minimal service: joins the bus through the router and announces itself until killed."""
    stop = bus.install_signal_handlers()
    with (
        bus.open_session(bus.BusConfig(mode="client", connect=(connect,))) as session,
        bus.Presence(session, "rs", "probe", ident, stats=lambda: {"beats": 1}),
    ):
        stop.wait()


def _status(endpoint: str) -> list[dict]:
    out = vlnav("status", "--run", "*", "--json", "--connect", endpoint, "--mode", "client", timeout=30).stdout
    return json.loads(out)


def _wait_until(predicate, timeout_s: float) -> float:
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"condition not met within {timeout_s} s")
        time.sleep(0.05)
    return time.monotonic() - t0


def test_status_lists_live_services_and_drops_a_killed_one(endpoint: str, start_service) -> None:
    start_service("router", "--listen", endpoint, "--run", "rs")
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_presence, args=(endpoint, f"p{i}")) for i in range(2)]
    for p in procs:
        p.start()
    try:
        _wait_until(
            lambda: (
                {(r["service"], r["id"]) for r in _status(endpoint)}
                >= {("probe", "p0"), ("probe", "p1"), ("router", "0")}
            ),
            30,
        )
        row = next(r for r in _status(endpoint) if r["id"] == "p0")
        assert row["pid"] == procs[0].pid and row["host"] and row["version"] and row["started"]
        assert row["stats"] == {"beats": 1}

        os.kill(procs[0].pid, signal.SIGKILL)
        t_kill = time.monotonic()
        probe = bus.BusConfig(mode="client", connect=(endpoint,))
        with bus.open_session(probe) as session:  # one session polled quickly, not a process per poll
            _wait_until(lambda: ("rs", "probe", "p0") not in bus.alive(session, "rs", "probe", 0.5), 2.0)
        assert time.monotonic() - t_kill <= 2.0
        assert {r["id"] for r in _status(endpoint) if r["service"] == "probe"} == {"p1"}
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join(5)
    assert procs[1].exitcode == 0  # SIGTERM: clean exit


def test_router_exits_zero_within_5s_of_sigterm(endpoint: str) -> None:
    proc = subprocess.Popen(
        [*VLNAV, "router", "--listen", endpoint], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        with bus.open_session(bus.BusConfig(mode="peer", connect=(endpoint,))) as session:
            _wait_until(lambda: bus.alive(session, "default", "router", 0.5) != [], 30)
        proc.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        assert proc.wait(5) == 0, proc.stdout.read()
        assert time.monotonic() - t0 < 5
    finally:
        if proc.poll() is None:
            proc.kill()


def test_status_with_nothing_running_says_so(endpoint: str) -> None:
    out = vlnav("status", "--connect", endpoint).stdout
    assert "no live vlnav services" in out


def test_bad_bus_settings_are_clear_errors() -> None:
    proc = vlnav("status", "--mode", "client", "--connect", "nonsense", check=False)
    assert proc.returncode != 0 and "endpoint must look like" in proc.stderr
    proc = vlnav("status", "--mode", "hovercraft", check=False)
    assert proc.returncode != 0 and "bus mode must be one of" in proc.stderr
