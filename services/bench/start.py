"""`vlnav bench start`: how long a whole `vlnav` process takes to answer (interpreter start, imports, the
command index, the answer, exit), against `python -c "import typer, zenoh"`, the least any typer command on
the bus pays, in the same run (issue 32: `vlnav --help` at most 1.5 times it).

The commands run one after another in turn, repeat after repeat, so that the drift of a shared machine falls
on the baseline and on each command alike; each figure is the median (and the min) of its runs, and each
ratio is a command's median (min) over the baseline's. `vlnav status` is asked with nothing up: it connects
to a loopback port that nobody listens on, and must say so.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from vlnav.common import bus
from vlnav.services.bench.config import StartBench

BASELINE = "python -c 'import typer, zenoh'"
HELP = "vlnav --help"
BUS_ENV = ("VLNAV_MODE", "VLNAV_LISTEN", "VLNAV_CONNECT", "VLNAV_ZENOH_CONFIG", "VLNAV_MULTICAST")
"""Left out of the children's environment: `vlnav status` must find no bus whatever the caller's shell says."""


def vlnav_command() -> list[str]:
    """`vlnav` as a user runs it: the console script of this interpreter's environment, else the module."""
    script = Path(sys.executable).with_name("vlnav")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "vlnav.services"]


def commands(nobody: str) -> dict[str, list[str]]:
    """Label -> argv of each timed process; ``nobody`` is an endpoint nothing listens on."""
    vlnav = vlnav_command()
    return {
        BASELINE: [sys.executable, "-c", "import typer, zenoh"],
        HELP: [*vlnav, "--help"],
        "vlnav status --help": [*vlnav, "status", "--help"],
        "vlnav status (no bus)": [*vlnav, "status", "--connect", nobody],
    }


def run_once(argv: list[str], env: dict[str, str]) -> tuple[float, str]:
    """Wall seconds of one process from its start to its exit, and its output; a failure raises."""
    t0 = time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=120)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {done.returncode}: {(done.stderr or done.stdout).strip()[:300]}")
    return wall, done.stdout


def summarize(samples: dict[str, list[float]], goal: float) -> dict[str, Any]:
    """The result from each command's run times (seconds; the baseline under BASELINE): rows of median and min
    with their ratios to the baseline's, and the ratio of `vlnav --help` checked against ``goal``."""
    base = samples[BASELINE]
    base_median, base_min = statistics.median(base), min(base)
    rows: list[dict[str, Any]] = []
    for label, times in samples.items():
        median = statistics.median(times)
        rows.append(
            {
                "command": label,
                "runs": len(times),
                "median_ms": median * 1e3,
                "min_ms": min(times) * 1e3,
                "ratio_median": median / base_median,
                "ratio_min": min(times) / base_min,
            }
        )
    help_row = next(r for r in rows if r["command"] == HELP)
    value = help_row["ratio_median"]
    return {
        "name": "start",
        "rows": rows,
        "ratio": {
            "value": value,
            "of": f"{HELP} median",
            "against": f"{BASELINE} median",
            "min": help_row["ratio_min"],
            "goal": goal,
            "met": value <= goal,
        },
    }


def run(cfg: StartBench) -> dict[str, Any]:
    env = {k: v for k, v in os.environ.items() if k not in BUS_ENV}
    argvs = commands(bus.free_tcp_endpoint())
    outputs = {label: run_once(argv, env)[1] for label, argv in argvs.items()}  # untimed: caches warm, index built
    samples: dict[str, list[float]] = {label: [] for label in argvs}
    for _ in range(cfg.repeats):
        for label, argv in argvs.items():
            samples[label].append(run_once(argv, env)[0])
    result = summarize(samples, cfg.goal)
    ratio = result["ratio"]
    status_line = outputs["vlnav status (no bus)"].strip().splitlines()
    result["notes"] = [
        f"{HELP}: {ratio['value']:.2f}x the baseline (medians; mins {ratio['min']:.2f}x), goal at most "
        f"{cfg.goal:g}x: {'met' if ratio['met'] else 'NOT met'}",
        f"vlnav status with no bus says: {status_line[0] if status_line else '(nothing)'}",
        f"vlnav is {' '.join(vlnav_command())}",
    ]
    if os.environ.get("PYTHONDONTWRITEBYTECODE"):
        result["notes"].append(
            "PYTHONDONTWRITEBYTECODE is set: vlnav's own modules are compiled again at every start (the "
            "baseline's libraries have their bytecode from the install)"
        )
    result["commands"] = {label: argv for label, argv in argvs.items()}
    return result
