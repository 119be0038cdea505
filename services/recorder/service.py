"""`vlnav record`: subscribes vlnav/<run>/** and writes every sample into MCAP files (services/recorder/writer.py).

Nothing is dropped: the inbox between zenoh's delivery thread and the writer is bounded with
``overflow="block"``, so when the writer falls behind, delivery waits and must-arrive publishers slow down.
On stop (SIGTERM/SIGINT) samples are written until the bus is quiet (``drain_idle_s``), the
subscription is closed, what is queued is written, then the file is
finished (summary and indexes). A SIGKILL leaves every chunk closed so far readable (chunks close at least
every ``flush_interval_s``).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Any

from common import bus, keys
from common import node as node_mod
from services.recorder.config import RecorderConfig
from services.recorder.writer import Recording

log = logging.getLogger(__name__)


def run(
    cfg: RecorderConfig, bus_cfg: bus.BusConfig, stop: threading.Event, ready: threading.Event | None = None
) -> dict[str, Any]:
    """Record until ``stop`` is set; returns the final counts (received/written per topic, files)."""
    lower_priority(cfg.priority)
    with Recording(cfg) as rec:
        with node_mod.open_node(
            bus_cfg, cfg.run, "recorder", cfg.ident, stop=stop, logger=log, info=lambda: _stats(rec, inbox)
        ) as node:
            inbox = node.inbox(keys.everything(cfg.run), maxsize=cfg.inbox_size, overflow="block")
            node.announce()
            if ready is not None:
                ready.set()
            try:
                pump(
                    inbox,
                    stop,
                    rec.write,
                    idle=rec.tick,
                    every_s=cfg.stats_interval_s,
                    report=lambda: log.info("recorded %s", _stats(rec, inbox)),
                )
                _drain(inbox, rec, cfg)
            finally:
                node.close()  # presence and subscription go; the session stays open for what is queued
                while (item := inbox.get_nowait()) is not None:  # what arrived before the close
                    rec.write(item.key, item.payload, item.t_ns)
        result = _stats(rec, inbox)
    log.info("recording finished: %s", result)
    return result


def pump(
    inbox: bus.Inbox,
    stop: threading.Event,
    handle: Callable[[str, bytes, int], None],
    idle: Callable[[], None] | None = None,
    every_s: float = 0.0,
    report: Callable[[], None] | None = None,
) -> None:
    """Hand each sample of ``inbox`` to ``handle(key, payload, t_ns)`` until ``stop``; ``idle()`` when nothing
    came within a poll, ``report()`` every ``every_s`` (0 = never). Nothing else runs per sample: this is the
    recorder's hot loop."""
    last = time.monotonic()
    while not stop.is_set():
        item = inbox.get(timeout=node_mod.POLL_S)
        if item is not None:
            handle(item.key, item.payload, item.t_ns)
        elif idle is not None:
            idle()
        if every_s and time.monotonic() - last >= every_s:
            if report is not None:
                report()
            last = time.monotonic()


def lower_priority(priority: str) -> str:
    """Put every thread of this process (and, by inheritance, every thread it starts later: zenoh's, the
    writer's) at ``priority``; returns what took effect. Call it before the bus session opens."""
    if priority == "normal":
        return "normal"
    if priority == "idle" and hasattr(os, "sched_setscheduler"):
        try:
            # Per thread on Linux: threads already running (imports may start some) are set one by one.
            for tid in os.listdir("/proc/self/task"):
                try:
                    os.sched_setscheduler(int(tid), os.SCHED_IDLE, os.sched_param(0))
                except ProcessLookupError:  # a thread that ended meanwhile
                    pass
            return "idle"
        except OSError as exc:  # e.g. a container's seccomp profile
            log.warning("SCHED_IDLE refused (%s); running at niceness 10 instead", exc)
    os.nice(10)
    return "low"


def _drain(inbox: bus.Inbox, rec: Recording, cfg: RecorderConfig) -> None:
    """After stop: write what is still arriving until the bus has been quiet for drain_idle_s."""
    deadline = time.monotonic() + cfg.drain_max_s
    while time.monotonic() < deadline:
        item = inbox.get(timeout=cfg.drain_idle_s)
        if item is None:
            return
        rec.write(item.key, item.payload, item.t_ns)
    log.warning("stopped draining after %.1f s: the run is still publishing", cfg.drain_max_s)


def _stats(rec: Recording, inbox: bus.Inbox) -> dict[str, Any]:
    counts = rec.view.counts()
    return {
        "files": [str(p) for p in rec.files],
        "bytes_in": rec.bytes_in,
        "subscribed": inbox.received,
        "queued": inbox.qsize(),
        "received": counts["received"],
        "written": counts["written"],
        "undecodable": counts["undecodable"],
        "rejected": counts["rejected"],
        "episode_ends": counts["episode_ends"],
    }
