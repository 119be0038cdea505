"""A clean exit: every service kind, SIGTERMed while it works, exits with status 0 within EXIT_S of the signal
and within AFTER_CLOSE_S of its zenoh session closing (the line common/bus.py logs then; what follows is the
interpreter's own exit, docs/performance.md "Exit"). A real stack of processes (encoder, two sim workers in
pixels mode, the PPO expert, a student, `learner serve`, a recorder, a router) started from the stack
description by the Launcher; each is stopped in turn while the rest keep the run going. (`vlnav evaluate`:
tests/stack/test_eval_partial.py.)"""

from __future__ import annotations

import re
import signal
import subprocess
import time
from datetime import datetime
from pathlib import Path

import pytest
from vlnav_testing import tiny_checkpoint

from vlnav.common import bus
from vlnav.services.learner import LearnerConfig
from vlnav.services.stack import description
from vlnav.services.stack.launcher import Launcher, hub_session, vlnav_argv

RUN = "sigterm"
EXIT_S = 5.0
"""From SIGTERM to exit: the step in hand, the recorder's drain (at most 1.5 s), the close, the exit."""
AFTER_CLOSE_S = 1.0
"""From the session's close to the process's end (issue 32): before the fix, the PPO expert's and the
learner's teardown took 0.7 s of CPU, several seconds of wall time on a loaded 2-core host."""

_CLOSED = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) \S+ INFO vlnav\.common\.bus: zenoh session closed", re.M)


def _closed_at(log: str) -> float | None:
    """Wall-clock time of the last 'zenoh session closed' line of a child's log (setup_logging's format)."""
    found = _CLOSED.findall(log)
    return datetime.strptime(found[-1], "%Y-%m-%d %H:%M:%S,%f").timestamp() if found else None


def _batches(session, ident: str) -> int:
    for reply in bus.query_info(session, RUN, timeout_s=2.0):
        if reply.get("service") == "sim" and reply.get("id") == ident:
            return int(reply["stats"]["batches"])
    return 0


def _busy(session, idents: list[str], more: int = 5, timeout_s: float = 120.0) -> None:
    """Wait until each named sim worker has applied ``more`` batches beyond what it had."""
    start = {i: _batches(session, i) for i in idents}
    deadline = time.monotonic() + timeout_s
    while not all(_batches(session, i) >= start[i] + more for i in idents):
        assert time.monotonic() < deadline, f"sims {idents} made no progress"
        time.sleep(0.3)


def _router_alive(endpoint: str, timeout_s: float = 120.0) -> None:
    with bus.open_session(bus.BusConfig(mode="peer", connect=(endpoint,))) as probe:
        deadline = time.monotonic() + timeout_s
        while not bus.alive(probe, RUN, "router", 0.5):
            assert time.monotonic() < deadline, "the router's token never came"


@pytest.mark.slow
# The 1 s bound is wall-clock time: beside another test's pipeline on 2 cores a torch process's exit took 1.15 s.
@pytest.mark.alone
def test_every_service_kind_exits_0_soon_after_sigterm_and_within_1_s_of_its_session_closing(tmp_path: Path) -> None:
    ckpt = tiny_checkpoint(tmp_path / "ckpt", full_speed=False)
    common = dict(profile="paper", num_workers=1, num_envs=2, evaluation=True)
    (sim_a,) = description.sims(RUN, "expert", 0, 0, prefix="a-", **common)
    (sim_b,) = description.sims(RUN, "student", 0, 1, prefix="b-", **common)
    sim_a = description.Service("sim-expert", description.replace(sim_a.config, worker_id="simA"), "sim")
    sim_b = description.Service("sim-student", description.replace(sim_b.config, worker_id="simB"), "sim")
    services = {
        "encoder": description.encoder(RUN, "tiny-siglip"),
        # The pipeline's expert (torch and stable-baselines3 loaded at its first batch): the slow exit of CI.
        "expert": description.expert(RUN, "ppo"),
        "student": description.student(RUN, ckpt),
        "learner": description.Service("learner", LearnerConfig(run=RUN, min_samples=16, batch_size=16), "learner"),
        "recorder": description.recorder(RUN, tmp_path / "rec"),
    }
    router_ep = bus.free_tcp_endpoint()
    exits: dict[str, tuple[int | None, float, float]] = {}
    """name: (status, seconds from SIGTERM to exit, seconds from the session's close to exit)"""
    logs: dict[str, Path] = {}
    with hub_session() as (session, hub), Launcher(tmp_path / "logs", hub, config_dir=tmp_path / "configs") as launcher:
        for svc in services.values():
            launcher.start_service(svc)
        launcher.start("router", vlnav_argv("router", "--listen", router_ep, "--run", RUN), "router", bus_args=False)
        for svc in services.values():
            launcher.wait_alive(session, RUN, svc.kind, 1, 180)
        for svc in (sim_a, sim_b):
            launcher.start_service(svc)
        launcher.wait_alive(session, RUN, "sim", 2, 180)
        _router_alive(router_ep)

        def stop(name: str) -> None:
            child = launcher.children[name]
            assert child.alive(), child.log_tail()
            sent = time.time()
            child.proc.send_signal(signal.SIGTERM)
            try:
                code: int | None = child.proc.wait(EXIT_S + 10)
            except subprocess.TimeoutExpired:
                code = None  # the launcher kills it on leaving
            ended = time.time()
            closed = _closed_at(child.log_path.read_text(errors="replace"))
            exits[name] = (code, round(ended - sent, 3), round(ended - closed, 3) if closed else float("inf"))
            logs[name] = child.log_path

        # Consumers first, with both sims stepping; then the expert (sim A's driver) while both run; sim A
        # (waiting for its driver); the encoder while sim B runs on it; the student and sim B; the router.
        for name, working in (
            ("learner", ["simA", "simB"]),
            ("recorder", ["simA", "simB"]),
            ("expert", ["simA", "simB"]),
            ("sim-expert", ["simB"]),
            ("encoder", ["simB"]),
            ("student", []),
            ("sim-student", []),
            ("router", []),
        ):
            if working:
                _busy(session, working)
            stop(services[name].name if name in services else name)
    print("SIGTERM exits (status, s after the signal, s after the session closed):", exits)
    bad = {n: e for n, e in exits.items() if e[0] != 0 or e[1] > EXIT_S or e[2] > AFTER_CLOSE_S}
    assert not bad, {n: (e, logs[n].read_text(errors="replace")[-1500:]) for n, e in bad.items()}
