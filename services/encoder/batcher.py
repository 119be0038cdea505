"""Dynamic batching: a batch closes at ``max_batch`` images or ``max_wait_s`` after its first request.

Requests are never split (one obs batch is one request). A request that would overflow the batch is held
for the next one, so a batch exceeds ``max_batch`` only when a single request does. When requests are
already waiting (the encoder is behind), they are taken even after the deadline, up to ``max_batch``: the
deadline bounds how long a batch waits for more work, not how much queued work it may take.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

IDLE_POLL_S = 0.1
"""How often an idle batcher wakes to look at the stop event."""


@dataclass
class Request:
    """One unit of work: ``size`` images, arrived at ``t_arrival_ns`` (time.time_ns)."""

    item: Any
    size: int
    t_arrival_ns: int
    prepared: Any = None
    """What the puller already made of the item for the model (the encoder's preprocessed images), if anything."""


Pull = Callable[[float], "Request | None"]
"""Returns the next request, waiting at most the given seconds (0: only what is already there)."""


class DynamicBatcher:
    def __init__(self, max_batch: int, max_wait_s: float, clock_ns: Callable[[], int] = time.time_ns) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if max_wait_s < 0:
            raise ValueError(f"max_wait_s must be >= 0, got {max_wait_s}")
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self._clock_ns = clock_ns
        self._held: Request | None = None

    def next_batch(self, pull: Pull, stop: threading.Event) -> list[Request]:
        """The next batch; empty only when ``stop`` was set while nothing was waiting."""
        first = self._held
        self._held = None
        while first is None:
            if stop.is_set():
                return []
            first = pull(IDLE_POLL_S)
        batch, images = [first], first.size
        deadline_ns = first.t_arrival_ns + int(self.max_wait_s * 1e9)
        while images < self.max_batch:
            left_s = (deadline_ns - self._clock_ns()) / 1e9
            nxt = pull(max(0.0, left_s))
            if nxt is None:
                if left_s <= 0 or stop.is_set():
                    break
                continue
            if images + nxt.size > self.max_batch:
                self._held = nxt
                break
            batch.append(nxt)
            images += nxt.size
        return batch

    def held(self) -> Request | None:
        """The request carried over to the next batch, if any (for draining at shutdown)."""
        return self._held
