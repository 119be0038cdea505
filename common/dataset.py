"""Reads recordings back: the exact bus payloads of the /bus/... channels, joined into training arrays.

* :func:`iter_bus`: every recorded bus sample (key, payload bytes, receive time), file after file, streamed.
* :func:`iter_demonstrations` / :func:`load`: embeddings joined with an actor's actions by (run, worker, seq,
  env_id), for the rows of a recorded observation batch only, with ids, optionally only episodes with given
  outcomes; streamed in blocks of rows.
* :func:`iter_observations`: observation batches (images, instructions, ids) for re-encoding.

Files without a summary (a recorder killed with SIGKILL) are read linearly up to the last complete record.
A file that is not MCAP, or is damaged, raises :class:`RecordingError` naming the file.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from vlnav.common import messages
from vlnav.common import recording_schema as schema
from vlnav.common.errors import UserError
from vlnav.common.messages import ActBatch, EmbBatch, EpisodeEvent, MessageError, ObsBatch
from vlnav.common.vocab import OUTCOMES

log = logging.getLogger(__name__)


class RecordingError(UserError):
    """A recording cannot be read; the message names the file and what is wrong (the user named the file:
    one line, exit 2)."""


@dataclass(frozen=True)
class BusRecord:
    key: str
    payload: bytes
    recv_ns: int
    file: str


def expand(paths: Iterable[str | Path]) -> list[Path]:
    """Files named, plus the ``*.mcap`` files of directories named (sorted); RecordingError if none."""
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise RecordingError(f"{p}: directory holds no .mcap files")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise RecordingError(f"{p}: no such file")
    if not files:
        raise RecordingError("no recording files given")
    return files


def recorded_model(paths: Iterable[str | Path]) -> str | None:
    """The encoder model named by a recording's first embedding batch; None without embeddings."""
    for _rec, m in _decoded(iter_bus(paths, ("emb",))):
        if isinstance(m, EmbBatch):
            return m.model
    return None


def iter_bus(paths: Iterable[str | Path], kinds: Iterable[str] | None = None) -> Iterator[BusRecord]:
    """Recorded bus samples of ``kinds`` (obs, emb, act, episode, policy; all if None), in file order."""
    from google.protobuf.message import DecodeError

    wanted = tuple(kinds) if kinds is not None else None
    for path in expand(paths):
        for topic, data in _iter_file(path, wanted):
            try:
                key, payload, recv_ns = schema.decode(data)
            except DecodeError as exc:
                raise RecordingError(f"{path}: undecodable {schema.SCHEMA_NAME} on {topic}: {exc}") from None
            yield BusRecord(key, payload, recv_ns, str(path))


def _iter_file(path: Path, kinds: tuple[str, ...] | None) -> Iterator[tuple[str, bytes]]:
    """(topic, message data) of the /bus channels of one file; falls back to a linear read without summary."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader, SeekingReader

    def keep(topic: str) -> bool:
        if not topic.startswith(schema.BUS_PREFIX):
            return False
        return kinds is None or topic.split("/")[2] in kinds

    errors = (McapError, struct.error, ValueError, EOFError, OSError, _zstd_error())
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open: {exc}") from None
    with f:
        try:
            reader = SeekingReader(f, validate_crcs=True)
            summary = reader.get_summary()
        except errors:
            summary = None
        if summary is not None and summary.chunk_indexes:
            topics = [c.topic for c in summary.channels.values() if keep(c.topic)]
            try:
                # Log-time order keeps memory to the chunks that overlap in time (one or two here); insert
                # order would decompress every chunk of the file before yielding the first message.
                for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
                    yield channel.topic, message.data
            except errors as exc:
                raise RecordingError(f"{path}: damaged recording: {exc}") from None
            return
        f.seek(0)
        n = 0
        try:
            for _schema, channel, message in NonSeekingReader(f, validate_crcs=True).iter_messages(
                log_time_order=False
            ):
                n += 1
                if keep(channel.topic):
                    yield channel.topic, message.data
        except errors as exc:
            reason = str(exc) or type(exc).__name__
            if n == 0:
                raise RecordingError(f"{path}: not a readable MCAP recording: {reason}") from None
            log.warning(
                "%s: no summary (the recorder was killed?); read %d messages up to the damaged end (%s)",
                path,
                n,
                reason,
            )
            return
        log.warning("%s: no summary (the recorder was killed?); read %d messages linearly", path, n)


def _zstd_error() -> type[Exception]:
    try:
        import zstandard

        return zstandard.ZstdError
    except ImportError:
        return RuntimeError


def _decoded(records: Iterable[BusRecord]) -> Iterator[tuple[BusRecord, messages.Message]]:
    bad = 0
    for rec in records:
        try:
            yield rec, messages.decode(rec.payload)
        except MessageError as exc:
            bad += 1
            if bad == 1:
                log.warning("%s: skipping undecodable payload on %s: %s", rec.file, rec.key, exc)


# --- episodes --------------------------------------------------------------------------------------


def episode_outcomes(paths: Iterable[str | Path]) -> dict[tuple[str, int], str]:
    """(run, episode) -> outcome of every episode whose end event was recorded."""
    out: dict[tuple[str, int], str] = {}
    for _rec, m in _decoded(iter_bus(paths, ("episode",))):
        if isinstance(m, EpisodeEvent) and m.event == "end" and m.outcome is not None:
            out[(m.run, m.episode)] = m.outcome
    return out


def _episode_filter(paths: list[Path], outcomes: Iterable[str] | None) -> Any:
    if outcomes is None:
        return None
    allowed = set(outcomes)
    bad = allowed - set(OUTCOMES)
    if bad:
        raise UserError(f"unknown outcomes {sorted(bad)}; known: {list(OUTCOMES)}")
    ends = episode_outcomes(paths)
    return {k for k, v in ends.items() if v in allowed}


# --- demonstrations -------------------------------------------------------------------------------


@dataclass(kw_only=True)
class Rows:
    """Rows of (embedding, action) by episode, and what made them: what behaviour cloning trains on (the
    learner's reader, services/learner/data.py, returns these for ``.npz`` and MCAP data alike)."""

    emb: np.ndarray
    """float [M, D] joint (or image/text) embeddings."""
    actions: np.ndarray
    """float32 [M, 2] the actor's wheel commands for the same observation."""
    episodes: np.ndarray
    """int64 [M] episode index: global per run in a recording, unique across runs in the learner's rows."""
    model: str | None = None
    """Encoder model id, when the data says."""
    embedding_kind: str | None = None
    """What the embeddings describe (joint, image or text): the wire field ``EmbBatch.kind``."""
    files: list[str] = field(default_factory=list)
    stats: dict[str, Any] = field(default_factory=dict)
    """What the recordings' reader counted (joined, duplicate and unjoined batches)."""

    def __len__(self) -> int:
        return len(self.actions)


@dataclass(kw_only=True)
class Demonstrations(Rows):
    """The rows of recordings with the ids they were recorded under."""

    episode_steps: np.ndarray
    env_ids: np.ndarray
    seqs: np.ndarray
    workers: np.ndarray
    """str [M] sim worker id."""
    runs: np.ndarray
    """str [M] run name."""


ROW_FIELDS = ("emb", "actions", "episodes", "episode_steps", "env_ids", "seqs", "workers", "runs")
"""The per-row arrays of :class:`Demonstrations`."""


def iter_demonstrations(
    paths: Iterable[str | Path], actor: str = "expert", outcomes: Iterable[str] | None = None, block_rows: int = 8192
) -> Iterator[Demonstrations]:
    """Blocks of at most ``block_rows`` joined rows, streamed (memory holds the not yet joined batches only).

    An embedding batch and an action batch join on (run, worker, seq) once the observation batch of that
    (run, worker, seq) is recorded too; rows join on env_id, and only rows of that observation batch (same
    env id, episode and step) are kept: an emb and act pair that anyone on the bus can publish, for a seq or
    rows the sim never published, is no demonstration. Batches published twice (failover resends) join once.
    ``outcomes`` keeps only rows of episodes that ended that way.
    """
    files = expand(paths)
    keep = _episode_filter(files, outcomes)
    published: dict[tuple[str, str, int], dict[int, tuple[int, int]]] = {}
    """(run, worker, seq) of each recorded observation batch -> env id -> (episode, step) of its rows."""
    embs: dict[tuple[str, str, int], EmbBatch] = {}
    acts: dict[tuple[str, str, int], ActBatch] = {}
    joined: set[tuple[str, str, int]] = set()
    buf: list[dict[str, np.ndarray]] = []
    rows = 0
    stats = {
        "emb_batches": 0,
        "act_batches": 0,
        "joined_batches": 0,
        "duplicates": 0,
        "rows_filtered": 0,
        "rows_unpublished": 0,
    }
    stream: tuple[str, str, int] | None = None
    """(model, kind, size) of the first joined embedding batch: every joined row must share it."""
    for _rec, m in _decoded(iter_bus(files, ("obs", "emb", "act"))):
        ident: tuple[str, str, int] | None
        if isinstance(m, ObsBatch):
            ident = (m.run, m.worker, m.seq)
            if ident in published or ident in joined:
                continue  # re-published (re-routed, replayed): the same rows
            # Its answers may have been recorded first (another recorder's file): the join below looks.
            published[ident] = {
                int(env): (int(ep), int(step))
                for env, ep, step in zip(m.env_ids, m.episodes, m.episode_steps, strict=True)
            }
        elif isinstance(m, EmbBatch):
            ident = _admit(embs, m, joined, stats, "emb_batches")
        elif isinstance(m, ActBatch) and m.actor == actor:
            ident = _admit(acts, m, joined, stats, "act_batches")
        else:
            continue
        if ident is None:
            continue
        if ident in embs and ident in acts and ident in published:
            e = embs.pop(ident)
            stream = _one_stream(stream, e, files)
            block = _join(e, acts.pop(ident), published.pop(ident), keep, stats)
            joined.add(ident)
            stats["joined_batches"] += 1
            if block is not None:
                buf.append(block)
                rows += len(block["actions"])
            if rows >= block_rows:
                yield _demos(buf, stream, files, stats)
                buf, rows = [], 0
    stats["unjoined_emb_batches"], stats["unjoined_act_batches"] = len(embs), len(acts)
    stats["unpublished_batches"] = sum(1 for ident in embs if ident in acts and ident not in published)
    if stats["unpublished_batches"]:
        log.warning(
            "%s: %d embedding and action batch pairs answer no recorded observation batch (not joined)",
            _named(files),
            stats["unpublished_batches"],
        )
    if buf or stats["joined_batches"] == 0:
        yield _demos(buf, stream, files, stats)


def _one_stream(first: tuple[str, str, int] | None, e: EmbBatch, files: list[Path]) -> tuple[str, str, int]:
    """The stream every joined row shares, or RecordingError: rows of two encoders, kinds or sizes side by
    side would train one policy on embeddings that mean different things (or not stack at all)."""
    this = (e.model, e.kind, int(e.emb.shape[1]))
    if first is not None and this != first:
        raise RecordingError(
            f"{_named(files)}: embeddings of two streams, {_stream(first)} and then "
            f"{_stream(this)} ({e.run}/{e.worker} seq {e.seq}); read each stream's recordings apart, or re-encode "
            "them into one (vlnav reencode)"
        )
    return this


def _stream(s: tuple[str, str, int]) -> str:
    return f"{s[0]}/{s[1]} size {s[2]}"


def _named(files: list[Path]) -> str:
    return str(files[0]) if len(files) == 1 else f"{files[0]} (and {len(files) - 1} more files)"


_Batch = TypeVar("_Batch", EmbBatch, ActBatch)


def _admit(
    table: dict[tuple[str, str, int], _Batch],
    m: _Batch,
    joined: set[tuple[str, str, int]],
    stats: dict[str, int],
    stat: str,
) -> tuple[str, str, int] | None:
    """Keep ``m`` in ``table`` under its (run, worker, seq) and return that, or count it as a duplicate (a
    failover resend) and return None."""
    ident = (m.run, m.worker, m.seq)
    stats[stat] += 1
    if ident in joined or ident in table:
        stats["duplicates"] += 1
        return None
    table[ident] = m
    return ident


def _join(
    e: EmbBatch,
    a: ActBatch,
    obs_rows: dict[int, tuple[int, int]],
    keep: set[tuple[str, int]] | None,
    stats: dict[str, int],
) -> dict[str, np.ndarray] | None:
    pos = {int(env): i for i, env in enumerate(a.env_ids)}
    erows = [i for i, env in enumerate(e.env_ids) if int(env) in pos]
    published = [i for i in erows if obs_rows.get(int(e.env_ids[i])) == (int(e.episodes[i]), int(e.episode_steps[i]))]
    stats["rows_unpublished"] += len(erows) - len(published)
    erows = published
    if keep is not None:
        before = len(erows)
        erows = [i for i in erows if (e.run, int(e.episodes[i])) in keep]
        stats["rows_filtered"] += before - len(erows)
    if not erows:
        return None
    idx = np.asarray(erows)
    arows = np.asarray([pos[int(e.env_ids[i])] for i in erows])
    return {
        "emb": e.emb[idx],
        "actions": a.actions[arows].astype(np.float32),
        "episodes": e.episodes[idx],
        "episode_steps": e.episode_steps[idx],
        "env_ids": e.env_ids[idx],
        "seqs": np.full(len(idx), e.seq, dtype=np.int64),
        "workers": np.full(len(idx), e.worker, dtype=object),
        "runs": np.full(len(idx), e.run, dtype=object),
    }


def _demos(
    buf: list[dict[str, np.ndarray]], stream: tuple[str, str, int] | None, files: list[Path], stats: dict[str, int]
) -> Demonstrations:
    if not buf:
        empty = {
            "emb": np.zeros((0, 0), np.float32),
            "actions": np.zeros((0, 2), np.float32),
            "workers": np.zeros(0, dtype=object),
            "runs": np.zeros(0, dtype=object),
        }
        arrays = {n: empty.get(n, np.zeros(0, np.int64)) for n in ROW_FIELDS}
    else:
        arrays = {n: np.concatenate([b[n] for b in buf]) for n in ROW_FIELDS}
    arrays["episodes"] = arrays["episodes"].astype(np.int64)
    model, kind = stream[:2] if stream is not None else (None, None)
    return Demonstrations(**arrays, model=model, embedding_kind=kind, files=[str(f) for f in files], stats=dict(stats))


def load(
    paths: str | Path | Iterable[str | Path], actor: str = "expert", outcomes: Iterable[str] | None = None
) -> Demonstrations:
    """Every joined row of the recordings in memory (see :func:`iter_demonstrations`), in canonical order
    (:func:`canonical_order`)."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    blocks = list(iter_demonstrations(paths, actor=actor, outcomes=outcomes))
    last = blocks[-1]
    filled = [b for b in blocks if len(b)] or [last]
    arrays = {n: np.concatenate([getattr(b, n) for b in filled]) for n in ROW_FIELDS}
    order = canonical_order(arrays["runs"], arrays["episodes"], arrays["episode_steps"], arrays["env_ids"])
    arrays = {n: a[order] for n, a in arrays.items()}
    return Demonstrations(
        **arrays, model=last.model, embedding_kind=last.embedding_kind, files=last.files, stats=last.stats
    )


def canonical_order(runs: np.ndarray, episodes: np.ndarray, steps: np.ndarray, env_ids: np.ndarray) -> np.ndarray:
    """Row indices sorted by (run, episode, step, env): the order a recording's rows train in, whatever order
    the workers' batches arrived in (another interleave of two workers must give the same minibatches)."""
    if len(episodes) == 0:
        return np.zeros(0, dtype=np.int64)
    run_codes = np.unique(runs.astype(str), return_inverse=True)[1]
    return np.lexsort((env_ids, steps, episodes, run_codes))


# --- observations ----------------------------------------------------------------------------------


def iter_observations(
    paths: Iterable[str | Path], outcomes: Iterable[str] | None = None, with_records: bool = False
) -> Iterator[Any]:
    """Observation batches (images, instructions, state, ids), each (run, worker, seq) once, in file order.

    With ``outcomes``, rows of other episodes are removed (batches left empty are skipped). With
    ``with_records``, yields (BusRecord, ObsBatch) pairs so callers can keep the exact payload.
    """
    files = expand(paths)
    keep = _episode_filter(files, outcomes)
    seen: set[tuple[str, str, int]] = set()
    for rec, m in _decoded(iter_bus(files, ("obs",))):
        if not isinstance(m, ObsBatch):
            continue
        ident = (m.run, m.worker, m.seq)
        if ident in seen:
            continue
        seen.add(ident)
        if keep is not None:
            rows = [i for i, ep in enumerate(m.episodes) if (m.run, int(ep)) in keep]
            if not rows:
                continue
            if len(rows) < len(m.env_ids):
                m = _select_rows(m, np.asarray(rows))
        yield (rec, m) if with_records else m


class _OfWorker(Protocol):
    worker: str


_Item = TypeVar("_Item", bound=_OfWorker)


def episode_rows(
    paths: Iterable[str | Path], items: Mapping[tuple[str, int], _Item]
) -> Iterator[tuple[ObsBatch, int, _Item, int]]:
    """(batch, row, item, episode step) for each recorded observation row of an episode of ``items`` ((run,
    episode) -> the caller's item, whose ``worker`` must be the row's: an episode index is per run, and
    another worker's batch under the same index is another episode), in file order."""
    for obs in iter_observations(paths):
        for row, episode in enumerate(obs.episodes):
            item = items.get((obs.run, int(episode)))
            if item is not None and obs.worker == item.worker:
                yield obs, row, item, int(obs.episode_steps[row])


def _select_rows(m: ObsBatch, idx: np.ndarray) -> ObsBatch:
    return ObsBatch(
        run=m.run,
        worker=m.worker,
        seq=m.seq,
        driver=m.driver,
        profile=m.profile,
        env_ids=m.env_ids[idx],
        episodes=m.episodes[idx],
        episode_steps=m.episode_steps[idx],
        targets=m.targets[idx],
        state=m.state[idx],
        instructions=[m.instructions[i] for i in idx],
        images=None if m.images is None else m.images[idx],
        t_ns=m.t_ns,
    )
