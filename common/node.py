"""The node runtime every service and actor runs on: one session, its presence, its inboxes and publishers,
its counters, rate-limited logging, one stop event, and the actor loop (written once here).

A service opens a ``Node``, declares its inboxes, then ``announce()``s itself (so a peer that sees the
liveliness token can rely on being heard), and loops until ``node.stop`` is set; leaving the ``with`` block
closes everything it declared, in reverse order.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

import zenoh

from vlnav.common import bus, keys
from vlnav.common.closing import Closing
from vlnav.common.messages import ActBatch, EmbBatch, Message, MessageError, ObsBatch, decode

POLL_S = 0.2
"""How often a loop with nothing to do looks at the stop event."""

_M = TypeVar("_M", bound=Message)


class Counters(Counter[str]):
    """A service's counters: every declared name is present from the start, zeros included."""

    def __init__(self, names: Iterable[str] = ()) -> None:
        super().__init__({name: 0 for name in names})

    def snapshot(self) -> dict[str, int]:
        return dict(self)


class RateLimitedLog:
    """Logs the first ``first`` occurrences of each kind of message, then every ``every``-th: a peer that
    sends one bad message per step must not flood the log, and the count still says how many there were."""

    def __init__(self, logger: logging.Logger, first: int = 10, every: int = 100) -> None:
        self.logger, self.first, self.every = logger, first, every
        self.seen: Counter[str] = Counter()

    def __call__(self, kind: str, level: int, msg: str, *args: Any) -> bool:
        """Log ``msg % args`` unless rate-limited; returns whether it was logged."""
        self.seen[kind] += 1
        n = self.seen[kind]
        if n <= self.first or n % self.every == 0:
            self.logger.log(level, msg + " (%d so far)", *args, n)
            return True
        return False


class Node(Closing):
    """One service instance on the bus: ``service`` kind, ``ident`` id, in ``run``."""

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        service: str,
        ident: str,
        *,
        stop: threading.Event | None = None,
        counters: Iterable[str] = (),
        info: Callable[[], dict[str, Any]] | None = None,
        logger: logging.Logger | None = None,
        unique: bool = True,
    ) -> None:
        """With ``unique`` (all but routers), announcing refuses while a live service of the same kind and id
        is in the run (:func:`bus.refuse_duplicate`)."""
        self.session, self.run, self.service, self.ident = session, run, service, ident
        self.stop = stop if stop is not None else threading.Event()
        self.counters = Counters(counters)
        self.log = logger or logging.getLogger(f"vlnav.{service}")
        self.limited = RateLimitedLog(self.log)
        self._info = info
        self._inboxes: list[bus.Inbox] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self.unique = unique
        self._token: zenoh.LivelinessToken | None = None
        self._queryable: zenoh.Queryable[None] | None = None

    # --- declarations -----------------------------------------------------------------------------------

    def inbox(self, key: str | tuple[str, ...], maxsize: int = 0, overflow: str = "block") -> bus.Inbox:
        """A queue of the samples on ``key`` (one key expression or several: bus.Inbox); closed with the node."""
        box = bus.Inbox(self.session, key, maxsize=maxsize, overflow=overflow)
        self._inboxes.append(box)
        return box

    def publisher(self, key: str, must_arrive: bool = True) -> zenoh.Publisher:
        """The publisher of ``key``, declared at first use and kept (one per worker, per key)."""
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publishers[key] = bus.declare_publisher(self.session, key, must_arrive=must_arrive)
        return pub

    def put(self, key: str, payload: bytes) -> None:
        self.publisher(key).put(payload)

    def stats(self) -> dict[str, Any]:
        """What ``vlnav status`` shows: the counters, then the service's own info."""
        return {**self.counters.snapshot(), **(self._info() if self._info else {})}

    def announce(self) -> Node:
        """Declare the liveliness token and the info queryable: call once the inboxes are declared.

        The token (``vlnav/<run>/alive/<service>/<id>``) disappears when the process dies, which is what
        ``vlnav status`` and failover watch; the info queryable carries what a token cannot (kind, host, pid,
        start time, version, stats). Returns the node."""
        if self._token is None:
            if self.unique:
                bus.refuse_duplicate(self.session, self.run, self.service, self.ident)
            identity = bus.service_identity(self.service, self.ident, self.run)
            info_key = keys.info(self.run, self.service, self.ident)

            def on_query(query: zenoh.Query) -> None:
                # Reply on this service's own key, not the query's (wildcard) key: get() consolidates replies
                # per key, so replies of several services on one wildcard key would collapse into one.
                query.reply(info_key, json.dumps({**identity, "stats": self.stats()}, default=bus.json_default))

            self._token = self.session.liveliness().declare_token(keys.alive(self.run, self.service, self.ident))
            self._queryable = self.session.declare_queryable(info_key, on_query)
        return self

    # --- life cycle ---------------------------------------------------------------------------------------

    def close(self) -> None:
        for declared in (self._queryable, self._token):
            if declared is not None:
                with contextlib.suppress(zenoh.ZError):
                    declared.undeclare()
        self._queryable = self._token = None
        for box in reversed(self._inboxes):
            box.close()
        self._inboxes.clear()
        for pub in self._publishers.values():
            with contextlib.suppress(zenoh.ZError):
                pub.undeclare()
        self._publishers.clear()

    def receive(
        self, box: bus.Inbox, expect: type[_M], timeout_s: float | Callable[[], float] = POLL_S
    ) -> Iterator[tuple[str, _M | None]]:
        """(key, message) of each well-formed message on ``box`` until stopped; malformed ones, and ones whose
        payload contradicts their key (run, worker, actor), are counted under ``malformed`` and logged
        (rate-limited), never returned. Yields (``""``, None) when idle.
        ``timeout_s`` may be a callable, asked before each wait."""
        while not self.stop.is_set():
            item = box.get(timeout=timeout_s() if callable(timeout_s) else timeout_s)
            if item is None:
                yield "", None
                continue
            try:
                msg = decode(item.payload, expect=expect, key=item.key)
            except MessageError as exc:
                self.counters["malformed"] += 1
                self.limited("malformed", logging.WARNING, "malformed message on %s: %s", item.key, exc)
                continue
            yield item.key, msg

    def take(self, box: bus.Inbox, expect: type[_M], timeout_s: float = POLL_S) -> _M | None:
        """The next well-formed message on ``box`` within about ``timeout_s``, or None (stopped or idle)."""
        return next(self.receive(box, expect, timeout_s=timeout_s), ("", None))[1]


@contextlib.contextmanager
def open_node(bus_cfg: bus.BusConfig, run: str, service: str, ident: str, **kwargs: Any) -> Iterator[Node]:
    """A session and a node on it, both closed on exit."""
    with bus.open_session(bus_cfg) as session, Node(session, run, service, ident, **kwargs) as node:
        yield node


# --- the actor loop ---------------------------------------------------------------------------------------

Answer = Callable[[str, Any], "ActBatch | None"]
"""answer(key, batch) -> the ActBatch to publish, or None (rejected: the answerer counted and logged why)."""


def actor_inbox(node: Node, source: str, maxsize: int = 0, overflow: str = "block") -> bus.Inbox:
    """The inbox of every batch of ``source`` ('obs' or 'emb') of the node's run."""
    key = keys.obs_all(node.run) if source == "obs" else keys.emb_all(node.run)
    return node.inbox(key, maxsize=maxsize, overflow=overflow)


def run_actor(
    node: Node,
    actor: str,
    source: str,
    answer: Answer,
    *,
    box: bus.Inbox | None = None,
    idle: Callable[[], float | None] | None = None,
) -> None:
    """Answer every batch of ``source`` ('obs' or 'emb') of the node's run on keys.act(run, actor, worker),
    until stopped. ``box`` is the inbox to read (default: ``actor_inbox(node, source)``, unbounded and
    blocking). ``idle()`` runs before each wait for a batch (policy swaps, delayed answers) and may return how
    long that wait may last at most. Counts received and answered batches."""
    expect = ObsBatch if source == "obs" else EmbBatch
    box = box if box is not None else actor_inbox(node, source)
    node.announce()

    def timeout() -> float:
        wait = idle() if idle is not None else None
        return POLL_S if wait is None else min(max(wait, 0.0), POLL_S)

    for key_, msg in node.receive(box, expect, timeout_s=timeout):
        if msg is None:
            continue
        node.counters["received"] += 1
        reply = answer(key_, msg)
        if reply is not None:
            send(node, actor, reply)


def send(node: Node, actor: str, reply: ActBatch) -> None:
    """Publish one action batch to its worker and count it."""
    # Counted first: a peer that holds the answer and then asks `vlnav status` must find it counted.
    node.counters["answered"] += 1
    node.put(keys.act(node.run, actor, reply.worker), reply.encode())
