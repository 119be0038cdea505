"""A stand-in sim worker for encoder benchmarks and tests: publishes synthetic ObsBatch, counts EmbBatch.

It follows the sim worker's contract without MuJoCo (so the encoder, not the renderer, is what is measured):
each batch goes to one live encoder (sorted live ids, index worker_index % count, common/routing.py), at
most ``window`` batches are unanswered at a time (flow control), and a batch whose encoder disappears is
re-published (same seq) to another live one. Every answer is counted per seq, so losses and duplicates show.
Runs in its own process (spawn) through :func:`produce_process`.
"""

from __future__ import annotations

import logging
import multiprocessing
import time
from dataclasses import asdict, dataclass, field
from multiprocessing.process import BaseProcess
from typing import Any

import numpy as np

from vlnav.common import bus, keys
from vlnav.common.messages import EmbBatch, MessageError, ObsBatch, decode
from vlnav.common.node import open_node

log = logging.getLogger(__name__)

INSTRUCTIONS = (
    "the target is the red ball which is to your left.",
    "the target is the green ball which is straight ahead.",
    "the target is the blue ball which is to your right.",
    "the target is the yellow ball which is to your left.",
    "the target is the pink ball which is straight ahead.",
)


@dataclass(frozen=True)
class ProducerSpec:
    run: str
    worker: str
    batches: int
    """Obs batches to send (seq 0 .. batches-1)."""
    index: int = 0
    """Worker index: the stable encoder choice is the sim worker's (common.routing.pick_encoder)."""
    envs: int = 16
    """Rows (images) per obs batch."""
    image_px: int = 256
    window: int = 2
    """Unanswered batches allowed at once."""
    seed: int = 0
    encoders: int = 1
    """Live encoder replicas to wait for before the first send (so the stable choice is made among all of
    them, not among those whose liveliness reached this producer first)."""
    wait_encoder_s: float = 60.0
    """How long to wait for them."""
    timeout_s: float = 300.0
    """Give up (and report what is missing) after this long."""


@dataclass
class ProducerReport:
    worker: str
    sent: int = 0
    resent: int = 0
    answered: int = 0
    duplicates: int = 0
    malformed: int = 0
    lost: list[int] = field(default_factory=list)
    by_encoder: dict[str, int] = field(default_factory=dict)
    t_first_send: float = 0.0
    t_last_answer: float = 0.0
    latency_ms: list[float] = field(default_factory=list)
    resend_answer_t: list[float] = field(default_factory=list)
    """Wall-clock times at which re-published batches were answered (failover timing)."""
    images: int = 0
    cpu_s: float = 0.0
    """CPU seconds this producer process spent from its first send to its last answer."""


IMAGE_SETS = 4
"""Distinct image batches a producer cycles through: fresh pixels for the encoder without a copy per send."""


def random_images(sets: int, n: int, image_px: int, seed: int = 0) -> np.ndarray:
    """``sets`` batches of ``n`` random square RGB camera images: [sets, n, px, px, 3] uint8."""
    return np.random.default_rng(seed).integers(0, 256, (sets, n, image_px, image_px, 3), dtype=np.uint8)


def synthetic_obs(spec: ProducerSpec, seq: int, images: np.ndarray) -> ObsBatch:
    """Obs batch ``seq``: images ``images[seq % len(images)]`` ([sets, N, H, W, 3]), as they are."""
    n = spec.envs
    rows = np.arange(n, dtype=np.int64)
    return ObsBatch(
        run=spec.run,
        worker=spec.worker,
        seq=seq,
        driver="none",
        profile="paper",
        env_ids=rows,
        episodes=rows + 1000 * (seq // 100),
        episode_steps=np.full(n, seq % 100, np.int64),
        targets=(rows % 5).astype(np.int64),
        state=np.zeros((n, 4), np.float32),
        instructions=[INSTRUCTIONS[(seq + i) % len(INSTRUCTIONS)] for i in range(n)],
        images=images[seq % len(images)],
    )


def produce(spec: ProducerSpec, bus_cfg: bus.BusConfig, ready: Any = None, go: Any = None) -> ProducerReport:
    """Send ``spec.batches`` obs batches and collect the answers. With ``ready``/``go`` (a queue and an
    event), announce readiness once an encoder is live and wait for ``go`` before the first send, so that
    several producers start together."""
    from vlnav.common.routing import pick_encoder  # the sim worker's routing, so the stand-in routes alike

    report = ProducerReport(worker=spec.worker)
    images = random_images(IMAGE_SETS, spec.envs, spec.image_px, spec.seed)
    # A stand-in sim worker: a node for its inbox and publishers, never announced (no sim token to count).
    with (
        open_node(bus_cfg, spec.run, "loadgen", spec.worker) as node,
        bus.LivenessWatch(node.session, spec.run, "encoder") as encoders,
    ):
        inbox = node.inbox(keys.emb(spec.run, spec.worker))
        pending: dict[int, tuple[str, float, list[str], bool]] = {}  # seq -> route, t_sent, tried, resent
        answered: set[int] = set()
        if not encoders.wait_for(lambda ids: len(ids) >= spec.encoders, spec.wait_encoder_s):
            raise TimeoutError(
                f"{len(encoders.ids())} of {spec.encoders} live encoder(s) in run {spec.run!r} "
                f"after {spec.wait_encoder_s} s"
            )
        if ready is not None and go is not None:
            ready.put(("ready", spec.worker))
            if not go.wait(spec.timeout_s):
                raise TimeoutError(f"{spec.worker}: no go signal within {spec.timeout_s} s")

        def send(seq: int, tried: list[str], resent: bool) -> None:
            route = pick_encoder(spec.index, encoders.ids(), tried)
            if route is None:
                pending[seq] = ("", time.time(), tried, resent)  # no encoder now: retried below
                return
            node.put(keys.obs(spec.run, spec.worker, route), synthetic_obs(spec, seq, images).encode())
            pending[seq] = (route, time.time(), [*tried, route], resent)

        next_seq, deadline = 0, time.monotonic() + spec.timeout_s
        report.t_first_send, cpu0 = time.time(), time.process_time()
        while (next_seq < spec.batches or pending) and time.monotonic() < deadline:
            while len(pending) < spec.window and next_seq < spec.batches:
                send(next_seq, [], False)
                report.sent += 1
                next_seq += 1
            received = inbox.get(timeout=0.02)
            if received is not None:
                _take(received.payload, pending, answered, report, spec)
            live = set(encoders.ids())
            for seq, (route, _t, tried, _r) in list(pending.items()):
                if route not in live:  # its encoder is gone (or there was none): re-publish elsewhere
                    send(seq, tried, bool(route) or _r)
                    report.resent += bool(route)
        report.lost = sorted(set(range(spec.batches)) - answered)
        report.cpu_s = time.process_time() - cpu0
    return report


def _take(
    payload: bytes,
    pending: dict[int, tuple[str, float, list[str], bool]],
    answered: set[int],
    report: ProducerReport,
    spec: ProducerSpec,
) -> None:
    try:
        msg = decode(payload, expect=EmbBatch)
    except MessageError as exc:
        log.warning("malformed emb batch: %s", exc)
        report.malformed += 1
        return
    if msg.seq in answered or msg.seq not in pending:
        report.duplicates += 1
        return
    _route, t_sent, _tried, resent = pending.pop(msg.seq)
    answered.add(msg.seq)
    now = time.time()
    report.answered += 1
    report.images += len(msg.env_ids)
    report.by_encoder[msg.encoder] = report.by_encoder.get(msg.encoder, 0) + 1
    report.t_last_answer = now
    report.latency_ms.append((now - t_sent) * 1e3)
    if resent:
        report.resend_answer_t.append(now)


def _entry(spec: ProducerSpec, bus_cfg: bus.BusConfig, out: Any, go: Any) -> None:
    logging.basicConfig(level=logging.WARNING)
    try:
        out.put(("ok", asdict(produce(spec, bus_cfg, out if go is not None else None, go))))
    except (TimeoutError, ConnectionError) as exc:
        out.put(("error", f"{spec.worker}: {exc}"))


def produce_process(spec: ProducerSpec, bus_cfg: bus.BusConfig, go: Any = None) -> tuple[BaseProcess, Any]:
    """Start a producer in a spawned process (zenoh does not survive fork); returns (process, result queue).

    With ``go`` (an Event of the spawn context) the producer first puts ("ready", worker) on the queue and
    waits for the event (see :func:`wait_ready`)."""
    ctx = multiprocessing.get_context("spawn")
    out = ctx.Queue()
    proc = ctx.Process(target=_entry, args=(spec, bus_cfg, out, go), name=f"producer-{spec.worker}", daemon=True)
    proc.start()
    return proc, out


def wait_ready(procs: list[tuple[BaseProcess, Any]], timeout_s: float) -> None:
    """Block until every producer started with ``go`` has announced that it is ready (fails at once if one
    died)."""
    import queue as queue_mod

    deadline = time.monotonic() + timeout_s
    for proc, out in procs:
        while True:
            try:
                status, body = out.get(timeout=0.5)
                break
            except queue_mod.Empty:
                if not proc.is_alive():
                    raise RuntimeError(f"producer {proc.name} exited (code {proc.exitcode}) before starting") from None
                if time.monotonic() > deadline:
                    raise RuntimeError(f"producer {proc.name} not ready within {timeout_s} s") from None
        if status != "ready":
            raise RuntimeError(f"producer {proc.name} failed before starting: {body}")


def collect(procs: list[tuple[BaseProcess, Any]], timeout_s: float) -> list[dict[str, Any]]:
    """Reports of started producers (raises RuntimeError with the reason if one failed or timed out)."""
    import queue as queue_mod

    reports, deadline = [], time.monotonic() + timeout_s
    for proc, out in procs:
        try:
            status, body = out.get(timeout=max(0.1, deadline - time.monotonic()))
        except queue_mod.Empty:
            proc.kill()
            raise RuntimeError(f"producer {proc.name} gave no report within {timeout_s} s") from None
        proc.join(timeout=10)
        if status != "ok":
            raise RuntimeError(f"producer failed: {body}")
        reports.append(body)
    return reports
