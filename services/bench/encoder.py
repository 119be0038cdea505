"""`vlnav bench encoder`: raw in-process images/s against the encoder service fed by K producers, one run.

1. Raw: the model in this process, ``Encoder.encode`` on batches of 1, 2, 4, ... B images (preprocessing,
   model, cached text; exactly what the service calls), timed for ``raw_s`` seconds per size.
2. Service rounds: real ``vlnav encoder`` processes (replicas) and K stand-in sim workers (services/encoder/loadgen)
   on a loopback peer mesh, after a warm-up round; images/s = images answered / time from the common start
   to the last answer. The batch-size histogram and queue waits come from the replicas' own stats.
3. Raw at B again after each service round; a round's ratio is against the mean of the raw figures just
   before and after it (load on a shared machine drifts), and the reported ratio is the median over rounds.
"""

from __future__ import annotations

import itertools
import logging
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from vlnav.common import bus
from vlnav.common.config import to_dict
from vlnav.services.bench import loadgen, procs, suite
from vlnav.services.bench.config import EncoderBench

log = logging.getLogger(__name__)


RAW_POOL_BYTES = 64 << 20
"""Distinct input images the raw loop cycles through (bigger than any CPU cache)."""

REPLICA_START_S = 900.0
"""How long the replicas may take to come up (a replica that exits fails the wait at once): the full-size
so400m-random builds 878 M weights and traces and checks its tower first, which took more than 300 s on the
2-core development VM at a load average of 18."""


def run(p: EncoderBench) -> dict[str, Any]:
    import torch

    from vlnav.services.encoder import load_encoder, resolve_device

    device = resolve_device(p.device)
    threads = p.threads if p.threads >= 0 else (1 if device == "cpu" else 0)
    if threads:
        torch.set_num_threads(threads)
    encoder = load_encoder(
        p.model, device=device, dtype=p.dtype, embedding_kind="joint", preprocess=p.preprocess, graph=p.graph
    )
    # A pool of distinct images larger than a CPU cache, cycled through: the service sees fresh images every
    # batch, and the raw loop must not get the advantage of cache-hot inputs.
    pool = max(2, -(-RAW_POOL_BYTES // (p.max_batch * p.image_px * p.image_px * 3)))
    images = loadgen.random_images(pool, p.max_batch, p.image_px)
    texts = [loadgen.INSTRUCTIONS[i % len(loadgen.INSTRUCTIONS)] for i in range(p.max_batch)]
    sizes = sorted({*(1 << k for k in range(p.max_batch.bit_length()) if 1 << k <= p.max_batch), p.max_batch})
    rows: list[dict[str, Any]] = [
        {"what": "raw in-process", "batch": bs, **time_raw(encoder, images[:, :bs], texts[:bs], p.raw_s)}
        for bs in sizes
    ]
    raw_b = [rows[-1]["images_per_s"]]
    raw_cpu = [rows[-1]["images_per_cpu_s"]]
    rounds: list[dict[str, Any]] = []
    with ServiceMesh(p, device, threads) as mesh:
        mesh.round("warm", 3)
        for r in range(p.rounds):
            service = mesh.round(f"r{r}w", p.batches)
            after = time_raw(encoder, images, texts, p.raw_s)
            raw_b.append(after["images_per_s"])
            raw_cpu.append(after["images_per_cpu_s"])
            # Against the raw figures measured just before and just after: load on a shared box drifts.
            service["raw_images_per_s"] = suite.around(raw_b, r)
            service["ratio"] = service["images_per_s"] / service["raw_images_per_s"]
            if service.get("images_per_cpu_s"):
                service["cpu_ratio"] = service["images_per_cpu_s"] / suite.around(raw_cpu, r)
            rounds.append(service)
    deterministic = _deterministic_ratio(p, device, threads) if p.deterministic_rounds else None
    for r, service in enumerate(rounds):
        rows.append(
            {
                "what": f"service round {r}: {p.producers} producers x {p.num_envs} envs, {p.replicas} replica(s)",
                "batch": f"<= {p.max_batch}",
                "images_per_s": service["images_per_s"],
                "raw_b_around": service["raw_images_per_s"],
                "ratio": service["ratio"],
                "images_per_cpu_s": service.get("images_per_cpu_s", ""),
                "cpu_ratio": service.get("cpu_ratio", ""),
                "model_busy": service["model_busy"],
                "model_images_per_s": service["model_images_per_s"],
                "latency_p50_ms": service["latency_ms"]["p50"],
                "latency_p99_ms": service["latency_ms"]["p99"],
            }
        )
    ratios = [s["ratio"] for s in rounds]
    cpu_ratios = [s["cpu_ratio"] for s in rounds if "cpu_ratio" in s]
    return {
        "name": "encoder",
        "model": encoder.model,
        "tiny": encoder.is_tiny,
        "family": encoder.family,
        "dim": encoder.dim,
        "device": device,
        "gpu": torch.cuda.get_device_name(0) if device.startswith("cuda") else None,
        "dtype": str(encoder.dtype).removeprefix("torch."),
        "preprocess": encoder.preprocess,
        "graph": encoder.graph,
        "threads": threads,
        "params": to_dict(p),
        "rows": rows,
        "raw_at_b": raw_b,
        "ratio": {
            "value": float(np.median(ratios)),
            "rounds": ratios,
            "of": "service images/s",
            "against": f"raw in-process images/s at batch {p.max_batch} measured around each round "
            f"(median of {len(ratios)} rounds)",
            "cpu_ratio": float(np.median(cpu_ratios)) if cpu_ratios else None,
        },
        "service": _merge_rounds(rounds),
        "deterministic": deterministic,
    }


def _deterministic_ratio(p: EncoderBench, device: str, threads: int) -> dict[str, Any]:
    """Service images/s in the deterministic mode, and in its fallback (one row per model call), against
    dynamic batching, in neighbouring rounds of one run (one replica of each mode up at once; those not
    measured idle)."""
    from dataclasses import replace

    pairs = []
    with (
        ServiceMesh(replace(p, replicas=1, run=f"{p.run}-dyn"), device, threads) as dyn,
        ServiceMesh(replace(p, replicas=1, run=f"{p.run}-det"), device, threads, deterministic=True) as det,
        ServiceMesh(
            replace(p, replicas=1, run=f"{p.run}-row"), device, threads, deterministic=True, one_row_calls=True
        ) as row,
    ):
        for mesh in (dyn, det, row):
            mesh.round("warm", 3)
        for r in range(p.deterministic_rounds):
            d = dyn.round(f"m{r}dyn", p.batches)["images_per_s"]
            e = det.round(f"m{r}det", p.batches)["images_per_s"]
            f = row.round(f"m{r}row", p.batches)["images_per_s"]
            pairs.append(
                {
                    "dynamic_images_per_s": d,
                    "deterministic_images_per_s": e,
                    "fallback_images_per_s": f,
                    "ratio": e / d,
                    "fallback_ratio": f / d,
                }
            )
    ratios = [x["ratio"] for x in pairs]
    fallback = [x["fallback_ratio"] for x in pairs]
    return {
        "value": float(np.median(ratios)),
        "rounds": ratios,
        "pairs": pairs,
        "of": "service images/s in the deterministic mode (every model call padded to max_batch)",
        "against": f"service images/s with dynamic batching, the neighbouring round (median of {len(ratios)} rounds)",
        "fallback": {
            "value": float(np.median(fallback)),
            "rounds": fallback,
            "of": "service images/s in the deterministic mode's fallback (one row per model call)",
            "against": "the same dynamic-batching rounds",
        },
    }


def time_raw(encoder: Any, images: np.ndarray, texts: list[str], seconds: float) -> dict[str, float]:
    """Images/s of ``encoder.encode`` on batches ``images[k]`` ([pool, B, H, W, 3]) in turn."""
    encoder.encode(images[0], texts)  # warm-up (and text cache, which the service also has warm)
    batches = itertools.cycle(images)

    def step() -> int:
        encoder.encode(next(batches), texts)
        return images.shape[1]

    t = suite.timed(step, seconds, min_calls=3)
    return {"images_per_s": t.per_s, "ms_per_batch": t.wall_s / t.calls * 1e3, "images_per_cpu_s": t.per_cpu_s}


class ServiceMesh:
    """A loopback peer mesh with this process as hub, ``replicas`` real `vlnav encoder` processes, and rounds
    of K stand-in workers started together."""

    def __init__(
        self, p: EncoderBench, device: str, threads: int, deterministic: bool = False, one_row_calls: bool = False
    ) -> None:
        self.p, self.device, self.threads, self.deterministic = p, device, threads, deterministic
        self.one_row_calls = one_row_calls

    def __enter__(self) -> ServiceMesh:
        import contextlib
        import multiprocessing

        p = self.p
        self._stack = contextlib.ExitStack()
        hub = bus.free_tcp_endpoint()
        self.peer = bus.embedded_config(hub)
        self.session = self._stack.enter_context(bus.open_session(bus.embedded_config(hub, listen_hub=True)))
        logdir = Path(self._stack.enter_context(tempfile.TemporaryDirectory(prefix="vlnav-bench-enc-")))
        self.children = [
            spawn_encoder(
                p.run,
                f"bench-enc{r}",
                hub,
                logdir / f"enc{r}.log",
                model=p.model,
                max_batch=p.max_batch,
                max_wait_ms=p.max_wait_ms,
                device=self.device,
                dtype=p.dtype,
                preprocess=p.preprocess,
                graph=p.graph,
                threads=self.threads,
                deterministic=self.deterministic,
                one_row_calls=self.one_row_calls,
            )
            for r in range(p.replicas)
        ]
        for proc in self.children:
            self._stack.callback(procs.stop_child, proc, 20)
        try:
            deadline = time.monotonic() + REPLICA_START_S
            while not procs.wait_alive(self.session, p.run, "encoder", 2.0, count=p.replicas):
                if time.monotonic() > deadline or any(c.poll() is not None for c in self.children):
                    raise RuntimeError("encoder replicas did not come up:\n" + _tails(self.children))
        except BaseException:
            self._stack.close()
            raise
        self.go = multiprocessing.get_context("spawn").Event()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stack.close()

    def round(self, prefix: str, batches: int) -> dict[str, Any]:
        """K producers send ``batches`` obs batches each, all starting at one go signal; figures of the round."""
        p = self.p
        self.go.clear()
        before = _stats(self.session, p.run, p.replicas)
        started = [
            loadgen.produce_process(
                loadgen.ProducerSpec(
                    run=p.run,
                    worker=f"{prefix}{i}",
                    batches=batches,
                    index=i,
                    encoders=p.replicas,
                    envs=p.num_envs,
                    image_px=p.image_px,
                    window=p.window,
                    seed=i,
                ),
                self.peer,
                self.go,
            )
            for i in range(p.producers)
        ]
        loadgen.wait_ready(started, 120)
        # CPU counters from the go signal on: the producers' start-up is not part of the round.
        cpu_before = sum(_cpu_s(proc.pid) for proc in self.children)
        threads_before = [_thread_cpu_s(proc.pid) for proc in self.children]
        host_before, own_before = _host_busy_s(), time.process_time()
        t_go = time.time()
        self.go.set()
        reports = loadgen.collect(started, 600)
        after = _stats(self.session, p.run, p.replicas)
        span = max(r["t_last_answer"] for r in reports) - t_go
        service_cpu_s = sum(_cpu_s(proc.pid) for proc in self.children) - cpu_before
        host_busy_s, host_span_s = _host_busy_s() - host_before, time.time() - t_go
        threads = _threads_busy([_thread_cpu_s(proc.pid) for proc in self.children], threads_before, span)
        images = sum(r["images"] for r in reports)
        model_s = sum(
            st.get("encode_s_total", 0.0) - before.get(ident, {}).get("encode_s_total", 0.0)
            for ident, st in after.items()
        )
        latency = [ms for r in reports for ms in r["latency_ms"]]
        return {
            "images_per_s": images / span if span > 0 else 0.0,
            "images": images,
            "span_s": span,
            "images_per_cpu_s": images / service_cpu_s if service_cpu_s > 0 else 0.0,
            "model_busy": model_s / span / p.replicas if span > 0 else 0.0,
            "loop_s": {
                stage: sum(
                    st.get("loop_s", {}).get(stage, 0.0) - before.get(ident, {}).get("loop_s", {}).get(stage, 0.0)
                    for ident, st in after.items()
                )
                for stage in ("forming", "answering")
            },
            "model_s": model_s,
            "model_images_per_s": images / model_s if model_s > 0 else 0.0,
            "lost": sum(len(r["lost"]) for r in reports),
            "duplicates": sum(r["duplicates"] for r in reports),
            "latency_ms": {"p50": float(np.percentile(latency, 50)), "p99": float(np.percentile(latency, 99))},
            "batch_size_hist": _hist_diff(before, after, "batch_size_hist"),
            "obs_per_call_hist": _hist_diff(before, after, "obs_per_call_hist"),
            "queue_ms": {ident: s.get("queue_ms") for ident, s in after.items()},
            "encode_ms": {ident: s.get("encode_ms") for ident, s in after.items()},
            "encoded_batches": {
                ident: s["encoded_batches"] - before.get(ident, {}).get("encoded_batches", 0)
                for ident, s in after.items()
            },
            "by_encoder": _sum_dicts(r["by_encoder"] for r in reports),
            "threads_busy": threads,
            **dict(
                zip(
                    ("host_busy_cores", "host_kernel_cores", "host_steal_cores"),
                    (host_busy_s / host_span_s).tolist(),
                    strict=True,
                )
            ),
            "producers_cores": sum(r["cpu_s"] for r in reports) / span if span > 0 else 0.0,
            "bench_process_cores": (time.process_time() - own_before) / span if span > 0 else 0.0,
        }


def _merge_rounds(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    """Totals over the measured rounds (percentiles of the last round's replica stats, which span all)."""
    return {
        "rounds": rounds,
        "batch_size_hist": _by_size(_sum_dicts(r["batch_size_hist"] for r in rounds)),
        "obs_per_call_hist": _by_size(_sum_dicts(r["obs_per_call_hist"] for r in rounds)),
        "lost": sum(r["lost"] for r in rounds),
        "duplicates": sum(r["duplicates"] for r in rounds),
        "queue_ms": rounds[-1]["queue_ms"],
        "encode_ms": rounds[-1]["encode_ms"],
        "encoded_batches": _sum_dicts(r["encoded_batches"] for r in rounds),
    }


def spawn_encoder(run: str, ident: str, hub: str, log_path: Path, **options: Any) -> subprocess.Popen[bytes]:
    """Start a real `vlnav encoder` process joining the peer mesh at ``hub``; its output goes to ``log_path``
    (closed by ``procs.stop_child``)."""
    args = ["encoder", "--run", run, "--id", ident, "--log-level", "info"]
    for name, value in options.items():
        flag = name.replace("_", "-")
        if isinstance(value, bool):
            args.append(f"--{flag}" if value else f"--no-{flag}")
        elif value is not None:
            args += [f"--{flag}", str(value)]
    log_file = open(log_path, "wb")  # noqa: SIM115 - the child owns it; closed in procs.stop_child
    proc = procs.spawn_vlnav(hub, *args, stdout=log_file, stderr=subprocess.STDOUT)
    proc.log_path = log_path  # type: ignore[attr-defined]
    proc.log_file = log_file  # type: ignore[attr-defined]
    return proc


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) a process has used so far, from /proc (0 where that is not readable)."""
    try:
        return _stat_cpu_s(Path(f"/proc/{pid}/stat").read_text())[1]
    except OSError:
        return 0.0


def _stat_cpu_s(stat: str) -> tuple[str, float]:
    """(name, user + system CPU seconds) from a /proc/<pid>[/task/<tid>]/stat line."""
    import os

    fields = stat.rsplit(")", 1)[1].split()  # the name, in parentheses, may hold spaces
    return stat[stat.index("(") + 1 : stat.rindex(")")], (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _host_busy_s() -> np.ndarray:
    """CPU seconds of the whole host (all cores, all processes), from /proc/stat: [busy (user, nice,
    system, irq, softirq), of which kernel (system, irq, softirq), steal (a VM's cores run by the hypervisor
    for someone else)]; zeros off Linux."""
    import os

    try:
        ticks = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
    except OSError:
        return np.zeros(3)
    user, nice, system, _idle, _iowait, irq, softirq, steal = ticks
    return np.array([user + nice + system + irq + softirq, system + irq + softirq, steal]) / os.sysconf("SC_CLK_TCK")


def _thread_cpu_s(pid: int) -> dict[str, tuple[str, float]]:
    """CPU seconds per thread of a process, by thread id: (OS thread name, seconds); empty off Linux."""
    import os

    out: dict[str, tuple[str, float]] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            name, cpu = _stat_cpu_s(Path(f"/proc/{pid}/task/{tid}/stat").read_text())
        except OSError:  # ended meanwhile
            continue
        out[tid] = ("main" if tid == str(pid) else name, cpu)
    return out


def _threads_busy(
    after: list[dict[str, tuple[str, float]]], before: list[dict[str, tuple[str, float]]], span_s: float, top: int = 6
) -> dict[str, float]:
    """Cores each thread of the replicas kept busy over a round, busiest first (the main thread runs the
    model; torch's and zenoh's threads carry their OS names; the decoder thread shows as "python")."""
    busy: dict[str, float] = {}
    for a, b in zip(after, before, strict=True):
        for tid, (name, cpu) in a.items():
            used = cpu - b.get(tid, (name, 0.0))[1]
            if used > 0:
                busy[f"{name}/{tid}"] = used / span_s if span_s > 0 else 0.0
    return dict(sorted(busy.items(), key=lambda kv: -kv[1])[:top])


def _tails(procs: list[subprocess.Popen[bytes]]) -> str:
    out = []
    for proc in procs:
        path = getattr(proc, "log_path", None)
        text = Path(path).read_text(errors="replace")[-2000:] if path and Path(path).exists() else ""
        out.append(f"--- {path} (exit {proc.poll()}):\n{text}")
    return "\n".join(out)


def _stats(session: Any, run: str, replicas: int) -> dict[str, dict[str, Any]]:
    """Stats of the live replicas; asks again when a reply is missing (a loaded machine can be late)."""
    found: dict[str, dict[str, Any]] = {}
    for _ in range(5):
        found = {
            i["id"]: i.get("stats", {})
            for i in bus.query_info(session, run, 2.0)
            if i.get("service") == "encoder" and "stats" in i
        }
        if len(found) >= replicas:
            break
    return found


def _hist_diff(before: dict[str, dict[str, Any]], after: dict[str, dict[str, Any]], key: str) -> dict[str, int]:
    total: dict[str, int] = {}
    for ident, s in after.items():
        old = before.get(ident, {}).get(key, {})
        for size, count in s.get(key, {}).items():
            diff = count - old.get(size, 0)
            if diff:
                total[size] = total.get(size, 0) + diff
    return _by_size(total)


def _by_size(counts: dict[str, int]) -> dict[str, int]:
    """A histogram keyed by sizes as text, smallest size first."""
    return dict(sorted(counts.items(), key=lambda kv: int(kv[0])))


def _sum_dicts(dicts: Any) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in dicts:
        for k, v in d.items():
            out[k] = out.get(k, 0) + v
    return out


def render(result: dict[str, Any]) -> str:
    label = (
        "TINY model, random weights"
        if result["tiny"]
        else ("random weights (speed only)" if "random" in result["model"] else "real checkpoint")
    )
    where = result["gpu"] or "CPU"
    svc = result["service"]
    ratio = result["ratio"]
    lines = [
        f"encoder benchmark: {result['model']} ({label}), {result['family']}, dim {result['dim']}, "
        f"{where}, {result['dtype']}, preprocess {result['preprocess']}, graph {result['graph']}, "
        f"threads {result['threads']}",
        suite.table(result["rows"]),
        f"service batch sizes (images per model call): {svc['batch_size_hist']}",
        f"obs batches per model call: {svc['obs_per_call_hist']}",
        f"queue waits (ms): {svc['queue_ms']}",
        f"model call times in the service (ms): {svc['encode_ms']}",
        "cores busy per service thread, last round: "
        + ", ".join(f"{k} {v:.2f}" for k, v in svc["rounds"][-1].get("threads_busy", {}).items())
        + "; whole host busy (kernel, steal), per round: "
        + ", ".join(
            f"{r['host_busy_cores']:.2f} ({r['host_kernel_cores']:.2f}, {r['host_steal_cores']:.2f})"
            for r in svc["rounds"]
        )
        + "; producers: "
        + ", ".join(f"{r.get('producers_cores', 0):.2f}" for r in svc["rounds"])
        + "; this process (bus hub): "
        + ", ".join(f"{r.get('bench_process_cores', 0):.2f}" for r in svc["rounds"]),
        f"lost {svc['lost']}, duplicates {svc['duplicates']}, encoded per replica {svc['encoded_batches']}",
        suite.ratio_line(ratio),
        f"cpu ratio (images per CPU second of the service process / of the raw loop; insensitive to other "
        f"load on the machine): {ratio['cpu_ratio']:.3f}"
        if ratio.get("cpu_ratio")
        else "",
        ("deterministic mode: " + suite.ratio_line(result["deterministic"])) if result.get("deterministic") else "",
        ("its fallback: " + suite.ratio_line(result["deterministic"]["fallback"]))
        if (result.get("deterministic") or {}).get("fallback")
        else "",
    ]
    return "\n".join(lines)
