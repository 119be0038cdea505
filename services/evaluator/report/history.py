"""Behaviour-cloning training histories: the loss CSV a student's checkpoint keeps, and the epoch it kept."""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

from vlnav.services.evaluator.report.checks import ReportInputError


def read_bc_history(path: Path) -> dict[str, list[float | None]]:
    """Read a BC training history CSV with columns epoch, train_loss, val_loss, lr.

    Empty cells (e.g. val_loss without a validation split) become None. Raises ReportInputError for a
    missing file, missing columns, no rows or an unparseable value (naming the line).
    """
    path = Path(path)
    if not path.is_file():
        raise ReportInputError(f"BC history CSV {path} does not exist")
    cols = ("epoch", "train_loss", "val_loss", "lr")
    out: dict[str, list[float | None]] = {c: [] for c in cols}
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in cols if c not in (reader.fieldnames or [])]
        if missing:
            raise ReportInputError(f"BC history CSV {path}: missing column(s) {missing}; has {reader.fieldnames}")
        for line, row in enumerate(reader, start=2):
            for c in cols:
                cell = (row[c] or "").strip()
                if cell == "" and c != "epoch":
                    out[c].append(None)
                    continue
                try:
                    v = float(cell)
                except ValueError:
                    raise ReportInputError(
                        f"BC history CSV {path}, line {line}: {c}={cell!r} is not a number"
                    ) from None
                out[c].append(v if math.isfinite(v) else None)
    if not out["epoch"]:
        raise ReportInputError(f"BC history CSV {path} has no rows")
    if all(v is None for v in out["train_loss"]):
        raise ReportInputError(f"BC history CSV {path}: train_loss is empty in every row")
    return out


def best_epoch(history: Mapping[str, Sequence[float | None]]) -> int:
    """Index of the epoch whose weights training kept: the lowest validation loss, else the last epoch
    (services/learner/train.py keeps the same)."""
    val = history["val_loss"]
    finite = [(v, i) for i, v in enumerate(val) if v is not None]
    return min(finite)[1] if finite else len(val) - 1
