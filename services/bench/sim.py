"""`vlnav bench sim`: env steps/s with rendering and state-only, and a sim worker over zenoh against the same
stepping loop in one process, in the same run.

* env rows: the bare VecEnv loop (observe, step, reset finished envs), steps per wall second and per CPU
  second of this process (= per core: the loop is single-threaded; MuJoCo renders on llvmpipe threads,
  whose time counts too).
* worker rows: ``SimWorker`` (the code the service runs: observe, build and encode the ObsBatch, apply
  actions, episode events) with the scripted constant actor called in-process, against the same worker
  run by ``run_sim`` over a real zenoh session with the scripted actor in another process; with
  ``splits`` 1 and 2 (double buffering).
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np

from vlnav.common.closing import Closing
from vlnav.services.bench import procs, suite
from vlnav.services.bench.config import SimBench

if TYPE_CHECKING:
    from vlnav.services.sim import SimConfig

logger = logging.getLogger(__name__)


def run(cfg: SimBench) -> dict[str, Any]:
    """Every figure of the sim benchmark; the headline ratio is pixels mode over zenoh / in-process, in env
    steps per CPU second of the worker process (the wall-clock ratio is reported beside it).

    Baseline and service runs alternate for ``rounds`` rounds and each figure is the median, so that load
    from other processes on a shared machine hits both alike. The double-buffering rows use an actor
    that answers ``latency_ms`` after each batch arrived (a remote policy's latency).
    """
    from vlnav.common.task import get_profile

    envs, seconds, image_px, rounds = cfg.num_envs, cfg.seconds, cfg.image_px, cfg.rounds
    latency_ms, state_envs = cfg.latency_ms, cfg.state_envs
    task = get_profile("paper", image_size_px=image_px)
    rows: list[dict[str, Any]] = [env_loop(task, envs, mode, seconds) for mode in ("state", "pixels")]

    def over_zenoh(
        actor: ActorProcess, mode: str, n: int = envs, splits: tuple[int, ...] = (1, 2)
    ) -> dict[str, Callable[[], dict[str, Any]]]:
        return {f"s{sp}": partial(worker_over_zenoh, n, mode, image_px, seconds, sp, actor) for sp in splits}

    with ActorProcess() as actor:
        for mode in ("state", "pixels"):
            m = _rounds(
                rounds, base=partial(worker_in_process, envs, mode, image_px, seconds), **over_zenoh(actor, mode)
            )
            rows += [m["base"], _against(m["s1"], m["base"]), _against(m["s2"], m["base"])]
        # State-only batches are cheap, so the fixed cost of a round trip weighs on them: a bigger batch
        # shows how far it amortises.
        if state_envs != envs:
            m = _rounds(
                rounds,
                base=partial(worker_in_process, state_envs, "state", image_px, seconds),
                **over_zenoh(actor, "state", state_envs, (1,)),
            )
            rows += [m["base"], _against(m["s1"], m["base"])]
    with ActorProcess(latency_ms) as slow_actor:
        m = _rounds(rounds, **over_zenoh(slow_actor, "pixels"))
        rows += [m["s1"], m["s2"]]
    by = {
        (r["what"], r["obs_mode"], r.get("splits", 1), r.get("actor_latency_ms", 0.0)): r
        for r in rows
        if r["envs"] == envs
    }
    zenoh_rows = {k: r for k, r in by.items() if k[0] == "worker over zenoh"}
    pixels_ratio = zenoh_rows[("worker over zenoh", "pixels", 1, 0.0)]["vs_in_process"]
    # Per CPU second, not per wall second: on a shared, oversubscribed machine the scheduler hands a
    # multi-process setup more CPU than a single loop, which makes wall-clock ratios read above 1. On an
    # idle machine with a core for the actor the two agree.
    pixels_cpu_ratio = zenoh_rows[("worker over zenoh", "pixels", 1, 0.0)]["cpu_vs_in_process"]
    lat1 = zenoh_rows[("worker over zenoh", "pixels", 1, latency_ms)]["env_steps_per_s"]
    lat2 = zenoh_rows[("worker over zenoh", "pixels", 2, latency_ms)]["env_steps_per_s"]
    notes = [
        f"state over zenoh / in-process (wall clock): splits 1 {zenoh_rows[('worker over zenoh', 'state', 1, 0.0)]['vs_in_process']:.3f}, "
        f"splits 2 {zenoh_rows[('worker over zenoh', 'state', 2, 0.0)]['vs_in_process']:.3f}",
        f"pixels over zenoh / in-process (wall clock): splits 1 {pixels_ratio:.3f}, "
        f"splits 2 {zenoh_rows[('worker over zenoh', 'pixels', 2, 0.0)]['vs_in_process']:.3f}",
        "CPU per env step, in-process / over zenoh (1.0 = no overhead): "
        + ", ".join(
            f"{m} splits {sp} {zenoh_rows[('worker over zenoh', m, sp, 0.0)]['cpu_vs_in_process']:.3f}"
            for m in ("state", "pixels")
            for sp in (1, 2)
        ),
        *[
            f"state with {r['envs']} envs over zenoh / in-process: {r['vs_in_process']:.3f} (wall), "
            f"{r['cpu_vs_in_process']:.3f} (CPU)"
            for r in rows
            if r["envs"] != envs and r["what"] == "worker over zenoh"
        ],
        f"double buffering with a {latency_ms:g} ms actor: splits 2 / splits 1 = {lat2 / lat1:.3f} "
        f"({lat2:.1f} vs {lat1:.1f} env steps/s)",
    ]
    return {
        "name": "sim",
        "envs": envs,
        "seconds": seconds,
        "image_px": image_px,
        "rounds": rounds,
        "rows": rows,
        "notes": notes,
        "double_buffering_gain": lat2 / lat1,
        "wall_ratio_pixels": pixels_ratio,
        "ratio": {
            "value": pixels_cpu_ratio,
            "of": f"zenoh sim worker, {image_px}px, splits 1 (env steps per CPU second of the worker)",
            "against": "the same worker loop in-process (env steps per CPU second)",
        },
    }


def _rounds(rounds: int, **measures: Callable[[], dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Each measurement once per round, in turn (drift on a shared machine hits them alike); the median
    row of each."""
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in measures}
    for _ in range(rounds):
        for name, measure in measures.items():
            runs[name].append(measure())
    return {name: _median(rows) for name, rows in runs.items()}


def _against(row: dict[str, Any], base: dict[str, Any]) -> dict[str, Any]:
    """``row`` with its speed and CPU cost per env step relative to the in-process ``base``."""
    row["vs_in_process"] = row["env_steps_per_s"] / base["env_steps_per_s"]
    row["cpu_vs_in_process"] = base["cpu_us_per_env_step"] / row["cpu_us_per_env_step"]
    return row


def _median(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The row with the median env_steps_per_s (lower median for an even count), with the spread."""
    ordered = sorted(rows, key=lambda r: r["env_steps_per_s"])
    row = dict(ordered[(len(ordered) - 1) // 2])
    row["runs"] = len(rows)
    row["spread"] = f"{ordered[0]['env_steps_per_s']:.4g}-{ordered[-1]['env_steps_per_s']:.4g}"
    return row


# ---------------------------------------------------------------------- bare env loop
def env_loop(task: Any, envs: int, mode: str, seconds: float) -> dict[str, Any]:
    from vlnav.common.env import VecEnv

    actions = np.tile([0.8, 1.0], (envs, 1))
    episode = envs
    with VecEnv(task, envs, obs_mode=mode) as env:
        for i in range(envs):
            env.reset(i, 0, i)
        env.observe()

        def step() -> int:
            nonlocal episode
            result = env.step(actions)
            for i in np.flatnonzero(result.done):
                env.reset(int(i), 0, episode)
                episode += 1
            env.observe()
            return envs

        t = suite.timed(step, seconds)
    return {
        "what": "env loop",
        "obs_mode": mode,
        "envs": envs,
        "env_steps_per_s": t.per_s,
        "env_steps_per_cpu_s": t.units / max(t.cpu_s, 1e-9),
        "steps": t.units,
    }


# ---------------------------------------------------------------------- worker in one process
def _cfg(envs: int, mode: str, image_px: int, splits: int = 1, run: str = "bench", worker_id: str = "") -> SimConfig:
    from vlnav.services.sim import SimConfig

    return SimConfig(
        run=run,
        worker_id=worker_id,
        num_envs=envs,
        obs_mode=mode,
        wait_emb=False,
        splits=splits,
        episodes=0,
        task_overrides=(("image_size_px", image_px),),
        stats_every_s=3600.0,
    )


def worker_in_process(envs: int, mode: str, image_px: int, seconds: float) -> dict[str, Any]:
    from vlnav.services.sim import ActorConfig, SimWorker, act_for

    actor = ActorConfig(run="bench", policy="constant", constant_action=(0.8, 1.0))
    worker = SimWorker(_cfg(envs, mode, image_px))

    def step() -> int:
        pending = worker.next_batch(0)
        assert pending is not None  # episodes=0: every env stays active
        pending.actions = worker.check_actions(pending, act_for(actor, pending.batch))
        worker.apply(pending)
        return len(pending.batch.env_ids)

    try:
        worker.start()
        t = suite.timed(step, seconds)
    finally:
        worker.close()
    return {
        "what": "worker in-process",
        "obs_mode": mode,
        "envs": envs,
        "splits": 1,
        "env_steps_per_s": t.per_s,
        "cpu_us_per_env_step": 1e6 * t.cpu_s / max(t.units, 1),
        "steps": t.units,
    }


# ---------------------------------------------------------------------- worker over zenoh
def _actor_process(hub: str, run: str, latency_ms: float) -> None:
    from vlnav.common import bus
    from vlnav.services.sim import ActorConfig, run_actor

    stop = bus.install_signal_handlers()  # as `vlnav scripted-actor` does (also the GIL switch interval)
    run_actor(
        ActorConfig(run=run, policy="constant", constant_action=(0.8, 1.0), ident="bench", latency_ms=latency_ms),
        bus.embedded_config(hub, listen_hub=True),
        stop,
    )


class ActorProcess(Closing):
    """The scripted constant actor in a spawned process that listens on a loopback hub; worker runs of
    several rounds connect to it (one start-up for all of them)."""

    def __init__(self, latency_ms: float = 0.0) -> None:
        from vlnav.common import bus

        self.latency_ms = latency_ms
        self.hub = bus.free_tcp_endpoint()
        self.run = f"bench{os.getpid()}l{int(latency_ms)}"
        self.rounds = 0
        self._proc = procs.start(_actor_process, self.hub, self.run, latency_ms)

    def close(self) -> None:
        procs.end(self._proc)


def worker_over_zenoh(
    envs: int, mode: str, image_px: int, seconds: float, splits: int, actor: ActorProcess
) -> dict[str, Any]:
    """``run_sim`` driven by ``actor`` in another process; steady-state env steps/s and CPU per step."""
    from vlnav.common import bus
    from vlnav.services.sim import SimWorker, run_sim

    actor.rounds += 1
    cfg = _cfg(envs, mode, image_px, splits, run=actor.run, worker_id=f"w{actor.rounds}")
    worker = SimWorker(cfg)
    stop = threading.Event()
    cpu: dict[str, float] = {}

    def stop_after_steady_seconds() -> None:
        # Time from the first applied batch: leaves out connecting and the driver's first answer.
        while not worker.counters["env_steps"] and not stop.wait(0.01):
            pass
        cpu["t0"], cpu["steps0"] = time.process_time(), worker.counters["env_steps"]
        stop.wait(seconds)
        cpu["t1"], cpu["steps1"] = time.process_time(), worker.counters["env_steps"]
        stop.set()

    timer = threading.Thread(target=stop_after_steady_seconds, daemon=True)
    timer.start()
    # `vlnav sim` runs with this switch interval (bus.install_signal_handlers): zenoh's callback threads
    # would otherwise wait up to 5 ms for the GIL of a busy loop.
    switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    try:
        stats = run_sim(cfg, bus.embedded_config(actor.hub), stop, worker=worker)
    finally:
        sys.setswitchinterval(switch)
        stop.set()
    timer.join(5)
    steps = cpu.get("steps1", 0) - cpu.get("steps0", 0)
    cpu_us = 1e6 * (cpu["t1"] - cpu["t0"]) / steps if steps > 0 else float("nan")
    return {
        "what": "worker over zenoh",
        "obs_mode": mode,
        "envs": envs,
        "splits": splits,
        "env_steps_per_s": stats["steady_env_steps_per_s"],
        "cpu_us_per_env_step": cpu_us,
        "steps": stats.get("env_steps", 0),
        "resends": stats.get("resends", 0),
        "actor_latency_ms": actor.latency_ms,
    }
