"""`vlnav learner serve`: subscribes keys.emb_all(run) and keys.act_all(run, expert), trains online, and
publishes PolicyUpdate on keys.policy(run) every ``publish_every_steps`` steps and at the end.

Late joiners: the same key has a queryable that answers with the latest PolicyUpdate, so a student that
starts after a publication asks for it instead of waiting for the next one.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from vlnav.common import bus, drain, keys
from vlnav.common.messages import ActBatch, EmbBatch
from vlnav.common.node import Node, open_node
from vlnav.services.learner.checkpoint import check_destination, save_checkpoint, to_policy_update
from vlnav.services.learner.config import LearnerConfig
from vlnav.services.learner.joiner import StreamJoiner
from vlnav.services.learner.model import BCPolicy
from vlnav.services.learner.online import OnlineTrainer, warm_up

logger = logging.getLogger(__name__)

_POLL_S = 0.01
_DRAIN_MAX = 64  # messages taken per loop turn, so training steps interleave with a busy stream
FINAL_RECORDED_S = 2.0
"""How long the learner waits, before it closes, for the run's recorders to confirm its last policy."""


@dataclass
class LearnerResult:
    """What one ``run`` did."""

    stats: dict[str, Any]
    join: dict[str, Any]
    published_versions: list[int]


def run(cfg: LearnerConfig, bus_cfg: bus.BusConfig, stop: threading.Event) -> LearnerResult:
    """Learn until ``stop`` is set, ``max_steps`` are done or the stream has been idle ``idle_exit_s``.

    Raises:
        CheckpointError: ``cfg.out`` holds something that is not a checkpoint (checked before learning).
    """
    if cfg.out is not None:
        check_destination(cfg.out)
    cfg.apply_threads()
    warm_up()  # before the token appears: a stop signal then never waits for torch's first-use imports
    trainer = OnlineTrainer(cfg)
    seed_trainer(cfg, trainer)  # before the token too: whoever waits for the learner gets it seeded
    joiner = StreamJoiner(cfg.join)
    latest = _Latest()
    published: list[int] = []

    def info() -> dict[str, Any]:
        return {**trainer.stats(), "join": dict(joiner.counters), "pending": joiner.pending()}

    with open_node(
        bus_cfg, cfg.run, "learner", cfg.ident, stop=stop, counters=("malformed",), info=info, logger=logger
    ) as node:
        policy_key = keys.policy(cfg.run)
        node.publisher(policy_key)
        queryable = node.session.declare_queryable(policy_key, latest.answer)
        emb_in = node.inbox(keys.emb_all(cfg.run), maxsize=cfg.inbox_size)
        act_in = node.inbox(keys.act_all(cfg.run, cfg.expert_actor), maxsize=cfg.inbox_size)
        node.announce()
        try:
            logger.info("learning on run %s from actor %s", cfg.run, cfg.expert_actor)
            while not stop.is_set():
                got = _drain(node, emb_in, act_in, joiner, trainer, wait_s=0 if trainer.can_step() else _POLL_S)
                joiner.expire()
                if trainer.can_step():
                    trainer.step()
                    if trainer.should_publish():
                        _publish(node, cfg, trainer, latest, published)
                if cfg.max_steps and trainer.steps >= cfg.max_steps:
                    logger.info("reached max_steps %d", cfg.max_steps)
                    break
                if (
                    not got
                    and cfg.idle_exit_s
                    and trainer.rows_received
                    and time.monotonic() - trainer.t_last_sample > cfg.idle_exit_s
                ):
                    logger.info("no new samples for %.1f s: stopping", cfg.idle_exit_s)
                    break
            if not trainer.steps and trainer.initialised_from is not None and latest.policy is None:
                # No new data trained on: the policy it started from is still its policy.
                _publish(node, cfg, trainer, latest, published, final=True)
            elif not trainer.steps:
                logger.warning(
                    "stopping before any training step (%d samples, %d needed): nothing to publish",
                    trainer.rows_received,
                    cfg.min_samples,
                )
            elif latest.step != trainer.steps or latest.rows != trainer.rows_received:
                # Rows that came after the last step (a validation episode gives no budget) still belong in the
                # final policy's account of its data: same weights, a final version that counts them.
                _publish(node, cfg, trainer, latest, published, final=True)
            if cfg.out is not None and latest.policy is not None:
                save_checkpoint(cfg.out, *latest.policy)
            if published:
                _confirm_recorded(node, cfg.run, published[-1])
        finally:
            queryable.undeclare()
        stats = node.stats()
    logger.info("learner done: %s", {k: v for k, v in stats.items() if k != "join"})
    logger.info("join counters: %s", joiner.counters)
    return LearnerResult(stats=stats, join=dict(joiner.counters), published_versions=published)


def seed_trainer(cfg: LearnerConfig, trainer: OnlineTrainer) -> None:
    """Start from ``cfg.init_checkpoint`` and fill the buffer from ``cfg.prefill`` (the dataset reader of
    `vlnav learner train`: every expert label of the recordings).

    Raises:
        CheckpointError: the checkpoint cannot be read, or its architecture is not the online learner's.
        DataError: the prefill data cannot be read, or does not fit the checkpoint.
    """
    from vlnav.services.learner import data as data_mod
    from vlnav.services.learner.checkpoint import CheckpointError, load_checkpoint

    if cfg.init_checkpoint is not None:
        model, meta = load_checkpoint(cfg.init_checkpoint)
        try:
            trainer.initialise(model, meta, str(cfg.init_checkpoint))
        except ValueError as exc:
            raise CheckpointError(str(exc)) from None
        logger.info("starting from %s (policy v%d)", cfg.init_checkpoint, meta["policy_version"])
    if cfg.prefill:
        ds = data_mod.load(list(cfg.prefill), actor=cfg.expert_actor)
        if not ds.model:
            raise data_mod.DataError(f"the prefill data does not name its encoder: {ds.files}")
        try:
            n = trainer.prefill(ds.emb, ds.actions, ds.episodes, ds.model, ds.embedding_kind or "joint")
        except ValueError as exc:
            raise data_mod.DataError(str(exc)) from None
        logger.info("buffer prefilled with %d rows from %d files", n, len(ds.files))


# --- helpers -------------------------------------------------------------------------------------


class _Latest:
    """The newest PolicyUpdate payload, answered to queries on keys.policy(run)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._payload: bytes | None = None
        self.step = -1
        """Optimiser step of the newest publication."""
        self.rows = -1
        """Streamed rows the newest publication's metadata counts."""
        self.policy: tuple[BCPolicy, dict[str, Any]] | None = None
        """(BCPolicy, meta) of the newest publication."""

    def set(self, payload: bytes, step: int, rows: int, policy: tuple[BCPolicy, dict[str, Any]]) -> None:
        with self._lock:
            self._payload = payload
        self.step, self.rows = step, rows
        self.policy = policy

    def answer(self, query: zenoh.Query) -> None:
        with self._lock:
            payload = self._payload
        if payload is not None:
            query.reply(query.key_expr, payload)


def _drain(
    node: Node, emb_in: bus.Inbox, act_in: bus.Inbox, joiner: StreamJoiner, trainer: OnlineTrainer, wait_s: float
) -> int:
    """Feed the joiner up to _DRAIN_MAX messages, the two streams alternately; the first embedding batch may
    be waited for ``wait_s``. Returns how many well-formed messages were taken."""
    got = 0
    first = node.take(emb_in, EmbBatch, wait_s)
    pending: list[EmbBatch | ActBatch] = [first] if first is not None else []
    while got < _DRAIN_MAX:
        if not pending:
            pending = [m for m in (node.take(act_in, ActBatch, 0.0), node.take(emb_in, EmbBatch, 0.0)) if m is not None]
            if not pending:
                break
        msg = pending.pop(0)
        got += 1
        joined = joiner.add_emb(msg) if isinstance(msg, EmbBatch) else joiner.add_act(msg)
        if joined is not None:
            trainer.add(joined)
    return got


def _confirm_recorded(node: Node, run: str, version: int) -> None:
    """Wait (briefly) until every live recorder of the run has written policy ``version``: a put is only
    handed to zenoh, and a session that closes at once can lose it (the final policy of a stopped learner
    never reached a recorder that kept running)."""
    result = drain.request_flush(
        node.session, run, drain.FlushRequest(policy_version=version, timeout_s=FINAL_RECORDED_S)
    )
    if result.replies and not result.complete:
        logger.warning("policy v%d not confirmed by the recorder(s): %s", version, "; ".join(result.missing()))
    elif result.replies:
        logger.info("policy v%d recorded by %s", version, ", ".join(sorted(result.replies)))


def _publish(
    node: Node, cfg: LearnerConfig, trainer: OnlineTrainer, latest: _Latest, published: list[int], final: bool = False
) -> None:
    policy, meta = trainer.snapshot(final=final)
    payload = to_policy_update(cfg.run, policy, meta).encode()
    node.put(keys.policy(cfg.run), payload)
    latest.set(payload, trainer.steps, trainer.rows_received, (policy, meta))
    published.append(trainer.version)
    logger.info(
        "published policy v%d%s: step %d, train loss %.5f, val loss %s, %d samples",
        trainer.version,
        " (final)" if final else "",
        trainer.steps,
        trainer.last_loss,
        "n/a" if trainer.last_val_loss is None else f"{trainer.last_val_loss:.5f}",
        trainer.rows_received,
    )
