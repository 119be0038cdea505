"""Encoder replica: subscribes keys.obs_for_encoder(run, id), publishes EmbBatch on keys.emb(run, worker).

Observation batches routed to this replica are decoded, gathered by a DynamicBatcher, encoded in one model
call per batch and answered one EmbBatch per obs batch, with the obs batch's ids. Malformed batches are
logged, counted and skipped. A decoder thread decodes, checks and preprocesses obs batches (resize and
normalise, Encoder.prepare_images) while the loop runs the model, so that work stays off the model's path;
batches are formed in the loop, when the model is free, so that everything that arrived during the previous
model call can join the next batch. The replica runs on a common.node.Node: its liveliness token is declared
only once the subscription is up, and dropped first at shutdown, so workers re-route instead of waiting on a
replica that is going away.
"""

from __future__ import annotations

import gc
import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from vlnav.common import bus, keys
from vlnav.common.errors import RuntimeFailure
from vlnav.common.messages import EmbBatch, MessageError, ObsBatch, decode
from vlnav.common.node import Node, RateLimitedLog, open_node
from vlnav.services.encoder.backends import Encoder, load_encoder
from vlnav.services.encoder.batcher import DynamicBatcher, Request
from vlnav.services.encoder.config import EncoderConfig
from vlnav.services.encoder.sources import deterministic_rows, resolve_device
from vlnav.services.encoder.stats import EncoderStats

log = logging.getLogger(__name__)

_limited = RateLimitedLog(log)
"""Rate limit of pull()'s warnings when no node's is given (the service passes its node's)."""


def run(
    cfg: EncoderConfig, bus_cfg: bus.BusConfig, stop: threading.Event, encoder: Encoder | None = None
) -> dict[str, Any]:
    """Serve until ``stop`` is set; returns the final stats. Loads the model before joining the bus."""
    cfg = cfg.resolved()
    encoder = encoder or open_encoder(cfg)
    # The model's ~350k objects live as long as the process: out of the collector's sight, a full collection
    # (140 ms with the GIL held, stalling the model thread) stays cheap.
    gc.collect()
    gc.freeze()
    stats = EncoderStats(
        _describe(cfg, encoder),
        live=lambda: {
            "text_cache_hits": encoder.text_cache_hits,
            "text_cache_misses": encoder.text_cache_misses,
            "inbox_queued": inbox.qsize(),
        },
    )
    key = keys.obs_for_encoder(cfg.run, cfg.ident)
    with open_node(bus_cfg, cfg.run, "encoder", cfg.ident, stop=stop, info=stats.snapshot, logger=log) as node:
        inbox = node.inbox(key, maxsize=cfg.inbox_batches)
        answers = Answers(node, cfg, encoder)
        node.announce()
        log.info(
            "encoder %s serving %s on %s (max batch %d, max wait %.1f ms)",
            cfg.ident,
            encoder.model,
            key,
            cfg.max_batch,
            cfg.max_wait_ms,
        )
        batcher = DynamicBatcher(cfg.max_batch, cfg.max_wait_ms / 1e3)
        decoder = Decoder(lambda timeout_s: pull(inbox, timeout_s, encoder, stats, node.limited), cfg.inbox_batches)
        try:
            while not stop.is_set():
                t0 = time.perf_counter()
                batch = batcher.next_batch(decoder.pull, stop)
                stats.record_loop("forming", time.perf_counter() - t0)
                if batch:
                    encode_and_answer(prepare(batch), encoder, answers, stats)
        finally:
            node.close()  # the token first; a decoder still reading the closed inbox only sees it stay empty
            decoder.close()
    final = stats.snapshot()
    log.info(
        "encoder %s stopped: %d obs batches, %d images, %d malformed",
        cfg.ident,
        final["encoded_batches"],
        final["encoded_images"],
        final["malformed"],
    )
    return final


def open_encoder(cfg: EncoderConfig) -> Encoder:
    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    return load_encoder(
        cfg.model,
        device=cfg.device,
        dtype=cfg.dtype,
        embedding_kind=cfg.embedding_kind,
        preprocess=cfg.preprocess,
        graph=cfg.graph,
        call_rows=call_rows_of(cfg),
    )


def call_rows_of(cfg: EncoderConfig) -> int:
    """Rows of every model call of this replica: 0 (dynamic batching) unless deterministic."""
    if not cfg.deterministic:
        return 0
    return 1 if cfg.one_row_calls else deterministic_rows(cfg.model, cfg.max_batch, resolve_device(cfg.device))


# --- the loop's steps --------------------------------------------------------------------------------------


def pull(
    inbox: bus.Inbox, timeout_s: float, encoder: Encoder, stats: EncoderStats, limited: RateLimitedLog = _limited
) -> Request | None:
    """Next valid obs batch as a Request, waiting at most ``timeout_s``; malformed ones are counted, logged
    (rate-limited) and skipped. Not Node.receive: the Request keeps the sample's arrival time, and an obs
    batch the model cannot take is as malformed as one that does not decode."""
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        received = inbox.get(timeout=left) if left > 0 else inbox.get_nowait()
        if received is None:
            return None
        try:
            obs = decode(received.payload, expect=ObsBatch, key=received.key)
            check_encodable(obs, encoder)
            # Preprocessing here, on the decoder thread, overlaps the model's call on the previous batch.
            prepared = encoder.prepare_images(obs.images) if obs.images is not None else None
        except ValueError as exc:  # a MessageError, or images the model cannot take
            stats.record_malformed(f"{received.key}: {exc}")
            limited("malformed", logging.WARNING, "skipping malformed obs batch on %s: %s", received.key, exc)
            continue
        return Request(obs, len(obs.env_ids), received.t_ns, prepared)


def check_encodable(obs: ObsBatch, encoder: Encoder) -> None:
    """What a well-formed ObsBatch must still carry for this encoder (images unless kind=text)."""
    needs_images = encoder.embedding_kind != "text" or encoder.family == "vilt"
    if needs_images and obs.images is None:
        raise MessageError(f"obs.images: missing, and encoder kind {encoder.embedding_kind!r} needs images")


@dataclass
class Group:
    """Requests of one batch that share an image size, with their images and texts put together."""

    requests: list[Request]
    images: list[Any] | None
    """Per obs batch, its images as prepared by the decoder thread, or as they arrived (the encoder takes
    them without joining them first)."""
    texts: list[str]


def prepare(batch: list[Request]) -> list[Group]:
    """One group per image size in the batch (they normally all match): one model call each."""
    by_shape: dict[tuple[int, ...], list[Request]] = {}
    for req in batch:
        shape = tuple(req.item.images.shape[1:]) if req.item.images is not None else ()
        by_shape.setdefault(shape, []).append(req)
    groups = []
    for requests in by_shape.values():
        obs_list: list[ObsBatch] = [r.item for r in requests]
        images = (
            None
            if obs_list[0].images is None
            else [r.prepared if r.prepared is not None else r.item.images for r in requests]
        )
        groups.append(Group(requests, images, [t for o in obs_list for t in o.instructions]))
    return groups


def encode_and_answer(groups: list[Group], encoder: Encoder, answers: Answers, stats: EncoderStats) -> None:
    """Run the model on each group, then publish one EmbBatch per request."""
    for group in groups:
        t_start_ns = time.time_ns()
        t0 = time.perf_counter()
        try:
            emb = encoder.encode(group.images, group.texts)
        except ValueError as exc:  # inputs the model cannot take (a processor's size rules): skip, carry on
            for req in group.requests:
                stats.record_malformed(f"{req.item.worker}/{req.item.seq}: {exc}")
            log.warning("skipping %d obs batches the model rejected: %s", len(group.requests), exc)
            continue
        encode_ms = (time.perf_counter() - t0) * 1e3
        queue_ms = [(t_start_ns - r.t_arrival_ns) / 1e6 for r in group.requests]
        # Counted before the answers go out: whoever has seen an answer finds it in the stats.
        stats.record_call(len(group.texts), len(group.requests), queue_ms, encode_ms)
        row, t_answer = 0, time.perf_counter()
        for req, wait_ms in zip(group.requests, queue_ms, strict=True):
            n = req.size
            answers.send(req.item, emb[row : row + n], wait_ms)
            row += n
        stats.record_loop("answering", time.perf_counter() - t_answer)


class Decoder:
    """Decodes and checks obs batches on its own thread; the loop pulls ready Requests from it."""

    def __init__(self, pull_raw: Any, maxsize: int) -> None:
        self._pull_raw = pull_raw
        self._ready: queue.Queue[Request] = queue.Queue(maxsize=maxsize)  # bounded: backpressure stays
        self._halt = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="encoder-decoder", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._halt.is_set():
                req = self._pull_raw(0.1)
                while req is not None and not self._halt.is_set():
                    try:
                        self._ready.put(req, timeout=0.1)
                        req = None
                    except queue.Full:
                        continue
        except BaseException as exc:  # handed to the loop, which re-raises it: nothing dies silently
            log.error("decoder thread failed", exc_info=True)  # the CLI prints one line: the cause stays here
            self._error = exc

    def pull(self, timeout_s: float) -> Request | None:
        """Next decoded request, waiting at most ``timeout_s`` (0: only one already decoded)."""
        try:
            return self._ready.get(timeout=timeout_s) if timeout_s > 0 else self._ready.get_nowait()
        except queue.Empty:
            if self._error is not None:
                raise RuntimeFailure(f"encoder decoder thread failed: {self._error!r}") from self._error
            return None

    def close(self) -> None:
        self._halt.set()
        self._thread.join(timeout=5)


class Answers:
    """Publishes one EmbBatch per obs batch on its worker's emb key, through the node's publisher of that key
    (declared at first use, undeclared with the node)."""

    def __init__(self, node: Node, cfg: EncoderConfig, encoder: Encoder) -> None:
        self._node, self._cfg, self._encoder = node, cfg, encoder
        self._publishers: dict[str, zenoh.Publisher] = {}
        """worker -> the node's publisher of its emb key: one lookup per answer, the key built once."""

    def send(self, obs: ObsBatch, emb: np.ndarray, queue_ms: float) -> None:
        pub = self._publishers.get(obs.worker)
        if pub is None:
            pub = self._publishers[obs.worker] = self._node.publisher(keys.emb(self._cfg.run, obs.worker))
        msg = EmbBatch(
            run=self._cfg.run,
            worker=obs.worker,
            seq=obs.seq,
            encoder=self._cfg.ident,
            model=self._encoder.model,
            kind=self._encoder.embedding_kind,
            env_ids=obs.env_ids,
            episodes=obs.episodes,
            episode_steps=obs.episode_steps,
            emb=emb,
            t_obs_ns=obs.t_ns,
            queue_ms=queue_ms,
        )
        pub.put(msg.encode())


def _describe(cfg: EncoderConfig, encoder: Encoder) -> dict[str, Any]:
    return {
        "model": encoder.model,
        "family": encoder.family,
        "embedding_kind": encoder.embedding_kind,
        "dim": encoder.dim,
        "tiny": encoder.is_tiny,
        "device": encoder.device,
        "graph": encoder.graph,
        "dtype": str(encoder.dtype).removeprefix("torch."),
        "max_batch": cfg.max_batch,
        "max_wait_ms": cfg.max_wait_ms,
        "call_rows": encoder.call_rows,
        "batching": encoder.batching,
    }
