"""`vlnav reencode`: the same recorded demonstrations with the embeddings of another model.

Reads a recording's bus samples in order, copies all of them except the embedding batches, and after each
observation batch writes a new EmbBatch made by ``services.encoder.backends.load_encoder(model)`` from the
batch's images and instructions (same ids: run, worker, seq, env_ids, episodes, episode_steps). This is how
the paper's encoder comparison stays fair: one set of demonstrations, several encoders.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

from vlnav.common import dataset, keys, messages
from vlnav.common.messages import EmbBatch, MessageError, ObsBatch
from vlnav.common.progress import track
from vlnav.services.experiments.config import ReencodeConfig
from vlnav.services.recorder import RecorderConfig, Recording
from vlnav.services.stack.config import DETERMINISTIC_ROWS
from vlnav.services.stack.description import Service

log = logging.getLogger(__name__)

ENCODER_ID = "reencode"
"""The ``encoder`` field of the EmbBatches written here (no live replica made them)."""


def run(cfg: ReencodeConfig, encoder: Any = None) -> dict[str, Any]:
    """Write ``cfg.out``; returns counts. ``encoder`` (anything with ``encode(images, texts)``, ``model``,
    ``embedding_kind``) replaces loading ``cfg.model``."""
    if encoder is None:
        from vlnav.services.encoder import deterministic_rows, load_encoder, resolve_device

        encoder = load_encoder(
            cfg.model,
            device=cfg.device,
            dtype=None if cfg.dtype == "auto" else cfg.dtype,
            embedding_kind=cfg.embedding_kind,
            call_rows=deterministic_rows(cfg.model, DETERMINISTIC_ROWS, resolve_device(cfg.device))
            if cfg.deterministic
            else 0,
        )
    records = dataset.iter_bus(cfg.files)
    first = next(records, None)
    if first is None:
        raise dataset.RecordingError(f"{cfg.files[0]}: no bus messages recorded")
    run_name = keys.parse(first.key)[0]
    out = Path(cfg.out)
    rec_cfg = RecorderConfig(run=run_name, out_dir=str(out.parent or "."), max_file_bytes=0, images=cfg.images)
    # emb_replaced: the recording's own embedding batches, left out because new ones take their place.
    stats = {"obs_batches": 0, "emb_written": 0, "emb_replaced": 0, "copied": 0, "rows": 0, "no_images": 0}
    t0 = time.perf_counter()
    pending: list[tuple[Any, ObsBatch | None]] = []
    rows = 0
    encoded: set[tuple[str, str, int]] = set()
    board = track(f"reencode {out.name}", total=recorded_count(cfg.files, "obs"), unit="obs batches")
    with Recording(rec_cfg, first_path=out) as rec, board as stage:
        # Without camera channels here, the file names where they are: opened together with its sources, a
        # viewer shows the images beside the new embeddings.
        rec.extra_metadata["vlnav.reencode"] = {
            "model": str(getattr(encoder, "model", cfg.model)),
            "sources": json.dumps([str(f) for f in dataset.expand(cfg.files)]),
            "camera_channels": "in this file" if cfg.images != "none" else "in the sources (open them with this file)",
        }
        for r in _chain(first, records):
            kind = keys.parse(r.key)[1]
            if kind == "emb":
                stats["emb_replaced"] += 1
                continue
            obs = None
            if kind == "obs":
                try:
                    obs = messages.decode(r.payload, expect=ObsBatch)
                except MessageError as exc:
                    log.warning("%s: undecodable observation batch on %s copied as is: %s", r.file, r.key, exc)
                if obs is not None and ((obs.run, obs.worker, obs.seq) in encoded or obs.images is None):
                    stats["no_images"] += obs.images is None
                    obs = None
                if obs is not None:
                    encoded.add((obs.run, obs.worker, obs.seq))
                    rows += len(obs.env_ids)
            pending.append((r, obs))
            if kind == "obs":
                stage.advance(1, rows=stats["rows"] + rows)
            if rows >= cfg.batch_rows:
                _flush(pending, encoder, rec, stats)
                pending, rows = [], 0
        _flush(pending, encoder, rec, stats)
        stage.update(rows=stats["rows"])
    elapsed = time.perf_counter() - t0
    result = {
        "out": str(out),
        "model": getattr(encoder, "model", cfg.model),
        "embedding_kind": encoder.embedding_kind,
        **stats,
        "elapsed_s": round(elapsed, 2),
        "rows_per_s": round(stats["rows"] / elapsed, 1) if elapsed else None,
    }
    if stats["emb_written"] == 0:
        log.warning("no observation batch with images in %s: nothing was encoded", list(cfg.files))
    log.info("reencode done: %s", result)
    return result


def _flush(pending: list[tuple[Any, ObsBatch | None]], encoder: Any, rec: Recording, stats: dict[str, int]) -> None:
    import numpy as np

    batches = [o for _r, o in pending if o is not None]
    emb_rows = None
    if batches:
        images = np.concatenate([o.images for o in batches])
        texts = [t for o in batches for t in o.instructions]
        emb_rows = encoder.encode(images, texts)
    row = 0
    for r, obs in pending:
        rec.write(r.key, r.payload, r.recv_ns)
        stats["copied"] += 1
        if obs is None:
            continue
        n = len(obs.env_ids)
        assert emb_rows is not None  # obs is one of the batches encoded above
        emb = np.ascontiguousarray(emb_rows[row : row + n])
        msg = EmbBatch.answering(obs, emb, encoder=ENCODER_ID, model=encoder.model, kind=encoder.embedding_kind)
        row += n
        # One nanosecond after its observation batch, so time-ordered readers see it right after.
        rec.write(keys.emb(obs.run, obs.worker), msg.encode(), r.recv_ns + 1)
        stats["emb_written"] += 1
        stats["obs_batches"] += 1
        stats["rows"] += n


def service(
    name: str, files: list[str], out: str | Path, model: str, embedding_kind: str, deterministic: bool = True
) -> Service:
    """The re-encoding of ``files`` into ``out`` as a child of the stack (`vlnav reencode`)."""
    cfg = ReencodeConfig(
        files=tuple(files), model=model, out=str(out), embedding_kind=embedding_kind, deterministic=deterministic
    )
    return Service(name, cfg)


def recorded_count(files: Any, kind: str) -> int | None:
    """Messages of ``kind`` (obs, emb, act, ...) on the /bus channels of recordings, from their summaries' counts
    (no message is read); None when a file has no summary (a killed recorder) or cannot be read."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    total = 0
    for path in dataset.expand(files):
        try:
            with open(path, "rb") as f:
                summary = make_reader(f).get_summary()
        except (OSError, McapError, ValueError, EOFError):
            return None
        if summary is None or summary.statistics is None:
            return None
        counts = summary.statistics.channel_message_counts
        total += sum(
            counts.get(cid, 0)
            for cid, ch in summary.channels.items()
            if ch.topic.startswith("/bus/") and ch.topic.split("/")[2] == kind
        )
    return total


def _chain(first: Any, rest: Any) -> Any:
    yield first
    yield from rest
