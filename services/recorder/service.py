"""`vlnav record`: subscribes vlnav/<run>/** and writes every sample into MCAP files (services/recorder/writer.py).

Nothing is dropped: the inbox between zenoh's delivery thread and the writer is bounded with
``overflow="block"``, so when the writer falls behind, delivery waits and must-arrive publishers slow down.
On stop (SIGTERM/SIGINT) samples are written until the bus is quiet (``drain_idle_s``), the
subscription is closed, what is queued is written, then the file is
finished (summary and indexes). A SIGKILL leaves every chunk closed so far readable (chunks close at least
every ``flush_interval_s``).
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from vlnav.common import bus, keys
from vlnav.common import node as node_mod
from vlnav.common.drain import FlushRequest
from vlnav.services.recorder.config import RecorderConfig
from vlnav.services.recorder.writer import Recording

log = logging.getLogger(__name__)


def run(
    cfg: RecorderConfig, bus_cfg: bus.BusConfig, stop: threading.Event, ready: threading.Event | None = None
) -> dict[str, Any]:
    """Record until ``stop`` is set; returns the final counts (received/written per topic, files)."""
    lower_priority(cfg.priority)
    # Bound in the block below, before the node is announced: nothing asks the info callback earlier.
    rec: Recording
    inbox: bus.Inbox
    # The duplicate check comes before the Recording, which opens its first file: a second recorder of this
    # id is refused without leaving an empty <run>_000.mcap beside the first one's.
    with node_mod.open_node(
        bus_cfg, cfg.run, "recorder", cfg.ident, stop=stop, logger=log, info=lambda: _stats(rec, inbox), unique=False
    ) as node:
        bus.refuse_duplicate(node.session, cfg.run, "recorder", cfg.ident)
        inbox = node.inbox(keys.everything(cfg.run), maxsize=cfg.inbox_size, overflow="block")
        with Recording(cfg) as rec:
            flush_key = keys.recorder_flush(cfg.run, cfg.ident)
            flusher = Flusher(rec, inbox, lambda: _stats(rec, inbox), flush_key)
            rec.on_chunk_closed = flusher.on_chunk_closed
            queryable = node.session.declare_queryable(flush_key, flusher.on_query)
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
                    wanted=flusher.wanted,
                    serve=flusher.serve,
                )
                _drain(inbox, rec, cfg)
            finally:
                with contextlib.suppress(zenoh.ZError):
                    queryable.undeclare()
                node.close()  # presence and subscription go; the session stays open for what is queued
                while (item := inbox.get_nowait()) is not None:  # what arrived before the close
                    rec.write(item.key, item.payload, item.t_ns)
                flusher.serve(final=True)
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
    wanted: threading.Event | None = None,
    serve: Callable[[], None] | None = None,
) -> None:
    """Hand each sample of ``inbox`` to ``handle(key, payload, t_ns)`` until ``stop``; ``idle()`` when nothing
    came within a poll, ``report()`` every ``every_s`` (0 = never), ``serve()`` while ``wanted`` is set (a
    flush request waits). Nothing else runs per sample: this is the recorder's hot loop."""
    last = time.monotonic()
    while not stop.is_set():
        item = inbox.get(timeout=node_mod.POLL_S)
        if item is not None:
            handle(item.key, item.payload, item.t_ns)
        elif idle is not None:
            idle()
        if wanted is not None and wanted.is_set() and serve is not None:
            serve()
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


class Flusher:
    """The drain barrier's recorder side (docs/protocol.md): flush requests arrive on zenoh's thread and are
    answered from the writer's, once what they name is written and the open chunk is on disk."""

    CHECK_EVERY_S = 0.05
    """How often a waiting request is checked while samples keep coming."""

    def __init__(self, rec: Recording, inbox: bus.Inbox, stats: Callable[[], dict[str, Any]], key: str) -> None:
        self.rec, self.inbox, self.stats, self.key = rec, inbox, stats, key
        self.wanted = threading.Event()
        self._lock = threading.Lock()
        self._pending: collections.deque[tuple[zenoh.Query, FlushRequest | None, str, float, float]] = (
            collections.deque()
        )
        self._checked = 0.0
        self.answered = 0

    def on_query(self, query: zenoh.Query) -> None:
        """Zenoh's thread: parse and queue (never block it: it also delivers the samples being waited for)."""
        text = query.payload.to_string() if query.payload is not None else ""
        try:
            request: FlushRequest | None = FlushRequest.from_json(text)
            error = ""
        except ValueError as exc:
            request, error = None, f"malformed flush request: {exc}"
        now = time.monotonic()
        deadline = now + (request.timeout_s if request is not None else 0.0)
        with self._lock:
            self._pending.append((query, request, error, now, deadline))
        self.wanted.set()

    def serve(self, final: bool = False) -> None:
        """Answer every request that is satisfied or past its deadline (``final``: all of them, now)."""
        now = time.monotonic()
        if not final and now - self._checked < self.CHECK_EVERY_S and self.inbox.qsize():
            return
        self._checked = now
        with self._lock:
            pending = list(self._pending)
        answers = []
        for entry in pending:
            query, request, error, asked, deadline = entry
            if request is None:
                answers.append((entry, [error]))
                continue
            if request.check is not None:
                # Answered at the next chunk close (on_chunk_closed), at once if nothing waits to be flushed.
                if final or not self.rec.unflushed or now >= deadline:
                    answers.append((entry, []))
                continue
            missing = self.rec.view.missing(request.episodes, request.streams, request.policy_version)
            if not request.episodes and request.policy_version is None and self.inbox.qsize() and not final:
                missing = ["samples still queued"]  # an empty request: what has arrived, written
                if now < deadline:
                    continue
            if missing and now < deadline and not final:
                continue
            answers.append((entry, missing))
        if not answers:
            return
        if not self._take([entry for entry, _ in answers]):
            return
        if self.rec.unflushed:
            self.rec.flush()  # its on_chunk_closed answers checks still pending; these are taken already
        for entry, missing in answers:
            self._reply(entry, missing, now)

    def on_chunk_closed(self) -> None:
        """The writer's thread, right after a chunk went to disk: what the view holds now is on disk, the
        moment a worker's check asks about."""
        if not self.wanted.is_set():
            return
        with self._lock:
            checks = [e for e in self._pending if e[1] is not None and e[1].check is not None]
        if checks and self._take(checks):
            now = time.monotonic()
            for entry in checks:
                self._reply(entry, [], now)

    def _take(self, entries: list[Any]) -> bool:
        with self._lock:
            if any(e not in self._pending for e in entries):
                return False
            for e in entries:
                self._pending.remove(e)
            if not self._pending:
                self.wanted.clear()
        return True

    def _reply(self, entry: Any, missing: list[str], now: float) -> None:
        query, request, error, asked, _ = entry
        body: dict[str, Any] = {
            "complete": not missing,
            "missing": missing[:50],
            "missing_count": len(missing),
            "waited_s": round(now - asked, 3),
            "policy_version": self.rec.view.policy_version,
            **self.stats(),
        }
        if request is not None and request.check is not None:
            body["unwritten"] = unwritten = self.rec.view.unwritten(request.check, request.streams)
            body["complete"] = not (unwritten["seqs"] or unwritten["events"])
        elif missing:
            log.warning("flush request answered incomplete: %d missing, e.g. %s", len(missing), missing[:3])
        with contextlib.suppress(zenoh.ZError):
            # On its own key, not the query's wildcard: replies of several recorders stay apart.
            query.reply(self.key, json.dumps(body))
            query.drop()
        self.answered += 1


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
        "resumed": rec.resumed,
    }
