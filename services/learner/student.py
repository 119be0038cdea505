"""`vlnav student`: subscribes keys.emb_all(run), answers every EmbBatch with an ActBatch on
keys.act(run, actor, worker) carrying the acting policy's version; with ``follow`` it also subscribes
keys.policy(follow) and swaps new versions in between two batches, so no step goes unanswered.

A policy acts only on the embeddings it was trained for: the first batch of each (model id, embedding
size) is checked against the policy's config, and a mismatch stops the student with
:class:`CheckpointMismatchError` (a wrong encoder gives plausible-looking but meaningless actions). A
followed update that does not fit the stream already seen is refused and the current policy kept.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import torch

from common import bus, keys
from common.messages import ActBatch, EmbBatch, MessageError, PolicyUpdate, decode
from services.learner.checkpoint import (CheckpointError, CheckpointMismatchError, check_compatible,
                                         from_policy_update, load_checkpoint)
from services.learner.config import StudentConfig
from services.learner.model import BCPolicy

logger = logging.getLogger(__name__)

_POLL_S = 0.05


@dataclass
class Acting:
    """The policy in use and what it was checked against."""

    model: BCPolicy
    meta: dict
    source: str
    checked: set = field(default_factory=set)
    """(model id, dim) pairs of the stream this policy was found compatible with."""

    @property
    def version(self) -> int:
        return self.meta["policy_version"]


@dataclass
class StudentStats:
    answered_batches: int = 0
    answered_rows: int = 0
    swaps: int = 0
    refused_updates: int = 0
    stale_updates: int = 0
    decode_errors: int = 0
    dropped_batches: int = 0
    """Embedding batches dropped unanswered because the inbox was full (no policy yet, or too slow)."""
    versions: dict = field(default_factory=dict)
    """policy version -> batches answered with it."""


def run(cfg: StudentConfig, bus_cfg: bus.BusConfig, stop: threading.Event) -> StudentStats:
    """Answer embedding batches until ``stop`` is set.

    Raises:
        CheckpointError: the checkpoint cannot be read.
        CheckpointMismatchError: the stream's encoder or embedding size differs from the policy's.
        TimeoutError: following, with no checkpoint, and no policy came within ``first_policy_timeout_s``.
    """
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    acting = None
    if cfg.checkpoint is not None:
        model, meta = load_checkpoint(cfg.checkpoint)
        acting = _acting(model, meta, str(cfg.checkpoint), cfg.device)
    stats = StudentStats()
    seen_stream: set[tuple[str, int]] = set()

    with bus.open_session(bus_cfg) as session:
        # drop_oldest, not block: a driving sim worker has few batches outstanding and re-publishes one left
        # unanswered, while a blocked student would stall the encoders' must-arrive publishers, and with them
        # the learner it is waiting for (a student following a learner on an expert-driven run).
        emb_in = bus.Inbox(session, keys.emb_all(cfg.run), maxsize=cfg.inbox_size, overflow="drop_oldest")
        pol_in = bus.Inbox(session, keys.policy(cfg.follow), maxsize=4, overflow="drop_oldest") if cfg.follow else None
        presence = bus.Presence(session, cfg.run, "student", cfg.ident, stats=lambda: {
            **stats.__dict__, "versions": dict(stats.versions),  # a copy: this runs on a zenoh thread
            "dropped_batches": emb_in.dropped,
            "policy_version": None if acting is None else acting.version})
        publishers: dict[str, object] = {}
        try:
            if cfg.follow:
                acting = _swap(acting, _ask_latest(session, cfg), seen_stream, stats, cfg)
            t_wait = time.monotonic()
            while not stop.is_set():
                if pol_in is not None:  # between two batches: the only place the policy changes
                    while (r := pol_in.get_nowait()) is not None:
                        acting = _swap(acting, _decode_update(r.payload, stats), seen_stream, stats, cfg)
                if acting is None:
                    if cfg.first_policy_timeout_s and time.monotonic() - t_wait > cfg.first_policy_timeout_s:
                        raise TimeoutError(f"no policy on {keys.policy(cfg.follow)} within {cfg.first_policy_timeout_s} s")
                    r = pol_in.get(timeout=_POLL_S)
                    if r is not None:
                        acting = _swap(acting, _decode_update(r.payload, stats), seen_stream, stats, cfg)
                    continue  # embeddings wait in their bounded inbox; beyond it the oldest are dropped
                r = emb_in.get(timeout=_POLL_S)
                if r is None:
                    continue
                try:
                    msg = decode(r.payload, expect=EmbBatch)
                except MessageError as exc:
                    stats.decode_errors += 1
                    logger.warning("dropping undecodable embedding batch on %s: %s", r.key, exc)
                    continue
                _answer(session, cfg, acting, msg, publishers, seen_stream, stats)
        finally:
            for pub in publishers.values():
                pub.undeclare()
            presence.close()
            emb_in.close()
            if pol_in is not None:
                pol_in.close()
    stats.dropped_batches = emb_in.dropped
    logger.info("student done: %d batches answered, %d dropped, versions %s", stats.answered_batches,
                stats.dropped_batches, stats.versions)
    return stats


# --- helpers -------------------------------------------------------------------------------------


def _answer(session, cfg: StudentConfig, acting: Acting, msg: EmbBatch, publishers: dict, seen_stream: set,
            stats: StudentStats) -> None:
    """Check the stream against the policy (once per encoder and size), act, publish the ActBatch."""
    stream = (msg.model, int(msg.emb.shape[1]))
    if stream not in acting.checked:
        check_compatible(acting.meta, *stream)  # raises CheckpointMismatchError: the student stops
        acting.checked.add(stream)
        seen_stream.add(stream)
    pub = publishers.get(msg.worker)
    if pub is None:
        try:
            key = keys.act(cfg.run, cfg.actor, msg.worker)
        except ValueError as exc:  # a worker id that cannot be a key chunk: nobody could read the answer
            stats.decode_errors += 1
            logger.warning("dropping embedding batch of worker %r: %s", msg.worker, exc)
            return
        pub = publishers[msg.worker] = bus.declare_publisher(session, key)
    reply = ActBatch(run=cfg.run, worker=msg.worker, seq=msg.seq, actor=cfg.actor, env_ids=msg.env_ids,
                     actions=acting.model.act(msg.emb), policy_version=acting.version)
    pub.put(reply.encode())
    stats.answered_batches += 1
    stats.answered_rows += len(msg.env_ids)
    stats.versions[acting.version] = stats.versions.get(acting.version, 0) + 1


def _acting(model: BCPolicy, meta: dict, source: str, device: str) -> Acting:
    model.to(device)
    logger.info("acting with policy v%d from %s (encoder %s, dim %d)", meta["policy_version"], source,
                meta["encoder_model_id"], meta["embedding_dim"])
    return Acting(model=model, meta=meta, source=source)


def _ask_latest(session, cfg: StudentConfig) -> PolicyUpdate | None:
    """The learner's newest policy, if one answers in time (a late joiner does not wait for the next one)."""
    newest = None
    for reply in session.get(keys.policy(cfg.follow), timeout=cfg.latest_query_timeout_s):
        if reply.ok is None:
            continue
        try:
            msg = decode(reply.ok.payload.to_bytes(), expect=PolicyUpdate)
        except MessageError as exc:
            logger.warning("unreadable policy reply from %s: %s", reply.ok.key_expr, exc)
            continue
        if newest is None or msg.version > newest.version:
            newest = msg
    return newest


def _decode_update(payload: bytes, stats: StudentStats) -> PolicyUpdate | None:
    try:
        return decode(payload, expect=PolicyUpdate)
    except MessageError as exc:
        stats.decode_errors += 1
        logger.warning("dropping undecodable policy update: %s", exc)
        return None


def _swap(acting: Acting | None, update: PolicyUpdate | None, seen_stream: set, stats: StudentStats,
          cfg: StudentConfig) -> Acting | None:
    """``acting`` replaced by ``update`` when it is newer (or from a restarted learner) and fits the stream."""
    if update is None:
        return acting
    try:
        model, meta = from_policy_update(update)
    except CheckpointError as exc:
        stats.refused_updates += 1
        logger.error("refusing policy update v%d: %s", update.version, exc)
        return acting
    if acting is not None:
        same_learner = meta.get("extra", {}).get("learner_instance") == acting.meta.get("extra", {}).get("learner_instance")
        if same_learner and meta["policy_version"] <= acting.version:
            stats.stale_updates += 1
            return acting
    for stream in seen_stream:
        try:
            check_compatible(meta, *stream)
        except CheckpointMismatchError as exc:
            stats.refused_updates += 1
            logger.error("refusing policy update v%d: %s", meta["policy_version"], exc)
            return acting
    stats.swaps += 1
    new = _acting(model, meta, f"{keys.policy(cfg.follow)} v{meta['policy_version']}", cfg.device)
    new.checked = set(seen_stream)
    return new
