"""`vlnav bench routing`: a sim worker's throughput with a silent encoder replica beside a healthy one, against
the healthy replica alone, in neighbouring rounds of one run.

The silent replica is what the issue found slowing workers 90 times: a liveliness token `alive/encoder/enc0`
with nothing behind it (no subscriber, no info queryable), which sorts first and so is every worker-0's stable
choice. The healthy replica is the scripted echo encoder (services/sim/scripted_actor.py), so that routing,
not the model, is what is timed; the driver is the scripted constant actor. Each round runs a real
`run_sim` worker in pixels mode (waiting for its embeddings) for a fixed wall time from the
moment it is started, so whatever the worker waits at the start (a confirmation, a missed deadline) counts.
"""

from __future__ import annotations

import statistics
import threading
import time
from typing import Any

from vlnav.common import bus, keys
from vlnav.services.bench import procs, suite
from vlnav.services.bench.config import RoutingBench

SILENT, HEALTHY = "enc0", "enc1"


def _echo(hub: str, run: str) -> None:
    from vlnav.services.sim import run_echo_encoder

    stop = bus.install_signal_handlers()
    run_echo_encoder(run, HEALTHY, bus.embedded_config(hub), stop)


def _actor(hub: str, run: str) -> None:
    from vlnav.services.sim import ActorConfig, run_actor

    stop = bus.install_signal_handlers()
    run_actor(
        ActorConfig(run=run, policy="constant", constant_action=(0.8, 1.0), ident="bench"),
        bus.embedded_config(hub, listen_hub=True),
        stop,
    )


def _worker_round(cfg: RoutingBench, hub: str, run: str, ident: str) -> dict[str, Any]:
    from vlnav.services.sim import SimConfig, SimWorker, run_sim

    sim_cfg = SimConfig(
        run=run,
        worker_id=ident,
        num_envs=cfg.num_envs,
        obs_mode="pixels",
        episodes=0,
        task_overrides=(("image_size_px", cfg.image_px),),
        stats_every_s=3600.0,
    )
    worker = SimWorker(sim_cfg)
    stop = threading.Event()
    timer = threading.Timer(cfg.seconds, stop.set)
    t0 = time.monotonic()
    timer.start()
    try:
        stats = run_sim(sim_cfg, bus.embedded_config(hub), stop, worker=worker)
    finally:
        timer.cancel()
        stop.set()
    wall = time.monotonic() - t0
    return {
        "batches": stats.get("batches", 0),
        "batches_per_s": stats.get("env_steps", 0) / cfg.num_envs / wall,
        "resends": stats.get("resends", 0),
        "demotions": stats.get("encoder_demotions", 0),
        "wall_s": wall,
    }


def run(cfg: RoutingBench) -> dict[str, Any]:
    hub = bus.free_tcp_endpoint()
    run_name = f"benchroute{int(time.time())}"
    rows: list[dict[str, Any]] = []
    alone: list[float] = []
    beside: list[float] = []
    with procs.spawned(_actor, hub, run_name), procs.spawned(_echo, hub, run_name):
        with bus.open_session(bus.embedded_config(hub)) as session:
            if not procs.wait_alive(session, run_name, "encoder", 60.0) or not procs.wait_alive(
                session, run_name, "expert", 60.0
            ):
                raise RuntimeError("the echo encoder or the scripted actor did not come up within 60 s")
            for r in range(cfg.rounds):
                for setting in ("healthy alone", "silent beside it"):
                    token = None
                    if setting != "healthy alone":
                        token = session.liveliness().declare_token(keys.alive(run_name, "encoder", SILENT))
                        procs.wait_alive(session, run_name, "encoder", 10.0, count=2)
                    try:
                        row = _worker_round(cfg, hub, run_name, f"w{r}{'s' if token else 'h'}")
                    finally:
                        if token is not None:
                            token.undeclare()
                    rows.append({"round": r, "setting": setting, **row})
                    (beside if token else alone).append(row["batches_per_s"])
    per_round = [b / a if a > 0 else float("nan") for a, b in zip(alone, beside, strict=True)]
    value = statistics.median(per_round)
    return {
        "name": "routing",
        "rows": rows,
        "ratio": {
            "value": value,
            "of": "batches/s with a silent replica beside the healthy one",
            "against": "batches/s with the healthy replica alone",
            "rounds": per_round,
        },
        "notes": [
            f"{cfg.num_envs} envs of {cfg.image_px} px, pixels mode, {cfg.seconds:g} s of wall time per round from "
            f"the worker's start; silent replica {SILENT} (a token only, every worker 0's stable choice), healthy "
            f"{HEALTHY} (echo encoder); load average {suite.load_average()}",
        ],
    }


def render(result: dict[str, Any]) -> str:
    cols = ["round", "setting", "batches", "batches_per_s", "resends", "demotions", "wall_s"]
    return "\n".join([suite.table(result["rows"], cols), suite.ratio_line(result["ratio"]), *result.get("notes", [])])
