"""What a figure was measured on: the host, its CPUs, Python, torch and the GPU torch sees."""

from __future__ import annotations

import contextlib
import os
import platform
import time
from typing import Any


def machine() -> dict[str, Any]:
    """Host, CPU count, Python, platform, date, and torch's version and GPU when torch is installed."""
    info: dict[str, Any] = {
        "host": platform.node(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    with contextlib.suppress(ImportError):
        import torch

        info["torch"] = torch.__version__
        if torch.cuda.is_available():
            info["gpu"] = torch.cuda.get_device_name(0)
    return info


def describe(info: dict[str, Any] | None = None) -> str:
    """One line for a report: ``host (N CPUs, GPU)``."""
    info = info or machine()
    gpu = f", {info['gpu']}" if info.get("gpu") else ""
    return f"{info['host']} ({info['cpus']} CPUs{gpu})"
