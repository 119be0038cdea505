"""The benchmark suite: which module measures each benchmark, the short settings `vlnav bench` runs them
with, and what every benchmark shares (timing loops, percentiles, neighbour ratios, tables, JSON).

A benchmark module exposes ``run(cfg) -> dict`` and may expose ``render(result) -> str`` (default
:func:`render`). Its result is a plain dict: ``{"name", "rows": [{...}], "ratio": {"value", "of",
"against"}, "notes": [...], ...}``; each figure it reports is a ratio against a baseline measured in the
same run.
"""

from __future__ import annotations

import importlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

from vlnav.common.machine import machine as machine  # re-exported: the benchmarks write it as suite.machine()
from vlnav.services.bench.config import (
    DaggerBench,
    EncoderBench,
    ExpertBench,
    LearnerBench,
    PipelineBench,
    RecordBench,
    RoutingBench,
    SimBench,
    StartBench,
    TransportBench,
)

MODULES: dict[type, str] = {
    SimBench: "vlnav.services.bench.sim",
    ExpertBench: "vlnav.services.bench.expert",
    EncoderBench: "vlnav.services.bench.encoder",
    RecordBench: "vlnav.services.bench.recorder",
    LearnerBench: "vlnav.services.bench.learner",
    TransportBench: "vlnav.services.bench.transport",
    PipelineBench: "vlnav.services.bench.pipeline",
    RoutingBench: "vlnav.services.bench.routing",
    DaggerBench: "vlnav.services.bench.dagger",
    StartBench: "vlnav.services.bench.start",
}
"""Config class -> the module that measures it."""


def module(cfg: Any) -> ModuleType:
    """The module measuring ``cfg``'s benchmark (imported on use: torch and MuJoCo load only then)."""
    return importlib.import_module(MODULES[type(cfg)])


def measure(cfg: Any) -> dict[str, Any]:
    return module(cfg).run(cfg)


# --- measuring -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Timed:
    """What a timed loop did: units of work (env steps, images), calls, wall and CPU seconds of this process."""

    units: int
    calls: int
    wall_s: float
    cpu_s: float

    @property
    def per_s(self) -> float:
        return self.units / self.wall_s

    @property
    def per_cpu_s(self) -> float:
        return self.units / self.cpu_s if self.cpu_s > 0 else 0.0


def timed(step: Callable[[], int], seconds: float, min_calls: int = 1) -> Timed:
    """Call ``step`` (it returns the units of work it did) until ``seconds`` have passed and it ran at least
    ``min_calls`` times."""
    units = calls = 0
    wall0, cpu0 = time.perf_counter(), time.process_time()
    while True:
        units += step()
        calls += 1
        wall = time.perf_counter() - wall0
        if wall >= seconds and calls >= min_calls:
            return Timed(units, calls, wall, time.process_time() - cpu0)


def durations(fn: Callable[[], Any], n: int) -> list[float]:
    """Seconds of each of ``n`` calls of ``fn``, after one untimed call (allocations, caches)."""
    fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def observe(
    task: Any, envs: int, mode: str, count: int = 1, each: Callable[[int, Any], Any] = lambda _k, o: o, seed: int = 0
) -> list[Any]:
    """``each(k, observation)`` of ``count`` successive observations of ``envs`` envs of ``task`` (episodes
    0 .. envs-1, seeded random actions between observations). ``each`` runs while the envs are open: an
    observation's arrays may be reused by the next one."""
    import numpy as np

    from vlnav.common.env import VecEnv

    rng = np.random.default_rng(seed)
    out = []
    with VecEnv(task, envs, obs_mode=mode) as env:
        for i in range(envs):
            env.reset(i, 0, i)
        for k in range(count):
            if k:
                env.step(rng.uniform(-1, 1, (envs, 2)))
            out.append(each(k, env.observe()))
    return out


def percentiles(samples_s: list[float]) -> dict[str, float]:
    """p50/p99/mean in microseconds of a list of durations in seconds."""
    import numpy as np

    a = np.asarray(samples_s) * 1e6
    return {
        "p50_us": float(np.percentile(a, 50)),
        "p99_us": float(np.percentile(a, 99)),
        "mean_us": float(a.mean()),
        "n": int(a.size),
    }


def around(baselines: list[float], i: int) -> float:
    """The baseline of measurement i taken between baselines i and i + 1: their mean (the speed of a shared
    machine drifts by more than most effects measured, and neighbours in time share the drift)."""
    return (baselines[i] + baselines[i + 1]) / 2


def load_average() -> list[float]:
    """1-, 5- and 15-minute load averages (empty where the OS has none)."""
    try:
        return list(os.getloadavg())
    except OSError:
        return []


# --- reporting -------------------------------------------------------------------------------------------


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


def ratio_line(ratio: dict[str, Any], bold: bool = False) -> str:
    """``ratio: 0.940 = <of> / <against>``, with the per-round ratios where there are several."""
    value = f"{ratio.get('value', float('nan')):.3f}"
    line = f"ratio: {f'**{value}**' if bold else value} = {ratio.get('of', '?')} / {ratio.get('against', '?')}"
    if len(ratio.get("rounds", ())) > 1:
        line += "; per round " + ", ".join(f"{r:.3f}" for r in ratio["rounds"])
    return line


def render(result: dict[str, Any]) -> str:
    """The terminal view of a result: its rows as one table, the ratio, the notes."""
    return "\n".join([table(result.get("rows", [])), ratio_line(result.get("ratio", {})), *result.get("notes", [])])


def render_result(cfg: Any, result: dict[str, Any]) -> str:
    return getattr(module(cfg), "render", render)(result)


def write_json(result: dict[str, Any], path: str | Path | None) -> None:
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"machine": machine(), **result}, indent=2, default=str))


def section(name: str, result: dict[str, Any]) -> str:
    """One benchmark's part of the suite's Markdown."""
    return f"## {name}\n\n{table(result.get('rows', []))}\n\n{ratio_line(result.get('ratio', {}), bold=True)}\n"
