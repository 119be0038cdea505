"""`vlnav bench learner`: offline BC training throughput, and the online learner's lag behind a stream.

The online part starts a stand-in for the pipeline in a separate (spawned) process: it publishes, for
``workers`` simulated sim workers at ``rate_hz`` steps per second, one EmbBatch of ``envs`` rows and the
matching expert ActBatch per step, the expert half first on odd steps so the joiner sees both orders.
The learner runs in this process on a real zenoh peer session. Reported lags:

* join lag: from the later publication of a sample's two halves to the sample sitting in the buffer;
* policy lag: from the newest buffered sample's publication to the policy update that includes it.

The ratio is offline training throughput over the simulated stream's sample rate: how many times over
the learner could pass every streamed sample through an optimiser step.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from vlnav.services.bench import procs, suite
from vlnav.services.bench.config import LearnerBench

logger = logging.getLogger(__name__)

RUN = "bench-learner"
MODEL = "bench-encoder"


def run(cfg: LearnerBench) -> dict[str, Any]:
    import torch

    thread_counts = sorted({1, torch.get_num_threads()})
    rows = [_offline(cfg.samples, cfg.dim, cfg.epochs, threads) for threads in thread_counts]
    best = max(r["samples_per_s"] for r in rows)
    workers, envs, rate_hz = cfg.num_workers, cfg.num_envs, cfg.rate_hz
    stream_rate = workers * envs * rate_hz
    if cfg.online_s > 0:
        rows.append(_online(cfg.dim, cfg.online_s, workers, envs, rate_hz))
    if cfg.student_steps > 0:
        rows.append(_student(cfg.dim, envs, cfg.student_steps))
    load = suite.load_average()
    return {
        "name": "learner",
        "rows": rows,
        "load_average": load,
        "notes": [f"load average {load}"],
        "ratio": {
            "value": best / stream_rate,
            "of": "offline training samples/s (best thread count)",
            "against": f"stream samples/s ({workers} workers x {envs} envs x {rate_hz:g} Hz = {stream_rate:g})",
        },
    }


def render(result: dict[str, Any]) -> str:
    """One table per row: the cases' columns differ."""
    return "\n".join(
        [*(suite.table([row]) for row in result["rows"]), suite.ratio_line(result["ratio"]), *result["notes"]]
    )


def _offline(samples: int, dim: int, epochs: int, threads: int) -> dict[str, Any]:
    import torch

    from vlnav.services.learner import BCTrainConfig, train_bc

    X, Y, episodes = synthetic(samples, dim, seed=0)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        result = train_bc(X, Y, episodes, BCTrainConfig(epochs=epochs), progress=False)
    finally:
        torch.set_num_threads(before)
    return {
        "case": f"offline train_bc ({samples} x {dim}, 256-256, batch 256)",
        "torch_threads": threads,
        "samples_per_s": result.samples_per_s,
        "val_loss": result.best_val_loss,
    }


def _online(dim: int, online_s: float, workers: int, envs: int, rate_hz: float) -> dict[str, Any]:
    from vlnav.common import bus
    from vlnav.services.learner import LearnerConfig, run_learner

    hub = bus.free_tcp_endpoint()
    cfg = LearnerConfig(run=RUN, publish_every_steps=10, idle_exit_s=1.5, min_samples=64, steps_per_sample=4.0)
    with procs.spawned(publish_stream, hub, RUN, dim, workers, envs, rate_hz, online_s, join_s=30, terminate=False):
        result = run_learner(cfg, bus.embedded_config(hub, listen_hub=True), threading.Event())
    s = result.stats
    join, policy = s["join_lag_ms"] or {}, s["policy_lag_ms"] or {}
    return {
        "case": f"online learner, {workers}x{envs} envs at {rate_hz:g} Hz, dim {dim}, {online_s:g} s",
        "torch_threads": cfg.torch_threads,
        "stream_samples_per_s": workers * envs * rate_hz,
        "samples_per_s": s["train_samples_per_s"],
        "rows_received": s["rows_received"],
        "expected_rows": int(workers * envs * rate_hz * online_s),
        "steps": s["steps"],
        "policy_versions": len(result.published_versions),
        "join_lag_p50_ms": join.get("p50"),
        "join_lag_p99_ms": join.get("p99"),
        "policy_lag_p50_ms": policy.get("p50"),
        "policy_lag_p99_ms": policy.get("p99"),
        "val_loss": s["val_loss"],
        "missing": result.join["missing_emb"] + result.join["missing_act"],
    }


def _student(dim: int, envs: int, steps: int) -> dict[str, Any]:
    """Lock-step round trips EmbBatch -> `student` process -> ActBatch, against policy.act in-process."""
    import tempfile
    from pathlib import Path

    from vlnav.common import bus, keys
    from vlnav.common.messages import ActBatch, decode
    from vlnav.services.learner import BCPolicy, save_checkpoint

    run = "bench-student"
    policy = BCPolicy(dim)
    meta = {
        "model": MODEL,
        "embedding_kind": "joint",
        "profile": "paper",
        "prompt_style": "spatial",
        "vlnav_version": "bench",
        "training_data": {},
        "policy_version": 0,
    }
    x = np.random.default_rng(0).normal(size=(envs, dim)).astype(np.float32)
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the student process runs
    try:
        in_process = suite.durations(lambda: policy.act(x), steps)
    finally:
        torch.set_num_threads(threads)
    hub = bus.free_tcp_endpoint()
    with tempfile.TemporaryDirectory() as tmp, bus.open_session(bus.embedded_config(hub, listen_hub=True)) as session:
        ckpt = save_checkpoint(Path(tmp) / "ckpt", policy, meta)
        proc = procs.start(_student_process, hub, run, str(ckpt))
        answers = bus.Inbox(session, keys.act_all(run, "student"))
        try:
            if not procs.wait_alive(session, run, "student", timeout_s=60):
                raise TimeoutError("the bench student never came up")
            pub = bus.declare_publisher(session, keys.emb(run, "w0"))
            ids = np.arange(envs)
            trips = []
            for seq in range(steps + 10):  # the first 10 warm up
                msg = _emb_batch(run, "w0", seq, x, ids, np.zeros(envs, np.int64))
                t0 = time.perf_counter()
                pub.put(msg.encode())
                while True:
                    r = answers.get(timeout=10)
                    if r is None:
                        raise TimeoutError(f"no student answer for seq {seq}")
                    if decode(r.payload, expect=ActBatch).seq == seq:
                        break
                if seq >= 10:
                    trips.append(time.perf_counter() - t0)
            pub.undeclare()
        finally:
            answers.close()
            procs.end(proc, join_s=30)
    over_bus, local = suite.percentiles(trips), suite.percentiles(in_process)
    return {
        "case": f"student round trip, {envs} envs, dim {dim}, {steps} lock-step batches",
        "round_trip_p50_ms": over_bus["p50_us"] / 1e3,
        "round_trip_p99_ms": over_bus["p99_us"] / 1e3,
        "policy_act_p50_ms": local["p50_us"] / 1e3,
        "torch_threads": 1,
        "bus_overhead_p50_ms": (over_bus["p50_us"] - local["p50_us"]) / 1e3,
    }


def _student_process(hub: str, run: str, checkpoint: str) -> None:
    import signal
    import threading
    from pathlib import Path

    from vlnav.common import bus
    from vlnav.services.learner import StudentConfig, run_student

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    run_student(StudentConfig(run=run, checkpoint=Path(checkpoint)), bus.embedded_config(hub), stop)


def _emb_batch(run: str, worker: str, seq: int, x: np.ndarray, episodes: np.ndarray, episode_steps: np.ndarray) -> Any:
    """Embeddings ``x`` (one row per env 0..N-1) of a stand-in encoder, stamped now."""
    from vlnav.common.messages import EmbBatch

    return EmbBatch(
        run=run,
        worker=worker,
        seq=seq,
        encoder="enc-0",
        model=MODEL,
        kind="joint",
        env_ids=np.arange(len(x)),
        episodes=episodes,
        episode_steps=episode_steps,
        emb=x,
        t_obs_ns=time.time_ns(),
    )


def synthetic(
    n: int, dim: int, seed: int = 0, steps_per_episode: int = 100
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Embeddings with a known smooth mapping to actions in (-1, 1), in whole episodes."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, dim)).astype(np.float32)
    W = rng.normal(size=(dim, 2)) / np.sqrt(dim)
    Y = np.tanh(X @ W).astype(np.float32)
    return X, Y, np.arange(n) // steps_per_episode


def publish_stream(
    hub: str, run: str, dim: int, workers: int, envs: int, rate_hz: float, duration_s: float, wait_for: str = "learner"
) -> None:
    """A stand-in pipeline (run in a spawned process): EmbBatch + expert ActBatch per worker step."""
    from vlnav.common import bus, keys
    from vlnav.common.messages import ActBatch

    rng = np.random.default_rng(1)
    W = rng.normal(size=(dim, 2)) / np.sqrt(dim)
    with bus.open_session(bus.embedded_config(hub)) as session:
        if not procs.wait_alive(session, run, wait_for, timeout_s=30):
            raise TimeoutError(f"no {wait_for} came up on {hub}")
        names = [f"w{i}" for i in range(workers)]
        emb_pubs = {w: bus.declare_publisher(session, keys.emb(run, w)) for w in names}
        act_pubs = {w: bus.declare_publisher(session, keys.act(run, "expert", w)) for w in names}
        env_ids = np.arange(envs)
        t0 = time.monotonic()
        seq = 0
        while time.monotonic() - t0 < duration_s:
            for i, w in enumerate(names):
                x = rng.normal(size=(envs, dim)).astype(np.float32)
                episodes = (seq // 50) * workers * envs + i * envs + env_ids
                emb = _emb_batch(run, w, seq, x, episodes, np.full(envs, seq % 50))
                act = ActBatch.answering(emb, "expert", np.tanh(x @ W).astype(np.float32))
                halves = [(emb_pubs[w], emb), (act_pubs[w], act)]
                for pub, msg in halves if seq % 2 == 0 else halves[::-1]:
                    pub.put(msg.encode())
            seq += 1
            time.sleep(max(0.0, t0 + seq / rate_hz - time.monotonic()))
        # Closing right after the last put can lose what is still in flight; let it leave first.
        time.sleep(0.5)
        for pub in (*emb_pubs.values(), *act_pubs.values()):
            pub.undeclare()
