"""Counters of one encoder replica, read by `vlnav status` through its node's info queryable (common/node.py)."""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

import numpy as np

RECENT = 2048
"""Samples kept for the percentiles (the most recent ones)."""


class EncoderStats:
    """Thread-safe: the service loop records, zenoh's query thread snapshots."""

    def __init__(self, static: dict[str, Any], live: Callable[[], dict[str, Any]] | None = None) -> None:
        self._lock = threading.Lock()
        self._static = dict(static)
        self._live = live
        self.batch_sizes: Counter[int] = Counter()
        """Images per model call -> number of calls."""
        self.obs_per_call: Counter[int] = Counter()
        self.encoded_images = 0
        self.encoded_batches = 0
        """Obs batches answered with an EmbBatch."""
        self.malformed = 0
        self.last_malformed = ""
        self.loop_s: dict[str, float] = {}
        self.encode_s_total = 0.0
        """Seconds spent in model calls (with encoded_images: the model's own images/s inside the service)."""
        self._queue_ms: deque[float] = deque(maxlen=RECENT)
        self._encode_ms: deque[float] = deque(maxlen=RECENT)
        self._t_start = time.monotonic()
        self._t_first_encode: float | None = None

    def record_call(self, images: int, obs_batches: int, queue_ms: list[float], encode_ms: float) -> None:
        with self._lock:
            now = time.monotonic()
            if self._t_first_encode is None:
                self._t_first_encode = now - encode_ms / 1e3
            self.batch_sizes[images] += 1
            self.obs_per_call[obs_batches] += 1
            self.encoded_images += images
            self.encoded_batches += obs_batches
            self._queue_ms.extend(queue_ms)
            self._encode_ms.append(encode_ms)
            self.encode_s_total += encode_ms / 1e3

    def record_loop(self, stage: str, seconds: float) -> None:
        """Time the loop spent outside model calls: "forming" (waiting for and forming a batch, idle time
        included), "answering" (building and publishing EmbBatch)."""
        with self._lock:
            self.loop_s[stage] = self.loop_s.get(stage, 0.0) + seconds

    def record_malformed(self, reason: str) -> int:
        with self._lock:
            self.malformed += 1
            self.last_malformed = reason[:300]
            return self.malformed

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            busy_s = time.monotonic() - self._t_first_encode if self._t_first_encode is not None else 0.0
            return {
                **self._static,
                "encoded_images": self.encoded_images,
                "encoded_batches": self.encoded_batches,
                "model_calls": sum(self.batch_sizes.values()),
                "encode_s_total": self.encode_s_total,
                "loop_s": dict(self.loop_s),
                "malformed": self.malformed,
                "last_malformed": self.last_malformed,
                "batch_size_hist": {str(k): v for k, v in sorted(self.batch_sizes.items())},
                "obs_per_call_hist": {str(k): v for k, v in sorted(self.obs_per_call.items())},
                "queue_ms": _percentiles(self._queue_ms),
                "encode_ms": _percentiles(self._encode_ms),
                "images_per_s_since_first": self.encoded_images / busy_s if busy_s > 0 else 0.0,
                "uptime_s": time.monotonic() - self._t_start,
                **(self._live() if self._live is not None else {}),
            }


def _percentiles(samples: deque[float]) -> dict[str, float]:
    if not samples:
        return {"n": 0}
    a = np.fromiter(samples, dtype=np.float64)
    return {
        "p50": float(np.percentile(a, 50)),
        "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "n": int(a.size),
    }
