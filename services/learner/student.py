"""`vlnav student`: answers every EmbBatch of keys.emb_all(run) with an ActBatch on keys.act(run, actor,
worker) carrying the acting policy's version (common.node.run_actor); with ``follow`` it also subscribes
keys.policy(follow) and swaps new versions in between two batches, so no step goes unanswered.

A policy acts only on the embeddings it was trained for: the first batch of each (model id, embedding
size, embedding kind) is checked against what the checkpoint records, and a mismatch stops the student with
:class:`CheckpointMismatchError` (a wrong encoder gives plausible-looking but meaningless actions). A
followed update that does not fit the stream already seen is refused and the current policy kept.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from vlnav.common import bus, keys
from vlnav.common import node as node_mod
from vlnav.common.errors import RuntimeFailure
from vlnav.common.messages import ActBatch, EmbBatch, MessageError, PolicyUpdate, decode
from vlnav.services.learner.checkpoint import CheckpointError, check_compatible, from_policy_update, load_checkpoint
from vlnav.services.learner.config import StudentConfig
from vlnav.services.learner.context import Memory
from vlnav.services.learner.model import BCPolicy

logger = logging.getLogger(__name__)

COUNTERS = ("received", "answered", "answered_rows", "malformed", "swaps", "refused_updates", "stale_updates")
"""The node's counters (`vlnav status`): received and answered embedding batches (run_actor counts them),
rows answered, malformed messages (embeddings, policy updates, worker ids no key can hold), and what became
of followed policy updates."""


POLICY_CALL_ROWS = 32
"""Rows of every policy call (padded): a row's action is then the same bits whatever else its batch held,
so a student's episodes repeat however the workers' batches were formed (cheap for a 256-256 MLP)."""


class NoPolicyError(RuntimeFailure):
    """Following with no checkpoint, no policy came within ``first_policy_timeout_s``."""


@dataclass
class Acting:
    """The policy in use and what it was checked against."""

    model: BCPolicy
    meta: dict[str, Any]
    source: str
    checked: set[tuple[str, int, str]] = field(default_factory=set)
    """(model, dim, embedding kind) of the streams this policy was found compatible with."""

    @property
    def version(self) -> int:
        return self.meta["policy_version"]


def run(cfg: StudentConfig, bus_cfg: bus.BusConfig, stop: threading.Event) -> dict[str, Any]:
    """Answer embedding batches until ``stop`` is set; returns what `vlnav status` showed last (the node's
    counters, ``dropped_batches``, ``versions``, ``policy_version``, ``actor``).

    Raises:
        CheckpointError: the checkpoint cannot be read.
        CheckpointMismatchError: the stream's encoder, embedding size or kind differs from the policy's.
        NoPolicyError: following, with no checkpoint, and no policy came within ``first_policy_timeout_s``.
    """
    cfg.apply_threads()
    acting = None  # read before joining the bus: an unreadable checkpoint fails at once
    if cfg.checkpoint is not None:
        acting = _acting(*load_checkpoint(cfg.checkpoint), str(cfg.checkpoint), cfg.device)
    student: Student  # info is asked for once run_actor has announced the student, so after it exists
    with node_mod.open_node(
        bus_cfg, cfg.run, "student", cfg.ident, stop=stop, logger=logger, counters=COUNTERS, info=lambda: student.info()
    ) as node:
        student = Student(cfg, node, acting)
        refuse_rival_students(node, cfg.actor)
        # drop_oldest, not block: a driving sim worker has few batches outstanding and re-publishes one left
        # unanswered, while a blocked student would stall the encoders' must-arrive publishers, and with them
        # the learner it is waiting for (a student following a learner on an expert-driven run).
        student.emb_box = node_mod.actor_inbox(node, "emb", maxsize=cfg.inbox_size, overflow="drop_oldest")
        node_mod.run_actor(node, cfg.actor, "emb", student.answer, box=student.emb_box, idle=student.between_batches)
        stats = node.stats()
    logger.info(
        "student done: %d batches answered, %d dropped, versions %s",
        stats["answered"],
        stats["dropped_batches"],
        stats["versions"],
    )
    return stats


def refuse_rival_students(node: node_mod.Node, actor: str) -> None:
    """One student per worker: every student answers every worker's embeddings on keys.act(run, actor,
    worker), so two live students of one actor name (whatever their ids) would race on every batch, and the
    worker would apply whichever answer came first. Raises bus.DuplicateService naming the other one."""
    for run, service, ident in bus.alive(node.session, node.run, "student"):
        if ident == node.ident:
            continue  # the same id: announcing refuses it, with its own message
        rival_actor = None
        for info in bus.query_info(node.session, run):
            if isinstance(info, dict) and (info.get("service"), info.get("id")) == (service, ident):
                stats = info.get("stats")
                rival_actor = stats.get("actor") if isinstance(stats, dict) else None
        if rival_actor in (actor, None):
            who = bus.describe_service(node.session, run, service, ident)
            raise bus.DuplicateService(
                f"student {ident!r} ({who}) already answers as actor {actor!r} in run {run!r}: one student per "
                "worker (both would answer every batch); stop it, or give this one another --actor and its "
                "workers --driver"
            )


class Student:
    """The acting policy, its swaps, and the answers: ``answer`` and ``between_batches`` are run_actor's."""

    def __init__(self, cfg: StudentConfig, node: node_mod.Node, acting: Acting | None) -> None:
        self.cfg, self.node, self.acting = cfg, node, acting
        self.emb_box: bus.Inbox | None = None
        """The embedding inbox (drop-oldest), declared by run(); its drops are counted there."""
        self.seen_stream: set[tuple[str, int, str]] = set()
        """(model, dim, embedding kind) of every embedding stream answered so far: an update must fit all of them."""
        self.versions: dict[int, int] = {}
        self.workers: set[str] = set()
        """Worker ids already known to make valid action keys."""
        self.policy_key = keys.policy(cfg.follow) if cfg.follow else ""
        # declared here, before run_actor announces the student
        self.policy_in = node.inbox(self.policy_key, maxsize=4, overflow="drop_oldest") if cfg.follow else None
        self._asked = cfg.follow is None
        self._t_wait = 0.0
        self.memory = Memory(acting.model.context if acting is not None else 1)
        """Each env's last embeddings, for a policy with memory (services/learner/context.py)."""

    # --- run_actor's callbacks ---------------------------------------------------------------------------

    def between_batches(self) -> float | None:
        """Swap in pending policy updates: the only place the policy changes. Without a policy yet, wait here
        for one, so embeddings stay queued meanwhile (beyond ``inbox_size`` the oldest are dropped)."""
        if not self._asked:  # first call: the embedding inbox exists now, so nothing sent meanwhile is lost
            self._asked = True
            self._swap(self._ask_latest())
            self._t_wait = time.monotonic()
        if self.policy_in is None:
            return None
        while (update := self._take_update(self.policy_in, 0.0)) is not None:
            self._swap(update)
        while self.acting is None and not self.node.stop.is_set():
            timeout = self.cfg.first_policy_timeout_s
            if timeout and time.monotonic() - self._t_wait > timeout:
                raise NoPolicyError(f"no policy on {self.policy_key} within {timeout} s")
            self._swap(self._take_update(self.policy_in, node_mod.POLL_S))
        return None

    def answer(self, _key: str, msg: EmbBatch) -> ActBatch | None:
        """The acting policy's actions for one batch, after checking the stream once per encoder, size and kind
        (a text-only policy fed joint embeddings acts, wrongly, without any other sign)."""
        if self.acting is None:  # stopped while still waiting for a first policy
            return None
        stream = (msg.model, int(msg.emb.shape[1]), msg.kind)
        if stream not in self.acting.checked:
            check_compatible(self.acting.meta, *stream)  # raises CheckpointMismatchError: the student stops
            self.acting.checked.add(stream)
            self.seen_stream.add(stream)
        if msg.worker not in self.workers:
            try:
                keys.act(self.cfg.run, self.cfg.actor, msg.worker)
            except ValueError as exc:  # a worker id that cannot be a key chunk: nobody could read the answer
                self.node.counters["malformed"] += 1
                self.node.limited(
                    "worker", logging.WARNING, "dropping embedding batch of worker %r: %s", msg.worker, exc
                )
                return None
            self.workers.add(msg.worker)
        version = self.acting.version
        self.node.counters["answered_rows"] += len(msg.env_ids)
        self.versions[version] = self.versions.get(version, 0) + 1
        # The batch's run is this run: the node refuses a payload whose run its key does not name.
        model = self.acting.model
        if self.memory.k != model.context:  # a policy update of another context: start its memory afresh
            self.memory = Memory(model.context)
        rows = self.memory.rows(msg.worker, msg.env_ids, msg.episodes, msg.episode_steps, msg.emb)
        actions = model.act(rows, call_rows=POLICY_CALL_ROWS)
        return ActBatch.answering(msg, self.cfg.actor, actions, policy_version=version)

    # --- status -----------------------------------------------------------------------------------------

    @property
    def dropped(self) -> int:
        return self.emb_box.dropped if self.emb_box is not None else 0

    def info(self) -> dict[str, Any]:
        """Beside the counters in `vlnav status` (runs on a zenoh thread: copies, no live dicts)."""
        return {
            "actor": self.cfg.actor,
            "versions": dict(self.versions),
            "dropped_batches": self.dropped,
            "policy_version": None if self.acting is None else self.acting.version,
        }

    # --- policies ---------------------------------------------------------------------------------------

    def _take_update(self, box: bus.Inbox, timeout_s: float) -> PolicyUpdate | None:
        """The next well-formed policy update, or None after ``timeout_s`` (node.receive counts malformed ones)."""
        update: PolicyUpdate | None = self.node.take(box, PolicyUpdate, timeout_s)
        return update

    def _ask_latest(self) -> PolicyUpdate | None:
        """The learner's newest policy, if one answers in time (a late joiner does not wait for the next one)."""
        newest: PolicyUpdate | None = None
        for reply in self.node.session.get(self.policy_key, timeout=self.cfg.latest_query_timeout_s):
            if reply.ok is None:
                continue
            try:
                msg: PolicyUpdate = decode(reply.ok.payload.to_bytes(), expect=PolicyUpdate)
            except MessageError as exc:
                self.node.limited(
                    "reply", logging.WARNING, "unreadable policy reply from %s: %s", reply.ok.key_expr, exc
                )
                continue
            if newest is None or msg.version > newest.version:
                newest = msg
        return newest

    def _swap(self, update: PolicyUpdate | None) -> None:
        """Act with ``update`` when it is newer (or from a restarted learner) and fits the stream seen so far."""
        if update is None:
            return
        counters = self.node.counters
        try:
            model, meta = from_policy_update(update)
            acting = self.acting
            if acting is not None:
                same_learner = meta.get("extra", {}).get("learner_instance") == acting.meta.get("extra", {}).get(
                    "learner_instance"
                )
                if same_learner and meta["policy_version"] <= acting.version:
                    counters["stale_updates"] += 1
                    return
            for stream in self.seen_stream:
                check_compatible(meta, *stream)
        except CheckpointError as exc:  # a mismatch too: the current policy stays
            counters["refused_updates"] += 1
            self.node.limited("refused", logging.ERROR, "refusing policy update v%d: %s", update.version, exc)
            return
        counters["swaps"] += 1
        self.acting = _acting(model, meta, f"{self.policy_key} v{meta['policy_version']}", self.cfg.device)
        self.acting.checked = set(self.seen_stream)


def _acting(model: BCPolicy, meta: dict[str, Any], source: str, device: str) -> Acting:
    model.to(device)
    logger.info(
        "acting with policy v%d from %s (encoder %s, dim %d, kind %s; trained on profile %s, prompt style %s, "
        "instruction update %s)",
        meta["policy_version"],
        source,
        meta["model"],
        meta["embedding_dim"],
        meta["embedding_kind"],
        meta["profile"],
        meta["prompt_style"],
        meta.get("instruction_update", "unrecorded"),
    )
    return Acting(model=model, meta=meta, source=source)
