"""`vlnav replay`: publishes recorded bus payloads (observation batches by default) back on their keys.

Payloads go out byte for byte as recorded; only the key can change (``--run`` publishes under another run's
prefix, ``--route`` sends observation batches to a named encoder replica). Timing follows the recorded
receive times divided by ``rate``, or as fast as the bus takes them (``max``; must-arrive publishers block
under congestion, so nothing is dropped).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

from common import bus, keys
from common import dataset

log = logging.getLogger(__name__)

WHAT = ("obs", "all")


def parse_rate(text: str) -> float | None:
    """'max' -> None (no pacing); otherwise a positive speed factor."""
    if text.strip().lower() == "max":
        return None
    try:
        rate = float(text)
    except ValueError:
        raise ValueError(f"--rate must be a positive number or max, got {text!r}") from None
    if not rate > 0:
        raise ValueError(f"--rate must be a positive number or max, got {text!r}")
    return rate


@dataclass(frozen=True)
class ReplayConfig:
    """One replay: which files, how fast, what, and under which keys."""

    files: tuple[str, ...]
    """Recorded MCAP files (or directories of them), played in order."""
    rate: float | None = 1.0
    """Speed factor against the recorded timing; None = as fast as possible."""
    what: str = "obs"
    """obs: observation batches only; all: every recorded bus topic (embeddings, actions, episodes too)."""
    run: str | None = None
    """Publish under this run's keys (payloads unchanged); None keeps the recorded keys."""
    route: str | None = None
    """Encoder id to route observation batches to; None keeps the recorded route."""
    wait_subscribers_s: float = 5.0
    """Before the first sample, wait up to this long for a subscriber on its key."""
    ident: str = "replay"
    """Service id of this process's liveliness token."""

    def __post_init__(self) -> None:
        if not self.files:
            raise ValueError("replay needs at least one file")
        if self.rate is not None and not self.rate > 0:
            raise ValueError(f"rate must be > 0 or None (max), got {self.rate!r}")
        if self.what not in WHAT:
            raise ValueError(f"what must be one of {WHAT}, got {self.what!r}")
        if self.run is not None:
            keys.chunk(self.run, "run name")
        if self.route is not None:
            keys.chunk(self.route, "route")
        keys.chunk(self.ident, "replay id")
        if not self.wait_subscribers_s >= 0:
            raise ValueError(f"wait_subscribers_s must be >= 0, got {self.wait_subscribers_s!r}")


def run(cfg: ReplayConfig, bus_cfg: bus.BusConfig, stop: threading.Event) -> dict[str, Any]:
    """Publish the recorded samples; returns counts per key kind and the achieved rate."""
    kinds = ("obs",) if cfg.what == "obs" else None
    records = dataset.iter_bus(cfg.files, kinds)
    first = next(records, None)  # reads (and checks) the first file before touching the bus
    if first is None:
        return {"published": 0, "by_kind": {}, "elapsed_s": 0.0}
    counts: dict[str, int] = {}
    published = 0
    t_start = time.monotonic()
    with bus.open_session(bus_cfg) as session:
        presence = bus.Presence(session, cfg.run or keys.parse(first.key)[0], "replay", cfg.ident,
                                stats=lambda: {"published": published})
        publishers: dict[str, Any] = {}
        try:
            t0_rec, t0_wall = first.recv_ns, None
            for rec in _chain(first, records):
                if stop.is_set():
                    break
                key = remap(rec.key, cfg.run, cfg.route)
                pub = publishers.get(key)
                if pub is None:
                    pub = publishers[key] = bus.declare_publisher(session, key)
                    if len(publishers) == 1:  # the first key: let subscribers join before anything goes out
                        _wait_matching(pub, cfg.wait_subscribers_s, stop)
                if t0_wall is None:
                    t0_wall = time.monotonic()
                if cfg.rate is not None:
                    due = t0_wall + (rec.recv_ns - t0_rec) / 1e9 / cfg.rate
                    if due > time.monotonic() and stop.wait(due - time.monotonic()):
                        break
                pub.put(rec.payload)
                published += 1
                kind = keys.parse(key)[1]
                counts[kind] = counts.get(kind, 0) + 1
        finally:
            for pub in publishers.values():
                pub.undeclare()
            presence.close()
    elapsed = time.monotonic() - t_start
    result = {"published": published, "by_kind": counts, "elapsed_s": round(elapsed, 3),
              "per_s": round(published / elapsed, 1) if elapsed > 0 else None}
    log.info("replay done: %s", result)
    return result


def remap(key: str, run: str | None, route: str | None) -> str:
    """The recorded key with its run chunk and (observation batches only) route chunk replaced."""
    parts = key.split("/")
    if run is not None:
        parts[1] = run
    if route is not None and len(parts) == 5 and parts[2] == "obs":
        parts[4] = route
    return "/".join(parts)


def _chain(first: Any, rest: Any) -> Any:
    yield first
    yield from rest


def _wait_matching(pub: Any, timeout_s: float, stop: threading.Event) -> None:
    deadline = time.monotonic() + timeout_s
    while not pub.matching_status.matching:
        if time.monotonic() >= deadline or stop.is_set():
            log.warning("no subscriber on %s after %.1f s; publishing anyway", pub.key_expr, timeout_s)
            return
        stop.wait(0.02)
