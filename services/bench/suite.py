"""The benchmark suite: every `vlnav bench <name>` also registers a quick entry that `vlnav bench` runs.

A benchmark returns a plain dict: ``{"name", "rows": [{...}], "ratio": {"value", "of", "against"}, ...}``.
Each figure it reports is a ratio against a baseline measured in the same run.
"""

from __future__ import annotations

import json
import platform
import os
import time
from pathlib import Path
from typing import Any, Callable

SUITE: dict[str, Callable[[], dict[str, Any]]] = {}
"""name -> function running that benchmark with the suite's default (short) settings."""


def register(name: str, fn: Callable[[], dict[str, Any]]) -> None:
    SUITE[name] = fn


def machine() -> dict[str, Any]:
    """What the figures were measured on."""
    info: dict[str, Any] = {"host": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version(),
                            "platform": platform.platform(), "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    try:
        import torch

        info["torch"] = torch.__version__
        if torch.cuda.is_available():
            info["gpu"] = torch.cuda.get_device_name(0)
    except ImportError:
        pass
    return info


def table(rows: list[dict[str, Any]], columns: list[str] | None = None) -> str:
    """A Markdown table of rows (dicts); floats shown with 4 significant digits."""
    if not rows:
        return "(no rows)"
    columns = columns or list(dict.fromkeys(k for r in rows for k in r))

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def write_json(result: dict[str, Any], path: str | Path | None) -> None:
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"machine": machine(), **result}, indent=2, default=str))


def percentiles(samples_s: list[float]) -> dict[str, float]:
    """p50/p99/mean in microseconds of a list of durations in seconds."""
    import numpy as np

    a = np.asarray(samples_s) * 1e6
    return {"p50_us": float(np.percentile(a, 50)), "p99_us": float(np.percentile(a, 99)), "mean_us": float(a.mean()),
            "n": int(a.size)}
