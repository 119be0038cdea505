"""`vlnav bench sim`: env steps/s with rendering and state-only, and a sim worker over zenoh against the same
stepping loop in one process, in the same run.

* env rows: the bare VecEnv loop (observe, step, reset finished envs), steps per wall second and per CPU
  second of this process (= per core: the loop is single-threaded; MuJoCo renders on llvmpipe threads,
  whose time counts too).
* worker rows: ``SimWorker`` (the code the service runs: observe, build and encode the ObsBatch, apply
  actions, episode events) with the scripted constant actor called in-process, against the same worker
  run by ``service.run`` over a real zenoh session with the scripted actor in another process; with
  ``splits`` 1 and 2 (double buffering).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import sys
import threading
import time
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)


def run(envs: int = 8, seconds: float = 5.0, image_px: int = 256, rounds: int = 2,
        latency_ms: float = 30.0) -> dict[str, Any]:
    """Every figure of the sim benchmark; the headline ratio is pixels mode over zenoh / in-process.

    Baseline and service runs alternate for ``rounds`` rounds and each figure is the median, so that load
    from other processes on a shared machine hits both alike. The double-buffering rows use an actor
    that answers ``latency_ms`` after each batch arrived (a remote policy's latency).
    """
    from common.task import get_profile

    task = get_profile("paper", image_size_px=image_px)
    rows: list[dict[str, Any]] = []
    for mode in ("state", "pixels"):
        rows.append(env_loop(task, envs, mode, seconds))
    for mode in ("state", "pixels"):
        runs: dict[str, list[dict[str, Any]]] = {}
        for _ in range(rounds):
            runs.setdefault("base", []).append(worker_in_process(envs, mode, image_px, seconds))
            for splits in (1, 2):
                runs.setdefault(f"s{splits}", []).append(worker_over_zenoh(envs, mode, image_px, seconds, splits))
        base = _median(runs["base"])
        rows.append(base)
        for splits in (1, 2):
            row = _median(runs[f"s{splits}"])
            row["vs_in_process"] = row["env_steps_per_s"] / base["env_steps_per_s"]
            rows.append(row)
    for splits in (1, 2):
        row = _median([worker_over_zenoh(envs, "pixels", image_px, seconds, splits, latency_ms)
                       for _ in range(rounds)])
        rows.append(row)
    by = {(r["what"], r["obs_mode"], r.get("splits", 1), r.get("actor_latency_ms", 0.0)): r for r in rows}
    zenoh_rows = {k: r for k, r in by.items() if k[0] == "worker over zenoh"}
    pixels_ratio = zenoh_rows[("worker over zenoh", "pixels", 1, 0.0)]["vs_in_process"]
    lat1 = zenoh_rows[("worker over zenoh", "pixels", 1, latency_ms)]["env_steps_per_s"]
    lat2 = zenoh_rows[("worker over zenoh", "pixels", 2, latency_ms)]["env_steps_per_s"]
    notes = [
        f"state over zenoh / in-process: splits 1 {zenoh_rows[('worker over zenoh', 'state', 1, 0.0)]['vs_in_process']:.3f}, "
        f"splits 2 {zenoh_rows[('worker over zenoh', 'state', 2, 0.0)]['vs_in_process']:.3f}",
        f"pixels over zenoh / in-process: splits 1 {pixels_ratio:.3f}, "
        f"splits 2 {zenoh_rows[('worker over zenoh', 'pixels', 2, 0.0)]['vs_in_process']:.3f}",
        f"double buffering with a {latency_ms:g} ms actor: splits 2 / splits 1 = {lat2 / lat1:.3f} "
        f"({lat2:.1f} vs {lat1:.1f} env steps/s)",
    ]
    return {
        "name": "sim", "envs": envs, "seconds": seconds, "image_px": image_px, "rounds": rounds, "rows": rows,
        "notes": notes, "double_buffering_gain": lat2 / lat1,
        "ratio": {"value": pixels_ratio, "of": f"zenoh sim worker, {image_px}px, splits 1 (env steps/s)",
                  "against": "the same worker loop in-process"},
    }


def _median(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The row with the median env_steps_per_s (lower median for an even count), with the spread."""
    ordered = sorted(rows, key=lambda r: r["env_steps_per_s"])
    row = dict(ordered[(len(ordered) - 1) // 2])
    row["runs"] = len(rows)
    row["spread"] = f"{ordered[0]['env_steps_per_s']:.4g}-{ordered[-1]['env_steps_per_s']:.4g}"
    return row


# ---------------------------------------------------------------------- bare env loop
def env_loop(task: Any, envs: int, mode: str, seconds: float) -> dict[str, Any]:
    from services.sim.env import VecEnv

    actions = np.tile([0.8, 1.0], (envs, 1))
    episode = envs
    with VecEnv(task, envs, obs_mode=mode) as env:
        for i in range(envs):
            env.reset(i, 0, i)
        env.observe()
        steps, wall0, cpu0 = 0, time.perf_counter(), time.process_time()
        while time.perf_counter() - wall0 < seconds:
            result = env.step(actions)
            for i in np.flatnonzero(result.done):
                env.reset(int(i), 0, episode)
                episode += 1
            env.observe()
            steps += envs
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    return {"what": "env loop", "obs_mode": mode, "envs": envs, "env_steps_per_s": steps / wall,
            "env_steps_per_cpu_s": steps / max(cpu, 1e-9), "steps": steps}


# ---------------------------------------------------------------------- worker in one process
def _cfg(envs: int, mode: str, image_px: int, splits: int = 1, run: str = "bench"):
    from services.sim.config import SimConfig

    return SimConfig(run=run, num_envs=envs, obs_mode=mode, wait_emb=False, splits=splits, episodes=0,
                     task_overrides=(("image_size_px", image_px),), stats_every_s=3600.0)


def worker_in_process(envs: int, mode: str, image_px: int, seconds: float) -> dict[str, Any]:
    from services.sim.scripted_actor import ActorConfig, act_for
    from services.sim.worker import SimWorker

    actor = ActorConfig(run="bench", policy="constant", constant_action=(0.8, 1.0))
    worker = SimWorker(_cfg(envs, mode, image_px))
    try:
        worker.start()
        steps, wall0 = 0, time.perf_counter()
        while time.perf_counter() - wall0 < seconds:
            pending = worker.next_batch(0)
            pending.actions = worker.check_actions(pending, act_for(actor, pending.batch))
            worker.apply(pending)
            steps += len(pending.batch.env_ids)
        wall = time.perf_counter() - wall0
    finally:
        worker.close()
    return {"what": "worker in-process", "obs_mode": mode, "envs": envs, "splits": 1, "env_steps_per_s": steps / wall,
            "steps": steps}


# ---------------------------------------------------------------------- worker over zenoh
def _actor_process(hub: str, run: str, latency_ms: float) -> None:
    from common import bus
    from services.sim.scripted_actor import ActorConfig, run_actor

    stop = bus.install_signal_handlers()  # as `vlnav scripted-actor` does (also the GIL switch interval)
    run_actor(ActorConfig(run=run, policy="constant", constant_action=(0.8, 1.0), ident="bench",
                          latency_ms=latency_ms), bus.embedded_config(hub), stop)


def worker_over_zenoh(envs: int, mode: str, image_px: int, seconds: float, splits: int,
                      latency_ms: float = 0.0) -> dict[str, Any]:
    """``service.run`` with the scripted actor in a spawned process; steady-state env steps/s."""
    from common import bus
    from services.sim import service
    from services.sim.worker import SimWorker

    run_name = f"bench{os.getpid()}{mode}{splits}"
    cfg = _cfg(envs, mode, image_px, splits, run=run_name)
    hub = bus.free_tcp_endpoint()
    actor = mp.get_context("spawn").Process(target=_actor_process, args=(hub, run_name, latency_ms), daemon=True)
    actor.start()
    worker = SimWorker(cfg)
    stop = threading.Event()

    def stop_after_steady_seconds() -> None:
        # Time from the first applied batch: leaves out the actor's start-up (imports, session).
        while not worker.counters["env_steps"] and not stop.wait(0.05):
            pass
        stop.wait(seconds)
        stop.set()

    timer = threading.Thread(target=stop_after_steady_seconds, daemon=True)
    timer.start()
    # `vlnav sim` runs with this switch interval (bus.install_signal_handlers): zenoh's callback threads
    # would otherwise wait up to 5 ms for the GIL of a busy loop.
    switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    try:
        stats = service.run(cfg, bus.embedded_config(hub, listen_hub=True), stop, worker=worker)
    finally:
        sys.setswitchinterval(switch)
        stop.set()
        actor.terminate()
        actor.join(10)
    timer.join(1)
    return {"what": "worker over zenoh", "obs_mode": mode, "envs": envs, "splits": splits,
            "env_steps_per_s": stats["steady_env_steps_per_s"], "steps": stats.get("env_steps", 0),
            "resends": stats.get("resends", 0), "actor_latency_ms": latency_ms}
