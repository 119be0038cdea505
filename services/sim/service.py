"""Sim worker service: publishes ObsBatch on keys.obs(run, worker, route), applies the driver's ActBatch from
keys.act(run, driver, worker), watches EmbBatch on keys.emb(run, worker), publishes EpisodeEvent on
keys.episode(run, worker).

A batch (one seq) is complete when its action batch has arrived and, in pixels mode with ``wait_emb``, its
embedding batch has been seen: that is the flow control that keeps a worker from outrunning its encoder.
In pixels mode each batch is routed to one live encoder (sorted live ids, index worker_index % count, among
the replicas that common/routing.py's EncoderHealth prefers); if that encoder disappears, or nothing answers
within ``resend_after_s`` (longer while replies are slow: DEADLINE_FACTOR), the same batch (same seq) goes
out again, to the next live encoder, and an encoder that missed the deadline is demoted: batches go around it
until it answers again (a trial batch now and then). A token whose info query never answers (a spoof, a hung process) gets no batch while another replica
is healthy. Late, duplicate and malformed replies, and replies whose payload contradicts their key, are
counted and never applied.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from functools import partial
from typing import Any

import zenoh

from vlnav.common import bus, drain, keys
from vlnav.common.messages import ActBatch, EmbBatch, MessageError, decode
from vlnav.common.node import Node, open_node
from vlnav.common.routing import EncoderHealth, pick_encoder
from vlnav.services.sim.config import MIX_ACTOR, SimConfig
from vlnav.services.sim.unrecorded import Unrecorded
from vlnav.services.sim.worker import Pending, Rejected, SimWorker

logger = logging.getLogger(__name__)

POLL_WHILE_WAITING_S = 0.1
"""Wake-up period while waiting for an encoder or driver to appear (a sleep, not a spin)."""
DRIVER_APPEAR_GRACE_S = 0.5
"""When a driver's token is first seen, batches it has not answered yet are re-published only if it still has
not answered them this long after: a driver's subscriber is declared before its token, so the token often
arrives after the driver already has the batch, and re-publishing at once made it answer twice (issue 35)."""

REPROBE_S = 2.0
"""How often an encoder whose info query has not answered is asked again."""

CHECK_TIMEOUT_S = 5.0
"""A recorder answers a check at its next chunk close (at least every flush_interval_s, 2 s by default)."""

REPLY_WINDOW = 16
"""Completed batches whose reply times the re-publish deadline follows."""

DEADLINE_FACTOR = 3.0
"""A batch is re-published after ``resend_after_s`` or this many times the slowest recent reply, whichever is
longer: an So400M-size encoder on a CPU answers a batch in seconds per image, and re-publishing what it is
still working on only lengthens its queue (each copy is encoded again), so every later batch is later still."""


STOPPED_EARLY_STATUS = 3
"""Exit status of `vlnav sim` stopped (SIGTERM, SIGINT) before the episodes of its budget ended."""


def run(
    cfg: SimConfig, bus_cfg: bus.BusConfig, stop: threading.Event, worker: SimWorker | None = None
) -> dict[str, Any]:
    """Run one sim worker until its episodes are done, ``cfg.max_steps`` batches were applied, or ``stop``.

    A ``worker`` passed in must have been made in this thread (pixels mode: its EGL context is current
    only in the thread that created it)."""
    worker = worker or SimWorker(cfg)  # builds the MuJoCo model first: bad settings fail before the bus
    try:
        health = EncoderHealth(retry_after_s=max(2 * cfg.resend_after_s, 10.0))

        def info() -> dict[str, Any]:
            return {**worker.stats(), "encoders_not_healthy": health.report()}

        # The ExitStack undeclares every watch before the node and its session close (else the interpreter hangs).
        with (
            open_node(bus_cfg, cfg.run, "sim", cfg.ident, stop=stop, info=info, logger=logger) as node,
            contextlib.ExitStack() as declared,
        ):
            encoders = declared.enter_context(bus.LivenessWatch(node.session, cfg.run, "encoder"))
            drivers = declared.enter_context(bus.LivenessWatch(node.session, cfg.run, cfg.driver_kind))
            recorders = declared.enter_context(bus.LivenessWatch(node.session, cfg.run, "recorder"))
            mail = node.inbox(reply_keys(cfg))  # actions and embeddings in one queue, so one thread waits on both
            node.announce()
            logger.info(
                "sim worker %s: %d envs, %s mode, driver %s, profile %s, episodes %s, splits %d",
                cfg.ident,
                cfg.num_envs,
                cfg.obs_mode,
                cfg.driver,
                cfg.profile,
                _describe(cfg),
                cfg.splits,
            )
            loop = None
            if wait_for_services(node.session, cfg, stop):
                loop = BatchLoop(cfg, worker, node, mail, encoders, drivers, health, recorders)
                loop.run()
                if cfg.drain_s > 0 and loop.ended:
                    loop.settle_recorded(time.monotonic() + cfg.drain_s)
                    confirm_recorded(node.session, cfg, loop.ended)
    finally:
        worker.close()
    stats = worker.stats()
    # A worker with an episode budget that a signal stopped first has not done its work: whoever started it
    # (a pipeline stage, an evaluation) must not read its clean exit as "all my episodes ended".
    stats["stopped_early"] = bool(cfg.episodes) and stop.is_set() and (loop is None or bool(loop.pending))
    if stats["stopped_early"]:
        logger.error(
            "sim worker %s: stopped before its episodes were done (%d ended); exiting with status %d",
            cfg.ident,
            sum(stats["outcomes"].values()),
            STOPPED_EARLY_STATUS,
        )
    logger.info("sim worker %s done: %s", cfg.ident, stats)
    return stats


def reply_keys(cfg: SimConfig) -> tuple[str, ...]:
    """What the worker subscribes to: its driver's actions, its embeddings and, with ``expert_mix``, the
    expert's actions (BatchLoop tells them apart by position)."""
    out = (keys.act(cfg.run, cfg.driver, cfg.ident), keys.emb(cfg.run, cfg.ident))
    return (*out, keys.act(cfg.run, MIX_ACTOR, cfg.ident)) if cfg.mixes else out


def wait_for_services(session: zenoh.Session, cfg: SimConfig, stop: threading.Event) -> bool:
    """Sleep until every service of ``cfg.wait_for`` has a liveliness token; False if stopped first."""
    for spec in cfg.wait_for:
        kind, _, ident = spec.partition("/")
        with bus.LivenessWatch(session, cfg.run, kind) as watch:

            def present(ids: list[str], ident: str = ident) -> bool:  # bound now: the lambda runs in this pass only
                return ident in ids if ident else bool(ids)

            if not present(watch.ids()):
                logger.info("waiting for %s on run %s before the first episode", spec, cfg.run)
            while not watch.wait_for(present, timeout_s=3600.0, stop=stop):
                if stop.is_set():
                    return False
    return True


def confirm_recorded(session: zenoh.Session, cfg: SimConfig, ended: list[tuple[str, int, int]]) -> bool:
    """Hold the session open until the run's recorders confirm ``ended`` (worker, episode, steps) on every
    stream this worker's batches fill; True when they did or none is live. Incomplete is a warning here: the
    stage that started the worker decides what an incomplete recording means."""
    if not drain.recorders(session, cfg.run):
        return True
    t0 = time.monotonic()
    request = drain.FlushRequest(
        episodes=tuple(sorted(ended)), streams=drain.streams_of(cfg.driver, cfg.waits_for_emb), timeout_s=cfg.drain_s
    )
    result = drain.request_flush(session, cfg.run, request)
    if result.complete:
        logger.info(
            "sim worker %s: recorder(s) %s confirmed its %d episodes on disk in %.2f s",
            cfg.ident,
            ", ".join(sorted(result.replies)),
            len(ended),
            time.monotonic() - t0,
        )
        return True
    missing = result.missing()
    logger.warning(
        "sim worker %s: the recorders did not confirm its episodes within %g s: %d missing, e.g. %s",
        cfg.ident,
        cfg.drain_s,
        len(missing),
        "; ".join(missing[:3]),
    )
    return False


class BatchLoop:
    """Publishes each group's batch, collects replies, applies complete batches, re-publishes late ones."""

    def __init__(
        self,
        cfg: SimConfig,
        worker: SimWorker,
        node: Node,
        mail: bus.Inbox,
        encoders: bus.LivenessWatch,
        drivers: bus.LivenessWatch,
        health: EncoderHealth | None = None,
        recorders: bus.LivenessWatch | None = None,
    ) -> None:
        """``node`` publishes the batches and events (its publishers live as long as it does)."""
        self.cfg, self.worker, self.node, self.mail = cfg, worker, node, mail
        self.session, self.stop = node.session, node.stop
        self.health = health if health is not None else EncoderHealth(retry_after_s=max(2 * cfg.resend_after_s, 10.0))
        self._probed: dict[str, float] = {}
        """Encoder id -> when its info query was last asked (while it is unconfirmed)."""
        self.encoders, self.drivers = encoders, drivers
        self.pending: dict[int, Pending] = {}
        self.counters = worker.counters
        self._said: set[str] = set()
        self._driver_seen = False
        self._drivers_known: set[str] = set()
        self._topics = dict(zip(mail.keys, ("act", "emb", "mix"), strict=False))
        """Reply key -> what it carries: the driver's actions, embeddings, the expert's actions to mix in."""
        self.ended: list[tuple[str, int, int]] = []
        """(worker, episode, steps) of every episode this loop ended: what the drain barrier asks for."""
        self.recorders = recorders
        self.unrecorded = (
            Unrecorded(cfg.ident, drain.streams_of(cfg.driver, cfg.waits_for_emb), int(cfg.retain_mb * 2**20))
            if recorders is not None and cfg.drain_s > 0 and cfg.record_check_s > 0
            else None
        )
        """Copies of what no recorder confirmed on disk yet; kept once a recorder has been seen in the run."""
        self._keeping = False
        self._next_check = 0.0
        self.reply_s: deque[float] = deque(maxlen=REPLY_WINDOW)
        """Seconds from the (last) publication of each recent complete batch to its last reply."""

    def deadline_s(self) -> float:
        """How long a batch may wait for its replies before it is published again (see DEADLINE_FACTOR)."""
        return max(self.cfg.resend_after_s, DEADLINE_FACTOR * max(self.reply_s, default=0.0))

    # ------------------------------------------------------------------ main loop
    def run(self) -> None:
        self._watch_recorders()
        for event in self.worker.start():
            self._put_event(event)
        for group in range(len(self.worker.groups)):
            self._open(group)
        next_stats = time.monotonic() + self.cfg.stats_every_s
        while self.pending and not self.stop.is_set():
            self._probe_encoders()
            self._send_unsent()
            item = self.mail.get(max(self._wait_s(), 0.0))
            while item is not None:
                self._handle(self._topics.get(item.key, "emb"), item.payload, item.key)
                # With several groups in flight replies never stop coming: look at stop in between.
                item = None if self.stop.is_set() else self.mail.get_nowait()
            self._resend_late()
            self._check_recorded()
            if time.monotonic() >= next_stats:
                next_stats = time.monotonic() + self.cfg.stats_every_s
                logger.info("sim worker %s: %s", self.cfg.ident, self.worker.stats())

    def _open(self, group: int) -> None:
        """Publish the next batch of ``group``, unless the worker is done or at its batch limit."""
        if self.cfg.max_steps and self.worker.counters["batches"] >= self.cfg.max_steps:
            return
        pending = self.worker.next_batch(group)
        if pending is not None:
            self.pending[pending.seq] = pending
            self._send(pending)

    # ------------------------------------------------------------------ replies
    def _handle(self, topic: str, payload: bytes, key: str | None = None) -> None:
        msg: EmbBatch | ActBatch
        try:
            if topic == "emb":
                msg = decode(payload, expect=EmbBatch, key=key)
            else:
                msg = decode(payload, expect=ActBatch, key=key)
        except MessageError as exc:
            self._count(f"bad_{_counted(topic)}", "malformed %s batch ignored: %s", topic, exc)
            return
        # isinstance(msg, EmbBatch) below holds exactly when topic is "emb" (decode refuses any other kind); it
        # tells the type checker which fields msg has.
        if isinstance(msg, EmbBatch) and msg.encoder in self.encoders.ids() and self.health.answered(msg.encoder):
            # Late answers count too: a replica that was slow, not dead, is back.
            logger.info("encoder %s answers again: routing to it again", msg.encoder)
        pending = self.pending.get(msg.seq)
        if pending is None:
            kind = "stale" if self.worker.published(msg.seq) else "bad"
            self._count(
                f"{kind}_{_counted(topic)}",
                "%s batch for seq %d ignored (%s)",
                topic,
                msg.seq,
                "already applied" if kind == "stale" else "never published",
            )
            return
        try:
            if isinstance(msg, EmbBatch):
                self.worker.check_emb(pending, msg)
            else:
                actions = self.worker.check_actions(pending, msg, MIX_ACTOR if topic == "mix" else None)
        except Rejected as exc:
            self._count(f"bad_{_counted(topic)}", "%s batch for seq %d ignored: %s", topic, msg.seq, exc)
            return
        if topic == "mix":
            if pending.expert_actions is not None:
                self._count("stale_act", "duplicate expert act batch for seq %d ignored", msg.seq)
                return
            pending.expert_actions = actions
        elif topic == "act":
            if pending.actions is not None:
                self._count("stale_act", "duplicate act batch for seq %d ignored", msg.seq)
                return
            pending.actions = actions
            self._driver_seen = True
        else:
            if pending.emb_seen:
                self._count("stale_emb", "duplicate emb batch for seq %d ignored", msg.seq)
                return
            pending.emb_seen = True
        if pending.complete(self.cfg.waits_for_emb, self.cfg.mixes):
            del self.pending[pending.seq]
            self.reply_s.append(time.monotonic() - pending.sent_at)
            if self._keeping:
                # Kept from now, not from its first publication: a batch still waiting on its embedding or
                # action is in flight, not lost (a full-size encoder takes seconds), and the recorders'
                # check would otherwise publish it again, to be encoded again; a lost one is the resend's.
                assert self.unrecorded is not None
                self.unrecorded.add_batch(pending.seq, pending.payload)
            for event in self.worker.apply(pending):
                self._put_event(event)
                if event.event == "end":
                    self.ended.append((event.worker, event.episode, event.steps))
            self._open(pending.group)

    # ------------------------------------------------------------------ sending and routing
    def _probe_encoders(self) -> None:
        """Ask the info query of every live encoder not yet confirmed (again every REPROBE_S)."""
        if self.cfg.obs_mode == "state":
            return
        now = time.monotonic()
        live = self.encoders.ids()
        for gone in set(self._probed) - set(live):
            del self._probed[gone]
            self.health.gone(gone)
        unconfirmed = self.health.report()
        for ident in live:
            self.health.seen(ident)
            if ident in self._probed and (ident not in unconfirmed or now - self._probed[ident] < REPROBE_S):
                continue
            self._probed[ident] = now
            bus.ask_info_async(self.session, self.cfg.run, "encoder", ident, partial(self.health.confirmed, ident))

    def _route(self, pending: Pending) -> str | None:
        if self.cfg.obs_mode == "state":
            return keys.NO_ROUTE
        route = pick_encoder(self.cfg.worker_index, self.encoders.ids(), pending.tried, self.health)
        if route is None and not self.cfg.waits_for_emb:
            return keys.NO_ROUTE  # images still go out (recorder, live view); nobody has to encode them
        return route

    def _send(self, pending: Pending, keep_route: bool = False) -> None:
        """Publish ``pending``; with ``keep_route``, to the encoder it went to before if that one is still live
        (a re-publish meant for a driver must not hand the batch to another encoder as well)."""
        keep = keep_route and (pending.route == keys.NO_ROUTE or pending.route in self.encoders.ids())
        route = pending.route if keep else self._route(pending)
        if route is None:
            if self.encoders.ids():
                self._say_once("no_encoder", "waiting up to 1 s for a live encoder's info reply (proof of life)")
            else:
                self._say_once("no_encoder", "waiting for an encoder (no live vlnav/%s/alive/encoder/*)", self.cfg.run)
            pending.route = None
            return
        if "no_encoder" in self._said:
            self._said.discard("no_encoder")
            logger.info("encoder %s is alive: routing batches to it", route)
        self._publisher(route).put(pending.payload)
        pending.route, pending.sent_at = route, time.monotonic()
        pending.sends += 1
        if route != keys.NO_ROUTE:
            pending.tried.append(route)

    def _send_unsent(self) -> None:
        for pending in list(self.pending.values()):
            if pending.route is None:
                self._send(pending)

    def _resend_late(self) -> None:
        now = time.monotonic()
        drivers = set(self.drivers.ids())
        if not drivers:
            if self._drivers_known:
                self._say_once(
                    "no_driver",
                    "driver %s is gone (no live vlnav/%s/alive/%s/*): waiting",
                    self.cfg.driver,
                    self.cfg.run,
                    self.cfg.driver_kind,
                )
            elif not self._driver_seen:  # an actor without a token that answers is fine: say nothing
                self._say_once(
                    "no_driver",
                    "waiting for driver %s (no live vlnav/%s/alive/%s/*)",
                    self.cfg.driver,
                    self.cfg.run,
                    self.cfg.driver_kind,
                )
        elif drivers - self._drivers_known:
            # A driver that joined (or came back) after our put never saw it: zenoh keeps no history.
            if "no_driver" in self._said:
                logger.info("driver %s is alive", self.cfg.driver)
                self._said.discard("no_driver")
            for pending in list(self.pending.values()):
                if pending.actions is None and pending.route is not None and pending.driver_grace_until is None:
                    pending.driver_grace_until = now + DRIVER_APPEAR_GRACE_S
        self._drivers_known = drivers
        for pending in list(self.pending.values()):
            grace = pending.driver_grace_until
            if grace is None or now < grace:
                continue
            pending.driver_grace_until = None
            if pending.actions is None and pending.route is not None:
                self.counters["resends"] += 1
                logger.info(
                    "re-publishing seq %d: the driver appeared after it was sent and has not answered in %.2g s",
                    pending.seq,
                    DRIVER_APPEAR_GRACE_S,
                )
                self._send(pending, keep_route=True)
        live = set(self.encoders.ids())
        for pending in list(self.pending.values()):
            if pending.route is None:
                continue
            lost = (
                self.cfg.waits_for_emb
                and not pending.emb_seen
                and pending.route != keys.NO_ROUTE
                and pending.route not in live
            )
            if lost:
                self._resend(pending, f"encoder {pending.route} is gone")
            elif now - pending.sent_at >= (deadline := self.deadline_s()):
                what = "action" if pending.actions is None else "embedding"
                if pending.actions is not None and self.cfg.mixes and pending.expert_actions is None:
                    what = "expert action"
                if self.cfg.waits_for_emb and not pending.emb_seen and pending.route != keys.NO_ROUTE:
                    self.health.missed(pending.route)
                    self.counters["encoder_demotions"] += 1
                    logger.warning(
                        "encoder %s missed the %.3g s deadline of seq %d: demoted, routing around it",
                        pending.route,
                        deadline,
                        pending.seq,
                    )
                self._resend(pending, f"no {what} after {deadline:.3g} s")

    def _resend(self, pending: Pending, why: str) -> None:
        self._count("resends", "re-publishing seq %d (%s)", pending.seq, why)
        self._send(pending)

    # ------------------------------------------------------------------ what the recorders have
    def _put_event(self, event: Any) -> None:
        payload = event.encode()
        self._publish_event(payload)
        if self._keeping:
            assert self.unrecorded is not None
            self.unrecorded.add_event(event.episode, event.event, payload)

    def _watch_recorders(self) -> None:
        """Keep copies from the first time a recorder is live (a run without one keeps none)."""
        if self.unrecorded is not None and not self._keeping:
            assert self.recorders is not None  # an Unrecorded is only made with a recorder watch
            self._keeping = bool(self.recorders.ids())

    def _check_recorded(self) -> None:
        """Apply the recorders' latest answer and ask again every record_check_s (services/sim/unrecorded.py)."""
        u = self.unrecorded
        if u is None:
            return
        self._watch_recorders()
        replayed = u.settle(self._republish, self._republish_event)
        if replayed:
            self.counters["replays"] += replayed
            logger.info(
                "sim worker %s: published %d batches/events again for a recorder that lacked them",
                self.cfg.ident,
                replayed,
            )
        self.counters["unretained"] = u.dropped
        now = time.monotonic()
        if self._keeping and now >= self._next_check:
            self._next_check = now + self.cfg.record_check_s
            u.ask(self.session, self.cfg.run, CHECK_TIMEOUT_S)

    def _republish(self, seq: int, payload: bytes) -> None:
        """A copy for the recorders goes the way of any batch: to a live encoder (which encodes it again;
        the actors answer it again), or to nobody in state mode."""
        route = keys.NO_ROUTE
        if self.cfg.obs_mode != "state":
            route = pick_encoder(self.cfg.worker_index, self.encoders.ids(), [], self.health) or keys.NO_ROUTE
        self._publisher(route).put(payload)

    def _publisher(self, route: str) -> zenoh.Publisher:
        """The publisher of this worker's observation batches routed to ``route``."""
        return self.node.publisher(keys.obs(self.cfg.run, self.cfg.ident, route))

    def _publish_event(self, payload: bytes) -> None:
        self.node.put(keys.episode(self.cfg.run, self.cfg.ident), payload)

    def _republish_event(self, _key: tuple[int, str], payload: bytes) -> None:
        self._publish_event(payload)

    def settle_recorded(self, deadline: float) -> None:
        """After the last batch: check and publish again until every copy is confirmed on disk or
        ``deadline`` (the drain barrier that follows then says what is missing)."""
        u = self.unrecorded
        while u is not None and len(u) and time.monotonic() < deadline and not self.stop.is_set():
            if self.recorders is not None and self.recorders.ids():
                u.ask(self.session, self.cfg.run, CHECK_TIMEOUT_S)
            u.wait(min(CHECK_TIMEOUT_S + drain.REPLY_SLACK_S, max(deadline - time.monotonic(), 0.0)))
            replayed = u.settle(self._republish, self._republish_event)
            self.counters["replays"] += replayed
            if len(u) and not replayed:
                self.stop.wait(min(self.cfg.record_check_s, 0.2))
        if u is not None and len(u):
            logger.warning(
                "sim worker %s: %d batches/events still not confirmed on disk by every recorder", self.cfg.ident, len(u)
            )

    def _wait_s(self) -> float:
        """How long the loop may sleep on the mailbox: until the earliest resend, bounded while waiting."""
        if any(p.route is None for p in self.pending.values()):
            return 0.02 if self.encoders.ids() else POLL_WHILE_WAITING_S  # 0.02: waiting on a confirmation
        soonest = min(p.sent_at for p in self.pending.values()) + self.deadline_s()
        graces = [p.driver_grace_until for p in self.pending.values() if p.driver_grace_until is not None]
        soonest = min([soonest, *graces])
        bound = POLL_WHILE_WAITING_S if self.cfg.waits_for_emb or not self._driver_seen else 1.0
        return min(max(soonest - time.monotonic(), 0.0), bound)

    # ------------------------------------------------------------------ logging
    def _count(self, counter: str, fmt: str, *args: Any) -> None:
        """Count an event; log the first few and then every power of two (hot-loop messages). Stale
        replies are expected after a re-publish (both copies get answered), so they log at debug level."""
        self.counters[counter] += 1
        n = self.counters[counter]
        level = logging.DEBUG if counter.startswith("stale") else logging.WARNING
        if n <= 3 or (n & (n - 1)) == 0:
            logger.log(level, fmt + " [%s #%d]", *args, counter, n)

    def _say_once(self, what: str, fmt: str, *args: Any) -> None:
        if what not in self._said:
            self._said.add(what)
            logger.info(fmt, *args)


def _counted(topic: str) -> str:
    """The counter family of a reply topic: the expert's mixed-in actions count as actions."""
    return "act" if topic == "mix" else topic


def _describe(cfg: SimConfig) -> str:
    mine = cfg.my_episodes()
    if mine is None:
        return f"{cfg.worker_index}, {cfg.worker_index + cfg.num_workers}, ... (until stopped)"
    return f"{len(mine)} of {cfg.episodes} (worker {cfg.worker_index} of {cfg.num_workers})"
