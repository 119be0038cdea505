"""Liveliness and identity on the bus: who is live in a run, a service's info reply, refusing a duplicate.

Imported through :mod:`vlnav.common.bus`, the bus's public face.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from vlnav.common import __version__
from vlnav.common.closing import Closing
from vlnav.common.errors import UserError

# The bus's log lines keep the one logger name they had before the module was split.
log = logging.getLogger("vlnav.common.bus")


def service_identity(service: str, ident: str, run: str) -> dict[str, Any]:
    return {
        "service": service,
        "id": ident,
        "run": run,
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "version": __version__,
    }


class DuplicateService(UserError):
    """A live service of the same kind and id is already in the run."""


def describe_service(session: zenoh.Session, run: str, service: str, ident: str, timeout_s: float = 1.0) -> str:
    """ "pid P on host H, up since T" from a service's info reply, or why there is none."""
    from vlnav.common import keys

    for reply in session.get(keys.info(run, service, ident), timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            info = json.loads(reply.ok.payload.to_string())
            return f"pid {info['pid']} on host {info['host']}, up since {info['started']}"
        except (ValueError, KeyError, TypeError):
            return "its info reply is unreadable (a foreign process?)"
    return "its info query does not answer (a hung process, or a foreign token)"


def refuse_duplicate(
    session: zenoh.Session, run: str, service: str, ident: str, timeout_s: float = 5.0, what: str = ""
) -> None:
    """Raise DuplicateService if a liveliness token of ``service``/``ident`` is live in ``run``: a second
    encoder enc0 would encode every batch routed to enc0 again, a second student answer every batch twice.

    Two services started within the same moment can both pass (each checks before the other's token exists).
    The get ends as soon as the router has answered; the long timeout only matters on a loaded machine, where
    1 s once ran out before the answer came and a duplicate encoder started (CI, load ~2 per core)."""
    from vlnav.common import keys

    if not live_keys(session, keys.alive(run, service, ident), timeout_s):
        return
    raise DuplicateService(
        f"a {service} with id {ident!r} is already live in run {run!r} "
        f"({describe_service(session, run, service, ident)}){what}: give this one another --id, or stop that one"
    )


def json_default(o: Any) -> Any:
    """``json.dumps``' default for what info replies carry: arrays as lists, anything else as text."""
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)


def alive(
    session: zenoh.Session, run: str = "*", service: str = "*", timeout_s: float = 1.0
) -> list[tuple[str, str, str]]:
    """(run, service, id) of every live token matching; the liveliness set, not a cached view."""
    from vlnav.common import keys

    found = []
    for key in live_keys(session, keys.alive_all(run, service), timeout_s):
        r, _, rest = keys.parse(key)
        if len(rest) == 2:
            found.append((r, rest[0], rest[1]))
    return sorted(set(found))


def live_keys(session: zenoh.Session, key_expr: str, timeout_s: float = 1.0) -> set[str]:
    """Keys of the live liveliness tokens matching ``key_expr``: a liveliness get, and where it finds none, a
    subscriber with history and a second get beside it.

    Measured (zenoh 1.10.2, a 2-core AMD EPYC, tests/foundation/test_peer_mesh.py): right after a peer's open a
    liveliness get came back empty at once for 5 of 10 fresh peers, although the session already held the
    other peer's token: a history subscriber declared at the same moment had it within 0.3 ms, every time, and
    a get made after that subscriber answered 15 of 15. The subscriber only comes second: declared before every
    get, it made `vlnav status` miss rows of a router's clients (tests/sim/test_routing_health.py, 3 of 4)."""
    found = {str(r.ok.key_expr) for r in session.liveliness().get(key_expr, timeout=timeout_s) if r.ok is not None}
    if found:
        return found
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                found.add(str(sample.key_expr))
            else:
                found.discard(str(sample.key_expr))

    subscriber = session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
    try:
        for reply in session.liveliness().get(key_expr, timeout=timeout_s):
            if reply.ok is not None:
                with lock:
                    found.add(str(reply.ok.key_expr))
    finally:
        subscriber.undeclare()
    with lock:
        return set(found)


def query_info(session: zenoh.Session, run: str = "*", timeout_s: float = 1.0) -> list[dict[str, Any]]:
    """The info replies of ``run`` that are JSON objects (others are logged and skipped)."""
    from vlnav.common import keys

    out = []
    for reply in session.get(keys.info_all(run), timeout=timeout_s):
        if reply.ok is not None:
            try:
                body = json.loads(reply.ok.payload.to_string())
            except ValueError:
                body = None
            if isinstance(body, dict):
                out.append(body)
            else:  # a foreign process can answer anything on an info key: skipped, never a crash downstream
                log.warning("unreadable info reply from %s", reply.ok.key_expr)
    return out


def ask_info_async(
    session: zenoh.Session, run: str, service: str, ident: str, on_answer: Callable[[], None], timeout_s: float = 1.0
) -> threading.Thread:
    """Ask one service's info queryable on a thread of its own; ``on_answer()`` runs if it answers in time.
    A liveliness token alone proves nothing: a hung process or a foreign one can hold it."""
    from vlnav.common import keys

    def ask() -> None:
        with contextlib.suppress(zenoh.ZError):
            for reply in session.get(keys.info(run, service, ident), timeout=timeout_s):
                if reply.ok is not None:
                    on_answer()
                    return

    thread = threading.Thread(target=ask, name=f"info-{service}-{ident}", daemon=True)
    thread.start()
    return thread


class LivenessWatch(Closing):
    """Keeps the live ids of one service kind current from liveliness PUT/DELETE events."""

    def __init__(self, session: zenoh.Session, run: str, service: str) -> None:
        from vlnav.common import keys

        self._lock = threading.Lock()
        self._ids: set[str] = set()
        self.changed = threading.Event()
        self._sub = session.liveliness().declare_subscriber(keys.alive_all(run, service), self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        ident = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._ids.add(ident)
            else:
                self._ids.discard(ident)
        self.changed.set()

    def ids(self) -> list[str]:
        with self._lock:
            return sorted(self._ids)

    def wait_for(
        self, predicate: Callable[[list[str]], bool], timeout_s: float, stop: threading.Event | None = None
    ) -> bool:
        deadline = time.monotonic() + timeout_s
        while not predicate(self.ids()):
            left = deadline - time.monotonic()
            if left <= 0 or (stop is not None and stop.is_set()):
                return False
            self.changed.wait(min(left, 0.1))
            self.changed.clear()
        return True

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()
