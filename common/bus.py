"""The one way vlnav opens zenoh sessions, declares publishers and subscribers, and shuts down.

Settings come, in rising priority, from defaults, ``VLNAV_*`` environment variables, an optional JSON5 zenoh
config file, and CLI options (:func:`bus_options` in services/cli.py builds them). Multicast scouting is off
unless asked for (it costs ~0.5 s per open and fails in containers); shared memory stays on.

Listening is loopback-only unless an endpoint is named: zenoh's own defaults listen on every interface
(``tcp/[::]:0`` for a peer, ``tcp/[::]:7447`` for a router), which put every service of a default run on the
network without authentication. Here a peer listens on ``tcp/127.0.0.1:0``, a router on
``tcp/127.0.0.1:7447``, a client nowhere, unless ``listen`` or the config file names endpoints; the file's
mode holds unless ``mode`` is given.

Sessions are context managers that always close, after undeclaring callbacks first: an unclosed session with
Python callbacks hangs the interpreter at exit (notes/zenoh.md, gotcha 1).

The settings (:class:`BusConfig`, the zenoh config file, endpoints) live in vlnav.common.bus_config, liveliness
and identity (who is live, info replies, refusing a duplicate) in vlnav.common.bus_presence; this module opens
sessions, publishes, subscribes and shuts down, and is where every caller imports all of them from.
"""

from __future__ import annotations

import atexit
import contextlib
import gc
import logging
import os
import queue
import signal
import socket
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import zenoh

from vlnav.common.bus_config import (
    DEFAULT_LISTEN,
    MODES,
    BusConfig,
    FileSettings,
    embedded_config,
    endpoint_host,
    free_tcp_endpoint,
    is_loopback_endpoint,
    read_config_file,
)
from vlnav.common.bus_presence import (
    DuplicateService,
    LivenessWatch,
    alive,
    ask_info_async,
    describe_service,
    json_default,
    live_keys,
    query_info,
    refuse_duplicate,
    service_identity,
)
from vlnav.common.closing import Closing

__all__ = [
    "DEFAULT_LISTEN",
    "MODES",
    "MSGPACK",
    "BusConfig",
    "DuplicateService",
    "FileSettings",
    "Inbox",
    "LivenessWatch",
    "Received",
    "alive",
    "ask_info_async",
    "declare_publisher",
    "describe_service",
    "embedded_config",
    "endpoint_host",
    "explain_refusal",
    "free_tcp_endpoint",
    "install_signal_handlers",
    "is_loopback_endpoint",
    "json_default",
    "live_keys",
    "open_session",
    "probe_endpoint",
    "put",
    "query_info",
    "read_config_file",
    "refuse_duplicate",
    "service_identity",
    "stop_event",
]

log = logging.getLogger(__name__)


@contextlib.contextmanager
def open_session(cfg: BusConfig, alone_ok: bool = False) -> Iterator[zenoh.Session]:
    """Open a zenoh session and always close it; errors at open name the endpoints tried.

    ``alone_ok``: finding nobody at the endpoints is an answer, not a problem (a command asking whether
    services run): a peer waits for a link up to ALONE_WAIT_S, without the warning.

    A client retries for ``cfg.connect_timeout_s`` (zenoh fails a client's open at once when no router answers,
    and in a cluster services may start before their router).
    """
    deadline = time.monotonic() + (cfg.connect_timeout_s if cfg.mode == "client" else 0.0)
    said = False
    pause = RETRY_FIRST_S
    while True:
        try:
            session = zenoh.open(cfg.to_zenoh())
            break
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline or _stop.is_set():
                raise ConnectionError(f"cannot open a zenoh {cfg.mode} session: {explain_refusal(cfg, exc)}") from None
            if not said:
                log.info(
                    "no router at %s yet; retrying for up to %.0f s", ", ".join(cfg.connect), cfg.connect_timeout_s
                )
                said = True
            # Backing off: a router that refuses this client (TLS, credentials) logs every try.
            time.sleep(min(pause, max(0.0, deadline - time.monotonic())))
            pause = min(2 * pause, RETRY_MAX_S)
    if cfg.mode == "peer" and cfg.connect_endpoints():
        wait = ALONE_WAIT_S if alone_ok else PEER_CONNECT_WAIT_S
        _wait_connected(session, min(cfg.connect_timeout_s, wait), warn=not alone_ok)
    try:
        yield session
    finally:
        began = time.monotonic()
        session.close()
        # What follows this line in a service's log is the interpreter's exit, which must be short (the clean
        # exit of install_signal_handlers; tests/foundation/test_clean_exit.py measures from this line).
        log.info("zenoh session closed in %.0f ms", 1000 * (time.monotonic() - began))


RETRY_FIRST_S, RETRY_MAX_S = 0.25, 2.0
"""A client's pause before its second try to open, doubled after each, up to the second figure."""

ALONE_WAIT_S = 1.0
"""How long a peer that may well be alone (open_session's ``alone_ok``) waits for its first link."""

PEER_CONNECT_WAIT_S = 5.0
"""How long a peer's open waits for its first link: zenoh returns a peer's session before it has connected."""

MESH_SETTLE_S = 0.3
"""A peer's links count as settled once none has been added for this long."""


def _wait_connected(session: zenoh.Session, timeout_s: float, warn: bool = True) -> bool:
    """Wait until the session has a link, then until the links gossip brings stop growing: what a service
    checks or declares right after open (a duplicate id, its token, a status query) must reach the others.

    Measured (zenoh 1.10, tests/foundation/test_peer_mesh.py): a peer's liveliness get is answered by the peers it is
    linked to, not by the router they share, so a get sent as soon as the router link is up saw none of the
    other peers' tokens in 16 of 30 tries, and a duplicate encoder started (CI, under load)."""
    deadline = time.monotonic() + timeout_s

    def links() -> frozenset[str]:
        return frozenset(str(z) for z in (*session.info.peers_zid(), *session.info.routers_zid()))

    seen = links()
    while not seen:
        if time.monotonic() >= deadline:
            if warn:
                log.warning("no peer or router connected after %.0f s; carrying on", timeout_s)
            return False
        time.sleep(0.01)
        seen = links()
    changed = time.monotonic()
    while time.monotonic() - changed < MESH_SETTLE_S and time.monotonic() < deadline:
        time.sleep(0.02)
        now = links()
        if now != seen:
            seen, changed = now, time.monotonic()
    return True


def explain_refusal(cfg: BusConfig, exc: Exception) -> str:
    """One line on why ``zenoh.open`` failed. Zenoh's error only says "Unable to connect to any of [...]" (its
    reasons go to its own log, on stdout, when that is on), so each endpoint is probed here the way zenoh
    dials it: name resolution, TCP, the TLS handshake with the config's CA and certificate; what is left after
    a good handshake is the session itself, where a router refuses missing or wrong credentials."""
    endpoints = cfg.connect_endpoints()
    if not endpoints:
        return f"listen={list(cfg.listen_endpoints())}: {str(exc).split(' at /', 1)[0]}"
    reasons = [probe_endpoint(ep, cfg.file) for ep in endpoints]
    return "; ".join(reasons)


def probe_endpoint(endpoint: str, sec: FileSettings, timeout_s: float = 2.0) -> str:
    """Why a session to ``endpoint`` fails, as far as a probe from here can tell (see explain_refusal)."""
    import ssl

    proto, host, port_text = endpoint_host(endpoint)
    if proto not in ("tcp", "tls") or not port_text.isdigit():
        return f"{endpoint}: unreachable (not probed: {proto}/ endpoints)"
    port = int(port_text)
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except socket.gaierror:
        return f"{endpoint}: unknown host {host!r}"
    except ConnectionRefusedError:
        return f"{endpoint}: unreachable: nothing listens there (connection refused)"
    except TimeoutError:
        return f"{endpoint}: unreachable: no answer within {timeout_s:.0f} s"
    except OSError as e:
        return f"{endpoint}: unreachable: {e.strerror or e}"
    auth_hint = (
        f"authentication refused: the router does not accept user {sec.user!r} with this password"
        if sec.user
        else "authentication refused: the router demands a user and password and this config presents none"
    )
    with contextlib.closing(sock):
        if proto == "tcp":
            if _speaks_tls(sock, host):
                return (
                    f"{endpoint}: the router speaks TLS there: connect to tls/{host}:{port} with a CA (--zenoh-config)"
                )
            return f"{endpoint}: reached, but the session was refused: {auth_hint}"
        ctx = ssl.create_default_context(cafile=sec.ca or None)
        ctx.check_hostname = sec.verify_name
        try:
            if sec.cert:
                ctx.load_cert_chain(sec.cert, sec.key or None)
            with ctx.wrap_socket(sock, server_hostname=host) as tls:
                tls.settimeout(0.5)
                try:
                    # TLS 1.3 reports a refused client certificate after the handshake, on the first read.
                    tls.recv(1)
                except TimeoutError:
                    pass
        except ssl.SSLCertVerificationError as e:
            return f"{endpoint}: TLS refused: the router's certificate does not verify ({e.verify_message})" + (
                f" against CA {sec.ca}" if sec.ca else " (no CA configured: give the cluster's CA in --zenoh-config)"
            )
        except ssl.SSLError as e:
            if "CERTIFICATE_REQUIRED" in str(e).upper() or "certificate required" in str(e):
                return f"{endpoint}: TLS refused: the router demands a client certificate (mutual TLS)"
            if sec.cert and any(a in str(e).upper() for a in _CLIENT_CERT_ALERTS):
                # The router sends this alert after checking the client's certificate, not its own.
                return (
                    f"{endpoint}: TLS refused: the router does not accept this client's certificate {sec.cert} "
                    f"(mutual TLS; {e.reason or e}): it must be signed by the CA the router trusts"
                )
            return f"{endpoint}: TLS refused: {e.reason or e}"
        except OSError as e:
            return f"{endpoint}: TLS handshake broke off: {e}"
        return f"{endpoint}: TLS is fine, but the session was refused: {auth_hint}"


_CLIENT_CERT_ALERTS = ("DECRYPT_ERROR", "BAD_CERTIFICATE", "UNKNOWN_CA", "CERTIFICATE_UNKNOWN", "BAD_SIGNATURE")
"""TLS alerts a router sends when the client's certificate does not verify (rustls: DecryptError for a
certificate of another CA, seen with zenoh 1.10)."""


def _speaks_tls(sock: socket.socket, host: str) -> bool:
    import ssl

    ctx = ssl.create_default_context()
    ctx.check_hostname = False
    ctx.verify_mode = ssl.CERT_NONE
    try:
        with ctx.wrap_socket(sock, server_hostname=host, do_handshake_on_connect=True):
            return True
    except (ssl.SSLError, OSError):
        return False


# --- shutdown ------------------------------------------------------------------------------------

_stop = threading.Event()
_exit_hook = False


def _exit_without_collecting() -> None:
    """Put every object still alive out of the garbage collector's sight, as the process's last atexit work.

    After the atexit handlers, Python's teardown runs full collections over every object left, to free memory
    the OS takes back an instant later anyway. In a process that has imported torch that was most of its exit
    (docs/performance.md, "Exit"): 0.4 s of CPU in the student (190,000 objects), 0.8 s in the PPO expert
    (330,000), 0.7 s in `learner serve`, 70 % of it in the collector; on a loaded 2-core CI host a stopped
    child took longer than the 5 s it is given and was SIGKILLed. Frozen, the objects cost no collection, and
    the teardown that matters still runs: every atexit handler (those registered before this one run after
    it, logging's flush among them), the flush of the standard streams, and the freeing of every object its
    reference count frees (a file flushed, a zenoh handle dropped). What no longer happens is the collection
    of reference cycles still alive at exit, whose finalisers Python never promises to run at exit; vlnav
    closes its files, recordings and sessions explicitly, and none of that waits for the collector."""
    gc.freeze()


def stop_event() -> threading.Event:
    """The process-wide shutdown event that SIGTERM and SIGINT set."""
    return _stop


def install_signal_handlers() -> threading.Event:
    """First SIGTERM/SIGINT sets the stop event (services finish their step and close); a second one exits.
    Also makes the process's exit short once its work is done (:func:`_exit_without_collecting`).

    Only callable from the main thread; elsewhere it just returns the event.
    """
    if threading.current_thread() is not threading.main_thread():
        return _stop
    global _exit_hook
    if not _exit_hook:
        atexit.register(_exit_without_collecting)
        _exit_hook = True

    def handler(signum: int, _frame: Any) -> None:
        if _stop.is_set():
            log.warning("second %s: exiting now", signal.Signals(signum).name)
            os._exit(128 + signum)
        log.info("%s received: stopping", signal.Signals(signum).name)
        _stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    # Zenoh callbacks run on their own threads; a busy main thread would otherwise hold the GIL for 5 ms.
    sys.setswitchinterval(0.0005)
    return _stop


# --- publishing and subscribing ------------------------------------------------------------------

MSGPACK = zenoh.Encoding("application/msgpack")


def declare_publisher(session: zenoh.Session, key: str, must_arrive: bool = True) -> zenoh.Publisher:
    """Publishers of data that must arrive block under congestion (zenoh's default is to drop)."""
    cc = zenoh.CongestionControl.BLOCK if must_arrive else zenoh.CongestionControl.DROP
    return session.declare_publisher(key, encoding=MSGPACK, congestion_control=cc, express=True)


def put(session: zenoh.Session, key: str, payload: bytes) -> None:
    """One-off must-arrive put (for rare messages like episode events on changing keys)."""
    session.put(key, payload, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK, express=True)


@dataclass
class Received:
    key: str
    payload: bytes
    t_ns: int


class Inbox(Closing):
    """A callback subscriber that hands samples to the consuming thread through a queue.

    ``maxsize=0`` is unbounded (small control messages). With a bound, ``overflow="block"`` makes a full queue
    hold zenoh's delivery thread, so BLOCK publishers slow down (backpressure, nothing lost);
    ``overflow="drop_oldest"`` keeps the newest samples for streams where old data does harm. Either way the
    session is never wedged at close: a blocked callback gives up once the inbox is closed.
    """

    def __init__(
        self, session: zenoh.Session, key: str | tuple[str, ...], maxsize: int = 0, overflow: str = "block"
    ) -> None:
        """``key``: one key expression, or several merged into this one queue (``Received.key`` tells which),
        so one thread can wait on them all."""
        if overflow not in ("block", "drop_oldest"):
            raise ValueError(f"overflow must be block|drop_oldest, got {overflow!r}")
        self.keys = (key,) if isinstance(key, str) else tuple(key)
        self.key = self.keys[0]
        self._q: queue.Queue[Received] = queue.Queue(maxsize)
        self._overflow = overflow
        self._closed = threading.Event()
        self.received = 0
        self.dropped = 0
        self._subs = [session.declare_subscriber(k, self._on_sample) for k in self.keys]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        item = Received(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
        while not self._closed.is_set():
            try:
                if self._overflow == "drop_oldest":
                    self._q.put_nowait(item)
                else:
                    self._q.put(item, timeout=0.1)  # wake now and then to notice close()
                break
            except queue.Full:
                if self._overflow == "drop_oldest":
                    with contextlib.suppress(queue.Empty):
                        self._q.get_nowait()
                        self.dropped += 1
        self.received += 1

    def get(self, timeout: float | None = None) -> Received | None:
        """Next sample, or None after ``timeout`` seconds."""
        try:
            return self._q.get(timeout=timeout)
        except queue.Empty:
            return None

    def get_nowait(self) -> Received | None:
        try:
            return self._q.get_nowait()
        except queue.Empty:
            return None

    def qsize(self) -> int:
        return self._q.qsize()

    def close(self) -> None:
        self._closed.set()
        for sub in self._subs:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()
