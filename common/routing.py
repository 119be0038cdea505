"""Which encoder replica a batch goes to: one rule shared by sim workers and every stand-in producer."""

from __future__ import annotations


def pick_encoder(worker_index: int, live: list[str], tried: list[str]) -> str | None:
    """The encoder a batch goes to: the stable choice first, then the next live ids not yet tried, then
    the stable choice again (every one was tried).

    The stable choice is by worker index, so W workers spread evenly over E encoders (a hash of the worker
    id sent all of sim0..sim3 to the same one of two replicas)."""
    if not live:
        return None
    live = sorted(live)
    start = worker_index % len(live)
    ring = live[start:] + live[:start]
    for ident in ring:
        if ident not in tried:
            return ident
    return ring[(len(tried)) % len(ring)]
