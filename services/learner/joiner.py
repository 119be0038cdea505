"""Pairs embedding batches with the expert's action batches of the same step, by (worker, seq, env_id).

The two halves of a training sample travel on different keys from different processes (encoder and
expert), so they arrive in any order, sometimes twice (a sim worker re-publishes a batch when its encoder
disappears; the expert answers every copy) and sometimes never (a process died). The joiner keeps each
half until its partner comes, joins row by row on env_id, and counts everything it could not use. Memory
is bounded: at most ``max_pending`` halves (and ``max_pending_bytes`` of arrays) wait, and ``remember_joined``
finished (worker, seq) pairs are remembered to recognise late duplicates.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from vlnav.common.messages import ActBatch, EmbBatch
from vlnav.services.learner.config import JoinConfig

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class JoinedBatch:
    """The rows of one step's embedding batch that have an expert action, with those actions in the same order."""

    embedded: EmbBatch
    """The embedding batch, cut to the joined rows (float32 embeddings)."""
    actions: np.ndarray
    """[n, 2] expert actions of the same env ids."""
    t_act_ns: int
    """When the action batch was published (wall clock, ns)."""

    @property
    def t_ready_ns(self) -> int:
        """When the sample could first have been joined: the later of the two publications."""
        return max(self.embedded.t_ns, self.t_act_ns)


COUNTERS = (
    "emb_received",
    "act_received",
    "joined_batches",
    "joined_rows",
    "duplicate_emb",
    "duplicate_act",
    "late_emb",
    "late_act",
    "missing_emb",
    "missing_act",
    "unmatched_rows",
)


class StreamJoiner:
    """Joins :class:`EmbBatch` with :class:`ActBatch` halves; see the module docstring.

    Counters (``.counters``):
        emb_received / act_received: halves offered.
        joined_batches / joined_rows: pairs completed, and rows with both halves.
        duplicate_emb / duplicate_act: a second copy of a half that is still waiting or already joined.
        late_emb / late_act: a half whose partner was given up on before it came.
        missing_emb / missing_act: halves given up on (timeout or capacity) because the named half
            (emb or act) never came.
        unmatched_rows: rows present in only one half of a completed pair (env ids that differ).
    """

    def __init__(self, cfg: JoinConfig | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg or JoinConfig()
        self._clock = clock
        # (worker, seq) -> (arrival time, EmbBatch | None, ActBatch | None); insertion order = arrival order.
        self._pending: OrderedDict[tuple[str, int], tuple[float, EmbBatch | None, ActBatch | None]] = OrderedDict()
        # (worker, seq) -> True when joined, False when given up on; bounded, oldest forgotten first.
        self._done: OrderedDict[tuple[str, int], bool] = OrderedDict()
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.pending_bytes = 0

    def pending(self) -> int:
        """Halves waiting for their partner."""
        return len(self._pending)

    def add_emb(self, msg: EmbBatch) -> JoinedBatch | None:
        """Offer an embedding batch; returns the joined batch when its action half was already here."""
        self.counters["emb_received"] += 1
        return self._add((msg.worker, msg.seq), emb=msg)

    def add_act(self, msg: ActBatch) -> JoinedBatch | None:
        """Offer an expert action batch; returns the joined batch when its embedding half was already here."""
        self.counters["act_received"] += 1
        return self._add((msg.worker, msg.seq), act=msg)

    def expire(self) -> int:
        """Give up on halves older than ``pending_timeout_s``; returns how many were dropped."""
        if self.cfg.pending_timeout_s <= 0:
            return 0
        deadline = self._clock() - self.cfg.pending_timeout_s
        dropped = 0
        while self._pending:
            key, (t, _, _) = next(iter(self._pending.items()))
            if t > deadline:
                break
            self._give_up(key)
            dropped += 1
        return dropped

    # --- internals ---------------------------------------------------------------------------------

    def _add(
        self, key: tuple[str, int], emb: EmbBatch | None = None, act: ActBatch | None = None
    ) -> JoinedBatch | None:
        half = "emb" if emb is not None else "act"
        if key in self._done:
            self.counters[("duplicate_" if self._done[key] else "late_") + half] += 1
            return None
        entry = self._pending.get(key)
        if entry is None:
            self._pending[key] = (self._clock(), emb, act)
            self.pending_bytes += _nbytes(emb, act)
            while len(self._pending) > self.cfg.max_pending or (
                self.pending_bytes > self.cfg.max_pending_bytes and len(self._pending) > 1
            ):
                self._give_up(next(iter(self._pending)))
            return None
        t, have_emb, have_act = entry
        if (emb is not None and have_emb is not None) or (act is not None and have_act is not None):
            self.counters["duplicate_" + half] += 1
            return None
        del self._pending[key]
        self.pending_bytes -= _nbytes(have_emb, have_act)
        self._remember(key, True)
        emb, act = emb or have_emb, act or have_act
        assert emb is not None and act is not None  # one half came now, the other was pending
        return self._join(emb, act)

    def _give_up(self, key: tuple[str, int]) -> None:
        _, emb, act = self._pending.pop(key)
        self.pending_bytes -= _nbytes(emb, act)
        self.counters["missing_act" if emb is not None else "missing_emb"] += 1
        self._remember(key, False)

    def _remember(self, key: tuple[str, int], joined: bool) -> None:
        self._done[key] = joined
        while len(self._done) > self.cfg.remember_joined:
            self._done.popitem(last=False)

    def _join(self, emb: EmbBatch, act: ActBatch) -> JoinedBatch | None:
        self.counters["joined_batches"] += 1
        if np.array_equal(emb.env_ids, act.env_ids):
            rows_emb = np.arange(len(emb.env_ids))
            rows_act = rows_emb
        else:
            # Same step, different rows (should not happen with the contract, but a mixed-up worker must
            # not poison the buffer): keep the env ids both halves have, in the embedding batch's order.
            common, rows_emb, rows_act = np.intersect1d(emb.env_ids, act.env_ids, return_indices=True)
            order = np.argsort(rows_emb)
            rows_emb, rows_act = rows_emb[order], rows_act[order]
            unmatched = len(emb.env_ids) + len(act.env_ids) - 2 * len(common)
            self.counters["unmatched_rows"] += unmatched
            logger.debug("(%s, %d): %d rows in only one half", emb.worker, emb.seq, unmatched)
            if len(common) == 0:
                return None
        self.counters["joined_rows"] += len(rows_emb)
        joined = replace(
            emb,
            env_ids=np.asarray(emb.env_ids[rows_emb], dtype=np.int64),
            episodes=np.asarray(emb.episodes[rows_emb], dtype=np.int64),
            episode_steps=np.asarray(emb.episode_steps[rows_emb], dtype=np.int64),
            emb=np.asarray(emb.emb[rows_emb], dtype=np.float32),
        )
        return JoinedBatch(joined, np.asarray(act.actions[rows_act], dtype=np.float32), act.t_ns)


def _nbytes(emb: EmbBatch | None, act: ActBatch | None) -> int:
    if emb is not None:
        return emb.emb.nbytes
    assert act is not None  # a pending entry holds one half or the other
    return act.actions.nbytes
