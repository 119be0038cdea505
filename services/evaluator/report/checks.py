"""What the report writers accept: the error they raise, the checks on meta and on JSON, and JSON out."""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from vlnav.common.errors import UserError
from vlnav.common.vocab import respelled

#: meta keys write_report requires, with the type each must have and how the settings table names it.
META_FIELDS: dict[str, tuple[type, str]] = {
    "model": (str, "encoder model id"),
    "is_tiny": (bool, "tiny random-weight encoder"),
    "profile": (str, "task profile"),
    "prompt_style": (str, "prompt style"),
    "seed": (int, "evaluation seed"),
    "train_episodes": (int, "training episodes (demonstrations)"),
    "eval_episodes": (int, "evaluation episodes per policy"),
    "vlnav_version": (str, "vlnav version"),
    "date": (str, "date"),
    "machine": (str, "machine"),
}


OLD_META_KEYS = {"encoder_model": "model"}
"""Old report.json meta key -> the one written now (common/vocab.py: one spelling per concept)."""


def upgrade_meta(meta: Mapping[str, Any]) -> dict[str, Any]:
    """A report.json ``meta`` read back, its old keys (``OLD_META_KEYS``: written before vlnav spelt each
    concept once) renamed to the ones written now; the one place that reads them."""
    return respelled(meta, OLD_META_KEYS)


class ReportInputError(UserError):
    """Input to a report writer is malformed (meta, results, CSV, probe result); the message says what."""


def check_meta(meta: Any) -> dict[str, Any]:
    """meta as a dict, once it holds every key of META_FIELDS with its type (episode counts >= 0)."""
    if not isinstance(meta, Mapping):
        raise ReportInputError(f"meta must be a dict, got {type(meta).__name__}")
    missing = [k for k in META_FIELDS if k not in meta]
    if missing:
        raise ReportInputError(f"meta is missing key(s) {missing}; required: {list(META_FIELDS)}")
    for key, (typ, _) in META_FIELDS.items():
        v = meta[key]
        bad = not isinstance(v, typ) or (typ is int and isinstance(v, bool))
        if bad:
            raise ReportInputError(f"meta[{key!r}] must be {typ.__name__}, got {v!r}")
    for key in ("train_episodes", "eval_episodes"):
        if meta[key] < 0:
            raise ReportInputError(f"meta[{key!r}] must be >= 0, got {meta[key]!r}")
    return dict(meta)


def check_json(obj: Any, what: str) -> None:
    """Refuse what report.json could not hold (NaN included, which strict JSON readers reject)."""
    try:
        json.dumps(obj, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ReportInputError(f"{what} must be JSON-serialisable (no NaN): {e}") from e


def finite(v: Any) -> bool:
    """A real number other than a bool, NaN or an infinity."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(float(v))


def write_json(path: Path, obj: Any) -> Path:
    """Write obj as indented strict JSON (the form check_json allows) and return path."""
    path.write_text(json.dumps(obj, indent=2, allow_nan=False) + "\n")
    return path
