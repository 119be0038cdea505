"""`vlnav bench transport`: zenoh round trip between two processes against a multiprocessing Pipe.

Both paths carry the same bytes: a 64-byte message and one encoded ObsBatch of 8 frames of 256x256x3. The echo
side of each is a separate OS process that sends back what it received; the measuring side times
send -> reply. The ratio column is zenoh's p50 over the Pipe's p50 (1.0 = as fast as a local pipe).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import time
from collections.abc import Callable
from typing import Any

from vlnav.common import bus
from vlnav.services.bench import loadgen, procs, suite
from vlnav.services.bench.config import TransportBench

log = logging.getLogger(__name__)

PING = "vlnav/bench/transport/ping"
PONG = "vlnav/bench/transport/pong"


def payloads() -> dict[str, bytes]:
    spec = loadgen.ProducerSpec(run="bench", worker="w0", batches=1, envs=8, image_px=256)
    obs = loadgen.synthetic_obs(spec, 0, loadgen.random_images(1, spec.envs, spec.image_px))
    return {"64 B": bytes(64), "obs batch 8x256x256x3": obs.encode()}


# --- echo processes (module level: spawned, not forked) ------------------------------------------------------


def _zenoh_echo(cfg: bus.BusConfig, ready: Any, stop: Any) -> None:
    with bus.open_session(cfg) as session:
        pub = bus.declare_publisher(session, PONG)
        sub = session.declare_subscriber(PING, lambda sample: pub.put(sample.payload))
        ready.set()
        stop.wait()
        sub.undeclare()
        pub.undeclare()


def _pipe_echo(conn: Any) -> None:
    while True:
        data = conn.recv_bytes()
        if not data:
            return
        conn.send_bytes(data)


# --- measuring side ------------------------------------------------------------------------------------------


def _round_trips(trip: Callable[[], float], n: int, warmup: int) -> list[float]:
    """Seconds of ``n`` round trips (``trip()`` makes one and returns its time) after ``warmup`` untimed ones."""
    return [trip() for _ in range(warmup + n)][warmup:]


def _time_zenoh(session: Any, payload: bytes, n: int, warmup: int) -> list[float]:
    import queue

    replies: queue.SimpleQueue[float] = queue.SimpleQueue()
    sub = session.declare_subscriber(PONG, lambda sample: replies.put(time.perf_counter()))
    pub = bus.declare_publisher(session, PING)

    def trip() -> float:
        t0 = time.perf_counter()
        pub.put(payload)
        return replies.get(timeout=10.0) - t0  # stamped on arrival, in zenoh's callback thread

    try:
        return _round_trips(trip, n, warmup)
    finally:
        pub.undeclare()
        sub.undeclare()


def _time_pipe(conn: Any, payload: bytes, n: int, warmup: int) -> list[float]:
    def trip() -> float:
        t0 = time.perf_counter()
        conn.send_bytes(payload)
        conn.recv_bytes()
        return time.perf_counter() - t0

    return _round_trips(trip, n, warmup)


def run(cfg: TransportBench) -> dict[str, Any]:
    """Measure both transports for every payload; returns the suite's result dict."""
    n, warmup, shared_memory = cfg.n, cfg.warmup, cfg.shared_memory
    ctx = mp.get_context("spawn")
    hub = bus.free_tcp_endpoint()
    echo_cfg = bus.BusConfig(mode="peer", listen=(hub,), shared_memory=shared_memory)
    me_cfg = bus.BusConfig(mode="peer", connect=(hub,), shared_memory=shared_memory)
    ready, stop = ctx.Event(), ctx.Event()
    echo = procs.start(_zenoh_echo, echo_cfg, ready, stop)
    parent, child = ctx.Pipe()
    pipe_echo = procs.start(_pipe_echo, child)
    rows = []
    try:
        if not ready.wait(30):
            raise RuntimeError("zenoh echo process did not start within 30 s")
        with bus.open_session(me_cfg) as session:
            _wait_for_subscriber(session)
            for name, payload in payloads().items():
                z = suite.percentiles(_time_zenoh(session, payload, n, warmup))
                p = suite.percentiles(_time_pipe(parent, payload, n, warmup))
                rows.append(
                    {
                        "payload": name,
                        "bytes": len(payload),
                        "zenoh_p50_us": z["p50_us"],
                        "zenoh_p99_us": z["p99_us"],
                        "pipe_p50_us": p["p50_us"],
                        "pipe_p99_us": p["p99_us"],
                        "ratio_p50": z["p50_us"] / p["p50_us"],
                    }
                )
    finally:
        stop.set()
        parent.send_bytes(b"")
        for proc in (echo, pipe_echo):
            procs.end(proc, terminate=False)
    return {
        "name": "transport",
        "rows": rows,
        "n": n,
        "shared_memory": shared_memory,
        "ratio": {
            "value": rows[-1]["ratio_p50"],
            "of": "zenoh round-trip p50 (obs batch)",
            "against": "multiprocessing Pipe round-trip p50, same bytes, same run",
        },
    }


def _wait_for_subscriber(session: Any, timeout_s: float = 10.0) -> None:
    """Block until the echo's subscriber is matched, so the first timed put is not lost to discovery."""
    pub = session.declare_publisher(PING)
    try:
        if not procs.wait_matched([pub], timeout_s):
            raise RuntimeError(f"zenoh echo subscriber not matched within {timeout_s:g} s")
    finally:
        pub.undeclare()
