"""The evaluator: collects the end events of episodes 0..N-1 of one run and seed from `keys.episode_all(run)`.

Starting what an evaluation needs when nothing runs is the stack's job (services/stack/evaluate.py). Records
are keyed by (seed, episode), so the result does not depend on how many workers or envs produced them.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from vlnav.common import keys
from vlnav.common.errors import RuntimeFailure
from vlnav.common.messages import EpisodeEvent
from vlnav.common.node import Counters, Node
from vlnav.common.vocab import Outcome

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

Progress = Callable[[int, int, int], None]
"""progress(episodes done, episodes wanted, successes so far)."""


def progress_of(stage: Any) -> Progress:
    """The collector's progress callback drawn on a ``common.progress.Stage`` (a bar or plain lines)."""

    def update(done: int, total: int, successes: int) -> None:
        stage.update(done, total=total, note=f"{successes}/{done} succeeded")

    return update


class EvaluationError(RuntimeFailure):
    """The evaluation could not finish (timeout, a service died); the message says what is missing."""


class EpisodeCollector:
    """Subscribes to a run's episode events and keeps the first end event of each wanted episode.

    It is the evaluator node of the run (kind ``evaluator``, id the driver): ``announce`` declares its
    liveliness token, which sim workers started with ``--wait-for evaluator/<driver>`` wait for.
    """

    def __init__(self, session: zenoh.Session, run: str, driver: str, seed: int, episodes: int) -> None:
        self.run, self.driver, self.seed, self.episodes = run, driver, seed, episodes
        self.records: dict[int, dict[str, Any]] = {}
        self.node = Node(
            session,
            run,
            "evaluator",
            driver,
            logger=log,
            counters=("start", "other", "duplicate", "malformed"),
            info=lambda: {"ended": len(self.records), "episodes": episodes},
        )
        self._inbox = self.node.inbox(keys.episode_all(run))

    @property
    def counts(self) -> Counters:
        """Events not taken: start events, other drivers/seeds/episodes, duplicates, malformed ones."""
        return self.node.counters

    def announce(self) -> None:
        """Declare the evaluator's liveliness token (call once the subscription is up)."""
        self.node.announce()

    def drain(self, timeout_s: float) -> int:
        """Handle what arrives within ``timeout_s`` (returns at the first quiet moment after one event);
        returns how many new wanted episodes ended."""
        waits = iter((timeout_s,))
        new = 0
        for _key, ev in self.node.receive(self._inbox, EpisodeEvent, lambda: next(waits, 0.0)):
            if ev is None:
                break
            new += self._take(ev)
        return new

    def _take(self, ev: EpisodeEvent) -> int:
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
        self.node.close()
