"""Fingerprints (sha256) of what a run produced: demonstration sets, checkpoint weights, episode outcomes.

Two runs repeat bit for bit when their fingerprints match; a report prints them short (the first 12 hex
digits) so that two reports can be compared by eye, and keeps the whole digest in its JSON.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

SHORT = 12
"""Hex digits a report prints (48 bits: a chance collision between two runs is out of the question)."""

RECORD_FIELDS = ("seed", "episode", "target", "outcome", "steps", "return")
"""What an episode record contributes to its policy's fingerprint: its identity and its result (the
start pose follows from (seed, episode); wall-clock fields would differ between identical runs)."""


def of_arrays(*arrays: np.ndarray) -> str:
    """sha256 over each array's dtype, shape and bytes (C order), in the order given."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def of_file(path: str | Path) -> str:
    """sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def of_records(records: Iterable[Mapping[str, Any]]) -> str:
    """sha256 of a policy's per-episode results (RECORD_FIELDS), sorted by (seed, episode)."""
    rows = sorted(
        ([r[k] for k in RECORD_FIELDS] for r in records),
        key=lambda row: (int(row[0]), int(row[1])),
    )
    # repr of a float is exact (shortest round-trip), so equal bits give equal text and vice versa.
    return hashlib.sha256(json.dumps(rows, separators=(",", ":")).encode()).hexdigest()


def short(digest: str) -> str:
    """The printed form of a digest."""
    return digest[:SHORT]


def of_json(obj: Any) -> str:
    """sha256 of a JSON value in canonical form (sorted keys): e.g. a table of fingerprints, so that two
    runs can be compared by one digest."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
