"""`vlnav bench record`: what recording costs a run, and how fast the writer is.

Two figures, each against its baseline in the same run:

* writer throughput: bus payloads of rendered observation batches pushed through :class:`Recording` in this
  process (MB/s of payload, frames/s), against the same payloads only decoded (what any consumer pays);
* env steps/s of a driven run (the real VecEnv rendering N envs, publishing ObsBatch, EmbBatch, ActBatch and
  EpisodeEvents over zenoh as a sim worker does) with a `vlnav record` process subscribed (on) against none
  (off), phases alternated to spread drift.

:func:`drive` is also the test-side publisher of tests/recorder (until then it stands in for the sim worker,
encoder and expert: same messages, same keys).
"""

from __future__ import annotations

import hashlib
import logging
import os
import resource
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from vlnav.common import bus, keys
from vlnav.common.messages import ActBatch, EmbBatch, EpisodeEvent, ObsBatch
from vlnav.services.bench import procs, suite
from vlnav.services.bench.config import RecordBench
from vlnav.services.bench.procs import stop_child, wait_alive

log = logging.getLogger(__name__)

EMB_DIM = 64


def drive(
    session: Any,
    run: str,
    worker: str = "w0",
    envs: int = 4,
    steps: int = 50,
    image_px: int = 64,
    episode_len: int = 20,
    profile: str = "paper",
    stop: threading.Event | None = None,
    wait_matching_s: float = 0.0,
) -> dict[str, Any]:
    """Step a real pixels-mode VecEnv and publish what a sim worker, an encoder and the expert would.

    Episodes last ``episode_len`` steps (ending "success" on even episodes, "timeout" on odd ones) so that
    outcome filters have something to select. With ``wait_matching_s``, first waits until every key has a
    subscriber (tests: the recorder's subscription has reached this peer). Returns counts per key, the sha256 of every ObsBatch payload
    in order, and the achieved steps/s.
    """
    from vlnav.common import task as task_mod
    from vlnav.common.env import VecEnv

    task = task_mod.get_profile(profile, image_size_px=image_px)
    pubs = {
        name: bus.declare_publisher(session, key)
        for name, key in (
            ("obs", keys.obs(run, worker, "enc0")),
            ("emb", keys.emb(run, worker)),
            ("act", keys.act(run, "expert", worker)),
            ("episode", keys.episode(run, worker)),
        )
    }
    counts = {name: 0 for name in pubs}
    if wait_matching_s and not procs.wait_matched(pubs.values(), wait_matching_s):
        raise TimeoutError(f"no subscriber matched every key of run {run} within {wait_matching_s} s")
    digests: list[str] = []
    rng = np.random.default_rng(0)
    next_episode = 0
    episode_of = np.zeros(envs, dtype=np.int64)
    published_bytes = 0

    def put(name: str, payload: bytes) -> None:
        nonlocal published_bytes
        pubs[name].put(payload)
        counts[name] += 1
        published_bytes += len(payload)

    def start(env: VecEnv, i: int) -> None:
        nonlocal next_episode
        episode_of[i] = next_episode
        env.reset(i, 0, next_episode)
        put(
            "episode",
            EpisodeEvent.from_summary(run, worker, "start", env.episode_summary(i), "expert", profile).encode(),
        )
        next_episode += 1

    t0 = time.perf_counter()
    with VecEnv(task, envs, "pixels") as env:
        for i in range(envs):
            start(env, i)
        for seq in range(steps):
            if stop is not None and stop.is_set():
                break
            o = env.observe()
            obs = obs_batch(o, run, worker, seq, episode_of.copy(), profile)
            payload = obs.encode()
            digests.append(hashlib.sha256(payload).hexdigest())
            put("obs", payload)
            emb = rng.standard_normal((envs, EMB_DIM)).astype(np.float32)
            put("emb", EmbBatch.answering(obs, emb, encoder="enc0", model="synthetic", kind="joint").encode())
            actions = rng.uniform(-1, 1, (envs, 2)).astype(np.float32)
            put("act", ActBatch.answering(obs, "expert", actions).encode())
            env.step(actions)
            for i in range(envs):
                s = env.episode_summary(i)
                if s["steps"] >= episode_len or env.done[i]:
                    # Cut short by the benchmark: an outcome stands in for the one the episode did not reach.
                    s["outcome"] = s["outcome"] or ("success" if episode_of[i] % 2 == 0 else "timeout")
                    put("episode", EpisodeEvent.from_summary(run, worker, "end", s, "expert", profile).encode())
                    start(env, i)
    elapsed = time.perf_counter() - t0
    for p in pubs.values():
        p.undeclare()
    return {
        "counts": counts,
        "obs_sha256": digests,
        "steps": len(digests),
        "elapsed_s": elapsed,
        "steps_per_s": len(digests) / elapsed,
        "published_bytes": published_bytes,
    }


def obs_batch(o: Any, run: str, worker: str, seq: int, episodes: np.ndarray, profile: str = "paper") -> ObsBatch:
    """The ObsBatch a sim worker driven by the expert publishes for observation ``o`` of a VecEnv."""
    return ObsBatch.from_observation(o, run, worker, seq, "expert", profile, episodes)


def start_recorder(
    hub: str, run: str, out_dir: str | Path, *extra: str, log_file: Any = None
) -> subprocess.Popen[bytes]:
    """A `vlnav record` child process on the embedded peer mesh of ``hub``; its stdout (the summary) is piped
    back (:func:`procs.stop_child` returns it)."""
    return procs.spawn_vlnav(
        hub,
        "record",
        "--run",
        run,
        "--out",
        str(out_dir),
        "--log-level",
        "warning",
        *extra,
        stdout=subprocess.PIPE,
        stderr=log_file or subprocess.DEVNULL,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


# --- the benchmark -------------------------------------------------------------------------------------------


def writer_throughput(envs: int = 8, batches: int = 60, images: str = "raw") -> dict[str, Any]:
    """Payloads of real rendered batches pushed through a Recording, against only decoding them."""
    from vlnav.common import messages
    from vlnav.services.recorder import RecorderConfig, Recording

    payloads = _rendered_payloads(envs, min(batches, 20))
    payloads = (payloads * (batches // len(payloads) + 1))[:batches]
    t = time.perf_counter()
    for p in payloads:
        messages.decode(p)
    decode_s = time.perf_counter() - t
    with tempfile.TemporaryDirectory(prefix="vlnav-bench-") as tmp:
        cfg = RecorderConfig(run="bench", out_dir=tmp, images=images)
        t = time.perf_counter()
        with Recording(cfg) as rec:
            for p in payloads:
                rec.write(keys.obs("bench", "w0", "enc0"), p, time.time_ns())
        write_s = time.perf_counter() - t
        file_bytes = sum(f.stat().st_size for f in rec.files)
    mb = sum(map(len, payloads)) / 1e6
    frames = envs * len(payloads)
    return {
        "payload_MB": mb,
        "file_MB": file_bytes / 1e6,
        "write_s": write_s,
        "decode_only_s": decode_s,
        "MB_per_s": mb / write_s,
        "frames_per_s": frames / write_s,
        "decode_frames_per_s": frames / decode_s,
    }


def _rendered_payloads(envs: int, n: int) -> list[bytes]:
    from vlnav.common import task as task_mod

    return suite.observe(
        task_mod.get_profile("paper"),
        envs,
        "pixels",
        n,
        each=lambda seq, o: obs_batch(o, "bench", "w0", seq, np.arange(envs)).encode(),
    )


def run(cfg: RecordBench) -> dict[str, Any]:
    """Both figures; ``ratio`` is env steps/s recording on / off.

    Phases alternate off, on, off, on, ..., off; each "on" phase is compared with the mean of the "off" phases
    just before and after it, and the ratio is the median of those: the speed of a shared machine drifts by
    more than the effect measured, and neighbours in time share the drift."""
    envs, steps, rounds = cfg.num_envs, cfg.steps, cfg.rounds
    writers = {
        "writer (in process)": writer_throughput(envs, max(20, steps // 2), cfg.images),
        "writer, bus channels only (--images none)": writer_throughput(envs, max(20, steps // 2), "none"),
    }
    load_before = suite.load_average()[:1]
    hub = bus.free_tcp_endpoint()
    run_name = f"bench{os.getpid()}"
    phases: list[dict[str, Any]] = []
    with (
        tempfile.TemporaryDirectory(prefix="vlnav-bench-") as tmp,
        bus.open_session(bus.embedded_config(hub, listen_hub=True)) as session,
    ):
        drive(session, run_name, envs=envs, steps=10, image_px=256)  # warm-up: GL context, caches
        startup_cpu_s = _idle_recorder_cpu_s(session, hub, run_name, Path(tmp) / "idle")
        for r in range(rounds + 1):
            for recording in (False, True) if r < rounds else (False,):
                out = Path(tmp) / f"round{r}"
                proc = None
                if recording:
                    proc = start_recorder(hub, run_name, out, "--images", cfg.images, "--priority", cfg.priority)
                    if not wait_alive(session, run_name, "recorder"):
                        stop_child(proc)
                        raise RuntimeError("the recorder did not come up within 30 s")
                    time.sleep(0.5)  # let the subscription reach this peer
                cpu0 = time.process_time()
                res = drive(session, run_name, envs=envs, steps=steps, image_px=256)
                phase = {
                    "phase": f"{'on' if recording else 'off'} #{r}",
                    "steps_per_s": res["steps_per_s"],
                    "frames_per_s": res["steps_per_s"] * envs,
                    "MB_per_s_published": res["published_bytes"] / 1e6 / res["elapsed_s"],
                    "driver_cpu_ms_per_step": (time.process_time() - cpu0) / res["steps"] * 1e3,
                }
                if proc is not None:
                    t, children0 = time.perf_counter(), _children_cpu_s()
                    written = stop_child(proc)
                    phase["file_MB"] = sum(f.stat().st_size for f in out.glob("*.mcap")) / 1e6
                    phase["stop_s"] = time.perf_counter() - t
                    # Recorder process CPU less what an idle recorder spends starting and stopping.
                    cpu_recorder = _children_cpu_s() - children0 - startup_cpu_s
                    phase["recorder_cpu_ms_per_step"] = max(cpu_recorder, 0.0) / res["steps"] * 1e3
                    phase["obs_recorded"] = _obs_count(written)
                phases.append(phase)
    on_phases = [p for p in phases if p["phase"].startswith("on")]
    off_phases = [p for p in phases if p["phase"].startswith("off")]
    off = [p["steps_per_s"] for p in off_phases]
    pair_ratios = [p["steps_per_s"] / suite.around(off, r) for r, p in enumerate(on_phases)]
    ratio = float(np.median(pair_ratios))
    # Contention-free view: CPU the driving process spends per step with a subscriber vs without.
    cpu_ratio = float(
        np.median([p["driver_cpu_ms_per_step"] for p in on_phases])
        / np.median([p["driver_cpu_ms_per_step"] for p in off_phases])
    )
    throughput = writers["writer (in process)"]
    rows = phases + [
        {"phase": name, **{k: w[k] for k in ("MB_per_s", "frames_per_s", "file_MB", "payload_MB")}}
        for name, w in writers.items()
    ]
    rows.append({"phase": "decode only (baseline)", "frames_per_s": throughput["decode_frames_per_s"]})
    load = load_before + suite.load_average()[:1]
    machine = suite.machine()
    return {
        "name": "record",
        "rows": rows,
        "envs": envs,
        "steps_per_phase": steps,
        "images": cfg.images,
        "priority": cfg.priority,
        "writer": throughput,
        "writer_bus_only": writers["writer, bus channels only (--images none)"],
        "machine": machine,
        "load_average_1min": load,
        "idle_recorder_cpu_s": startup_cpu_s,
        "ratio": {
            "value": ratio,
            "rounds": pair_ratios,
            "of": "env steps/s with recording",
            "against": "env steps/s without, the phases just before and after (median over rounds)",
        },
        "cost_percent": round((1 - ratio) * 100, 2),
        "driver_cpu_ratio_on_off": cpu_ratio,
        "notes": [f"1-min load average {load} on {machine['cpus']} CPUs; driver CPU per step on/off: {cpu_ratio:.3f}"],
    }


def _children_cpu_s() -> float:
    """CPU seconds (user + system) of the waited-for child processes so far."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _idle_recorder_cpu_s(session: Any, hub: str, run_name: str, out: Path) -> float:
    """CPU seconds of a recorder that starts, sees nothing and stops (imports, session, file): the baseline
    subtracted from the recording phases' recorder CPU."""
    before = _children_cpu_s()
    proc = start_recorder(hub, run_name + "idle", out)
    wait_alive(session, run_name + "idle", "recorder")
    stop_child(proc)
    return _children_cpu_s() - before


def _obs_count(stdout: str) -> int | None:
    import json

    try:
        return int(sum(v for k, v in json.loads(stdout)["received"].items() if k.startswith("/bus/obs/")))
    except (ValueError, KeyError, TypeError):
        return None
