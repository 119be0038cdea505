"""`vlnav bench pipeline`: end-to-end env steps/s with the student driving, against its parts measured alone.

In one run it measures
- the sim alone: W processes each stepping N rendering envs in a bare loop (no bus, no actor);
- the encoder alone: the model in-process on batches of real rendered frames at the largest batch the
  pipeline can form (W x N images), on the same cores;
- the pipeline: W `vlnav sim` workers (driver student) -> `vlnav encoder` -> `vlnav student` -> workers, as
  separate processes on an embedded peer mesh, counted from the student's action batches on the bus;
and, from the bus timestamps of the same run, the latency of each stage of one step (p50, p99).

The parts compete for the same C cores in the pipeline. The sim alone keeps all C cores busy, so one env
step costs ``C / sim`` core-seconds; the encoder alone runs T torch threads, so one image costs
``T / encoder`` core-seconds. The limit the parts allow on these cores (the "shared-core limit") is
``min(C / (C/sim + T/encoder), sim, encoder)``: the cores doing one step's sim work plus its encoder work,
and neither part faster than alone. Where the encoder has its own device, the limit is ``min(sim, encoder)``;
both are reported. Efficiency = pipeline steps/s / shared-core limit.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from vlnav.common import bus, keys
from vlnav.common.messages import ActBatch, EmbBatch, MessageError, decode
from vlnav.services.bench import procs, suite
from vlnav.services.bench.config import PipelineBench

log = logging.getLogger(__name__)

RUN = "benchpipe"


# --- parts alone -------------------------------------------------------------------------------------------------


def _sim_loop(profile: str, envs: int, seconds: float, out: Any) -> None:
    from vlnav.common.task import get_profile
    from vlnav.services.bench.sim import env_loop

    out.put(env_loop(get_profile(profile), envs, "pixels", seconds)["env_steps_per_s"])


def sim_alone(workers: int, envs: int, seconds: float, profile: str) -> float:
    """Env steps/s of W bare rendering env loops in W processes, together."""
    out = mp.get_context("spawn").Queue()
    loops = [procs.start(_sim_loop, profile, envs, seconds, out) for _ in range(workers)]
    rates = [out.get(timeout=seconds + 120) for _ in loops]
    for proc in loops:
        procs.end(proc, join_s=30, terminate=False)
    return float(sum(rates))


def sample_frames(profile: str, n: int) -> tuple[np.ndarray, list[str]]:
    """n real ego frames and their instructions, from n episodes of the profile."""
    from vlnav.common.task import get_profile

    return suite.observe(get_profile(profile), n, "pixels", each=lambda _k, o: (o.images.copy(), list(o.instructions)))[
        0
    ]


def encoder_alone(model: str, batch: int, seconds: float, profile: str, threads: int) -> float:
    """Images/s of the model in this process on batches of ``batch`` real frames (text cache warm, as served),
    with the torch thread count the encoder service gets in the pipeline."""
    import torch

    from vlnav.services.bench.encoder import time_raw
    from vlnav.services.encoder import load_encoder

    torch.set_num_threads(threads)
    images, texts = sample_frames(profile, batch)
    return time_raw(load_encoder(model, device="cpu"), images[None], texts, seconds)["images_per_s"]


# --- the pipeline ------------------------------------------------------------------------------------------------


def make_student_checkpoint(model: str, out_dir: Path, profile: str) -> Path:
    """A BC policy with random weights for the encoder's embedding size: the student's cost does not depend on
    what it learned, and the benchmark must not depend on a training run."""
    import torch

    from vlnav.common import __version__
    from vlnav.services.encoder import load_encoder
    from vlnav.services.learner import BCPolicy, save_checkpoint

    torch.manual_seed(0)
    dim = load_encoder(model, device="cpu").dim
    meta = {
        "model": model,
        "embedding_kind": "joint",
        "profile": profile,
        "prompt_style": "spatial",
        "vlnav_version": __version__,
        "training_data": {"what": "none: random weights for benchmarking"},
        "policy_version": 0,
    }
    return save_checkpoint(out_dir / "bench-student", BCPolicy(dim), meta)


class StepLog:
    """Action and embedding batches seen on the bus, for counting steps and timing stages."""

    def __init__(self) -> None:
        self.acts: dict[tuple[str, int], tuple[int, int]] = {}
        """(worker, seq) -> (t_ns published by the student, rows)"""
        self.embs: dict[tuple[str, int], tuple[int, int, float]] = {}
        """(worker, seq) -> (t_obs_ns, t_ns published by the encoder, queue_ms)"""

    def take(self, item: bus.Received) -> None:
        try:
            msg = decode(item.payload)
        except MessageError:
            return
        if isinstance(msg, ActBatch):
            self.acts.setdefault((msg.worker, msg.seq), (msg.t_ns, len(msg.env_ids)))
        elif isinstance(msg, EmbBatch):
            self.embs.setdefault((msg.worker, msg.seq), (msg.t_obs_ns, msg.t_ns, msg.queue_ms))

    def rows_between(self, t0_ns: int, t1_ns: int) -> int:
        return sum(rows for t, rows in self.acts.values() if t0_ns <= t < t1_ns)

    def stage_latencies(self, t0_ns: int, t1_ns: int, splits: int) -> dict[str, list[float]]:
        """Seconds per stage of each step in the window: obs -> emb published (incl. queue), queue alone,
        emb -> act published (student), act -> the worker's next obs of the same env group (sim step)."""
        out: dict[str, list[float]] = defaultdict(list)
        for (worker, seq), (t_obs, t_emb, queue_ms) in self.embs.items():
            act = self.acts.get((worker, seq))
            nxt = self.embs.get((worker, seq + splits))  # group g's k-th batch is seq k*splits + g
            if act is None or not t0_ns <= t_obs < t1_ns:
                continue
            out["encoder (obs published -> emb published)"].append((t_emb - t_obs) / 1e9)
            out["encoder queue"].append(queue_ms / 1e3)
            out["student (emb -> act)"].append((act[0] - t_emb) / 1e9)
            if nxt is not None:
                out["sim (act -> next obs)"].append((nxt[0] - act[0]) / 1e9)
                out["one step, whole loop"].append((nxt[0] - t_obs) / 1e9)
        return out


def pipeline_rate(
    model: str,
    workers: int,
    envs: int,
    splits: int,
    seconds: float,
    warmup_s: float,
    checkpoint: Path,
    log_dir: Path,
    profile: str,
    max_wait_ms: float,
    threads: int,
) -> dict[str, Any]:
    """Steps/s of the whole loop with W sim workers, one encoder and one student, each its own process."""
    from dataclasses import replace

    from vlnav.services.sim import SimConfig
    from vlnav.services.stack import description
    from vlnav.services.stack.launcher import Launcher, hub_session

    run = f"{RUN}{workers}x{envs}s{splits}"
    with hub_session() as (session, hub), Launcher(log_dir / run, hub) as launcher:
        steps = StepLog()
        inboxes = [bus.Inbox(session, keys.act_all(run, "student")), bus.Inbox(session, keys.emb_all(run))]
        quiet = {"log_level": "warning"}
        launcher.start_service(
            replace(
                description.encoder(
                    run,
                    model,
                    name="encoder",
                    device="cpu",
                    max_batch=workers * envs,
                    max_wait_ms=max_wait_ms,
                    threads=threads,
                ),
                **quiet,
            )
        )
        launcher.start_service(replace(description.student(run, checkpoint, name="student"), **quiet))
        launcher.wait_alive(session, run, "encoder", 1, timeout_s=180)
        launcher.wait_alive(session, run, "student", 1, timeout_s=180)
        base = SimConfig(
            run=run, profile=profile, num_envs=envs, driver="student", num_workers=workers, splits=splits, episodes=0
        )
        for svc in description.sim_workers(base):
            launcher.start_service(replace(svc, **quiet))
        launcher.wait_alive(session, run, "sim", workers, timeout_s=180)
        enc_before = _encoder_stats(session, run)

        def drain(until: float) -> None:
            # Messages keep their bus timestamps, so reading them late costs nothing; waking seldom keeps
            # this process's share of the cores small (it competes with what it measures).
            while time.monotonic() < until:
                for inbox in inboxes:
                    while (item := inbox.get_nowait()) is not None:
                        steps.take(item)
                time.sleep(min(0.1, max(0.0, until - time.monotonic())))
                launcher.check()

        drain(time.monotonic() + warmup_s)
        t0 = time.time_ns()
        drain(time.monotonic() + seconds)
        t1 = time.time_ns()
        enc_after = _encoder_stats(session, run)
        drain(time.monotonic() + 0.5)  # answers to batches published inside the window
        for inbox in inboxes:
            inbox.close()
    rate = steps.rows_between(t0, t1) / ((t1 - t0) / 1e9)
    calls = enc_after.get("model_calls", 0) - enc_before.get("model_calls", 0)
    images = enc_after.get("encoded_images", 0) - enc_before.get("encoded_images", 0)
    stages = {name: suite.percentiles(v) for name, v in steps.stage_latencies(t0, t1, splits).items() if v}
    return {
        "workers": workers,
        "envs": envs,
        "splits": splits,
        "env_steps_per_s": rate,
        "encoder_mean_batch": images / calls if calls else 0.0,
        "stages": stages,
    }


def cores() -> int:
    return len(os.sched_getaffinity(0))


def shared_core_limit(sim_rate: float, enc_rate: float, n_cores: int, enc_threads: int) -> float:
    """Steps/s the parts allow on ``n_cores`` shared cores (see the module docstring)."""
    core_s_per_step = n_cores / sim_rate + min(enc_threads, n_cores) / enc_rate
    return min(n_cores / core_s_per_step, sim_rate, enc_rate)


def _encoder_stats(session: Any, run: str) -> dict[str, Any]:
    for info in bus.query_info(session, run, 2.0):
        if info.get("service") == "encoder":
            return info.get("stats", {})
    return {}


def run(cfg: PipelineBench) -> dict[str, Any]:
    """The whole benchmark; every worker count with and without double buffering (splits 1 and 2)."""
    model, workers, envs, seconds, warmup_s = cfg.model, cfg.workers, cfg.num_envs, cfg.seconds, cfg.warmup_s
    profile, max_wait_ms, threads = cfg.profile, cfg.max_wait_ms, cfg.threads
    log_dir = Path(cfg.log_dir or tempfile.mkdtemp(prefix="vlnav-bench-pipeline-"))
    top = max(workers)
    checkpoint = make_student_checkpoint(model, log_dir, profile)

    def parts() -> tuple[float, float]:
        return sim_alone(top, envs, seconds, profile), encoder_alone(model, top * envs, seconds, profile, threads)

    # The parts alone before and after the sweep, averaged: the speed of a shared VM drifts over minutes.
    before = parts()
    runs = {
        (w, splits): pipeline_rate(
            model, w, envs, splits, seconds, warmup_s, checkpoint, log_dir, profile, max_wait_ms, threads
        )
        for w in workers
        for splits in (1, 2)
    }
    after = parts()
    sim_rate, enc_rate = (before[0] + after[0]) / 2, (before[1] + after[1]) / 2
    shared_limit = shared_core_limit(sim_rate, enc_rate, cores(), threads)
    rows = [
        {
            "sim workers": w,
            "envs/worker": envs,
            "splits": splits,
            "pipeline env steps/s": r["env_steps_per_s"],
            "encoder mean batch": r["encoder_mean_batch"],
            "efficiency (shared-core limit)": r["env_steps_per_s"] / shared_limit,
        }
        for (w, splits), r in runs.items()
    ]
    # Headline: the better of plain and double-buffered at the largest worker count. Double buffering pays
    # when steps wait on latency (a remote or GPU encoder); on saturated shared cores it halves the batches.
    best_splits = max((1, 2), key=lambda g: runs[(top, g)]["env_steps_per_s"])
    head = runs[(top, best_splits)]
    stage_rows = [
        {"stage": name, "p50_ms": s["p50_us"] / 1e3, "p99_ms": s["p99_us"] / 1e3, "n": s["n"]}
        for name, s in head["stages"].items()
    ]
    return {
        "name": "pipeline",
        "model": model,
        "profile": profile,
        "rows": rows,
        "stages": stage_rows,
        "parts_alone": {
            "sim env steps/s": sim_rate,
            "sim workers": top,
            "encoder images/s": enc_rate,
            "sim before/after": list(map(float, (before[0], after[0]))),
            "encoder before/after": list(map(float, (before[1], after[1]))),
            "encoder batch": top * envs,
            "encoder torch threads": threads,
            "cores": cores(),
            "shared-core limit steps/s": shared_limit,
            "min(parts) steps/s": min(sim_rate, enc_rate),
        },
        "double_buffering_gain": runs[(top, 2)]["env_steps_per_s"] / runs[(top, 1)]["env_steps_per_s"],
        "headline_splits": best_splits,
        "efficiency_vs_min_parts": head["env_steps_per_s"] / min(sim_rate, enc_rate),
        "ratio": {
            "value": head["env_steps_per_s"] / shared_limit,
            "of": f"pipeline env steps/s ({top} sim workers x {envs} envs, splits {best_splits}, student driving)",
            "against": "shared-core limit of the sim and encoder measured alone in the same run",
        },
        "log_dir": str(log_dir),
    }


def render(result: dict[str, Any]) -> str:
    parts = result["parts_alone"]
    lines = [
        f"model {result['model']}, profile {result['profile']}",
        "parts alone: " + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in parts.items()),
        suite.table(result["rows"]),
        "",
        f"per-stage latency of one step ({max(r['sim workers'] for r in result['rows'])} workers, "
        f"splits {result['headline_splits']}):",
        suite.table(result["stages"]),
        "",
        f"double buffering gain (splits 2 / splits 1): {result['double_buffering_gain']:.3f}",
        f"pipeline efficiency: {result['ratio']['value']:.3f} of the shared-core limit "
        f"({result['efficiency_vs_min_parts']:.3f} of min(sim, encoder))",
    ]
    return "\n".join(lines)
