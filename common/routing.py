"""Which encoder replica a batch goes to: one rule shared by sim workers and every stand-in producer.

A liveliness token says that a replica's session exists, not that anything behind it encodes: a hung replica,
or a foreign process that declares a token and nothing else, keeps its token. :class:`EncoderHealth` is a
worker's view of who really answers:

- *unconfirmed*: a token seen, no proof of life yet. Proof is an answer to the replica's info query (asked
  when the token appears) or an embedding it sent. A worker routes to unconfirmed replicas only while no
  confirmed one is live, and holds its first batch up to ``confirm_wait_s`` for a confirmation.
- *healthy*: confirmed and never late since.
- *demoted*: a batch routed to it missed the deadline. Workers route around it; after ``retry_after_s``
  (doubling with each further miss, up to ``max_retry_s``) it gets one batch on trial; any embedding it
  sends (a trial batch's, or a late one) makes it healthy again.

With every live replica demoted or unconfirmed the stable choice among them is used (someone must try).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass


def pick_encoder(
    worker_index: int, live: list[str], tried: list[str], health: EncoderHealth | None = None
) -> str | None:
    """The encoder a batch goes to: the stable choice first, then the next live ids not yet tried, then
    the stable choice again (every one was tried). With ``health``, among the replicas it prefers
    (:meth:`EncoderHealth.preferred`).

    The stable choice is by worker index, so W workers spread evenly over E encoders (a hash of the worker
    id sent all of sim0..sim3 to the same one of two replicas)."""
    if not live:
        return None
    live = sorted(live)
    if health is not None:
        live = health.preferred(live)
        if not live:
            return None
    start = worker_index % len(live)
    ring = live[start:] + live[:start]
    for ident in ring:
        if ident not in tried:
            chosen = ident
            break
    else:
        chosen = ring[(len(tried)) % len(ring)]
    if health is not None:
        health.routed(chosen)
    return chosen


@dataclass
class _State:
    seen_at: float
    confirmed: bool = False
    misses: int = 0
    """Consecutive missed deadlines (0: healthy)."""
    retry_at: float = 0.0
    """When a demoted replica may get a trial batch."""
    on_trial: bool = False
    """A trial batch is out: no further batch until it answers or misses."""


class EncoderHealth:
    """One worker's health view of the encoder replicas (thread-safe: info replies arrive on zenoh threads)."""

    def __init__(
        self,
        confirm_wait_s: float = 1.0,
        retry_after_s: float = 10.0,
        max_retry_s: float = 120.0,
    ) -> None:
        self.confirm_wait_s, self.retry_after_s, self.max_retry_s = confirm_wait_s, retry_after_s, max_retry_s
        self._lock = threading.Lock()
        self._states: dict[str, _State] = {}
        self.demotions = 0

    def _state(self, ident: str, now: float) -> _State:
        state = self._states.get(ident)
        if state is None:
            state = self._states[ident] = _State(seen_at=now)
        return state

    def seen(self, ident: str) -> None:
        """A token of ``ident`` appeared (again): start its record, unconfirmed."""
        with self._lock:
            self._states.setdefault(ident, _State(seen_at=time.monotonic()))

    def gone(self, ident: str) -> None:
        """Its token vanished: a replica that comes back under the same id starts unconfirmed."""
        with self._lock:
            self._states.pop(ident, None)

    def confirmed(self, ident: str) -> None:
        """Its info query answered: the process behind the token lives."""
        with self._lock:
            self._state(ident, time.monotonic()).confirmed = True

    def answered(self, ident: str) -> bool:
        """It sent an embedding: healthy again. Returns whether it had been demoted."""
        with self._lock:
            state = self._state(ident, time.monotonic())
            was_demoted = state.misses > 0
            state.confirmed, state.misses, state.on_trial = True, 0, False
            return was_demoted

    def missed(self, ident: str) -> None:
        """A batch routed to it missed the deadline: demoted, retried later (backing off)."""
        with self._lock:
            now = time.monotonic()
            state = self._state(ident, now)
            state.misses += 1
            state.on_trial = False
            state.retry_at = now + min(self.retry_after_s * 2 ** (state.misses - 1), self.max_retry_s)
            self.demotions += 1

    def routed(self, ident: str) -> None:
        with self._lock:
            state = self._states.get(ident)
            if state is not None and state.misses and time.monotonic() >= state.retry_at:
                state.on_trial = True

    def preferred(self, live: list[str]) -> list[str]:
        """The live replicas to route among, best first class only: healthy ones; else demoted ones due for a
        trial; else unconfirmed ones (but [] while one may still confirm, so the caller waits); else all."""
        now = time.monotonic()
        with self._lock:
            states = {i: self._state(i, now) for i in live}
            healthy = [i for i in live if states[i].confirmed and not states[i].misses]
            if healthy:
                due = [i for i in live if states[i].misses and not states[i].on_trial and now >= states[i].retry_at]
                return sorted(healthy + due)
            unconfirmed = [i for i in live if not states[i].confirmed and not states[i].misses]
            if unconfirmed and any(now - states[i].seen_at < self.confirm_wait_s for i in unconfirmed):
                return []
            return unconfirmed or list(live)

    def report(self) -> dict[str, str]:
        """Replicas that are not healthy, and why (for `vlnav status`)."""
        now = time.monotonic()
        out = {}
        with self._lock:
            for ident, s in sorted(self._states.items()):
                if s.misses:
                    out[ident] = f"demoted: missed {s.misses} deadline(s) in a row, " + (
                        "on trial" if s.on_trial else f"next trial in {max(s.retry_at - now, 0):.0f} s"
                    )
                elif not s.confirmed:
                    out[ident] = "unconfirmed: its info query has not answered"
        return out
