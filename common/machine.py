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


COMPUTED_ON = "computed on"
"""The report's settings key (and report.json meta key) of :func:`compute_identity`."""
ONEDNN_ISA_ENV = "ONEDNN_MAX_CPU_ISA"
CPU_CAPABILITY_ENV = "ATEN_CPU_CAPABILITY"


def compute_identity(threads: int | None = None) -> dict[str, Any]:
    """What decides the last bits of a CPU result besides the inputs: the kernels torch dispatches to (its CPU
    capability, which ``ATEN_CPU_CAPABILITY`` can lower), the oneDNN ISA limit, the torch build and the
    threads per process. Two runs give equal fingerprints only where these are equal too, so every run
    fingerprint is stated beside them. ``threads``: the threads of the processes that computed the results
    (default: this process's)."""
    import torch

    return {
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cpu_capability_env": os.environ.get(CPU_CAPABILITY_ENV) or None,
        "onednn_max_cpu_isa": os.environ.get(ONEDNN_ISA_ENV) or None,
        "torch": torch.__version__,
        "torch_git": (torch.version.git_version or "")[:12] or None,
        "threads": int(threads if threads is not None else torch.get_num_threads()),
    }


def describe_identity(ident: dict[str, Any]) -> str:
    """One line of :func:`compute_identity`: ``AVX2 (ATEN_CPU_CAPABILITY=avx2), oneDNN ISA unlimited, torch
    2.13.0+cpu, 1 thread``."""
    cap = str(ident.get("cpu_capability", "?"))
    if ident.get("cpu_capability_env"):
        cap += f" ({CPU_CAPABILITY_ENV}={ident['cpu_capability_env']})"
    isa = (
        f"{ONEDNN_ISA_ENV}={ident['onednn_max_cpu_isa']}" if ident.get("onednn_max_cpu_isa") else "oneDNN ISA unlimited"
    )
    threads = ident.get("threads", "?")
    return f"{cap}, {isa}, torch {ident.get('torch', '?')}, {threads} thread{'s' * (threads != 1)} per process"
