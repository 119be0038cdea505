"""The evaluator: collects the end events of episodes 0..N-1 of one run and seed from `keys.episode_all(run)`.

Starting what an evaluation needs when nothing runs is the stack's job (services/stack/evaluate.py). Records
are keyed by (seed, episode), so the result does not depend on how many workers or envs produced them.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from typing import Any

from common import bus, keys
from common.errors import RuntimeFailure
from common.messages import EpisodeEvent, MessageError, decode
from common.vocab import Outcome

log = logging.getLogger(__name__)

Progress = Callable[[int, int, int], None]
"""progress(episodes done, episodes wanted, successes so far)."""


class EvaluationError(RuntimeFailure):
    """The evaluation could not finish (timeout, a service died); the message says what is missing."""


class EpisodeCollector:
    """Subscribes to a run's episode events and keeps the first end event of each wanted episode."""

    def __init__(self, session, run: str, driver: str, seed: int, episodes: int) -> None:
        self.run, self.driver, self.seed, self.episodes = run, driver, seed, episodes
        self.records: dict[int, dict[str, Any]] = {}
        self.counts: Counter[str] = Counter()
        self._inbox = bus.Inbox(session, keys.episode_all(run))

    def drain(self, timeout_s: float) -> int:
        """Handle what arrives within ``timeout_s`` (returns at the first quiet moment after one sample);
        returns how many new wanted episodes ended."""
        new = 0
        item = self._inbox.get(timeout=timeout_s)
        while item is not None:
            new += self._handle(item.payload)
            item = self._inbox.get_nowait()
        return new

    def _handle(self, payload: bytes) -> int:
        try:
            ev = decode(payload, expect=EpisodeEvent)
        except MessageError as exc:
            self.counts["bad"] += 1
            log.warning("ignored a malformed episode event: %s", exc)
            return 0
        if ev.event != "end":
            self.counts["start"] += 1
            return 0
        if ev.driver != self.driver or ev.seed != self.seed or not 0 <= ev.episode < self.episodes:
            self.counts["other"] += 1
            return 0
        if ev.episode in self.records:
            self.counts["duplicate"] += 1
            return 0
        self.records[ev.episode] = ev.to_record()
        return 1

    @property
    def done(self) -> bool:
        return len(self.records) >= self.episodes

    @property
    def successes(self) -> int:
        return sum(r["outcome"] == Outcome.SUCCESS for r in self.records.values())

    def missing(self) -> list[int]:
        return [e for e in range(self.episodes) if e not in self.records]

    def sorted_records(self) -> list[dict[str, Any]]:
        return [self.records[e] for e in sorted(self.records)]

    def close(self) -> None:
        self._inbox.close()
