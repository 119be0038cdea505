"""The evaluator: collects the end events of episodes 0..N-1 of one run and seed from `keys.episode_all(run)`.

When no sim worker of the run is alive it starts what the evaluation needs (sim workers, the driving actor,
for a student also an encoder) as child processes on the embedded mesh, and stops them afterwards; against a
running cluster it only listens. Records are keyed by (seed, episode), so the result does not depend on how
many workers or envs produced them.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any, Callable

from common import bus, keys
from common.messages import EpisodeEvent, MessageError, decode
from services.evaluator import stack
from services.evaluator.config import EvalConfig
from services.evaluator.launcher import LaunchError, Launcher

log = logging.getLogger(__name__)

Progress = Callable[[int, int, int], None]
"""progress(episodes done, episodes wanted, successes so far)."""


class EvaluationError(RuntimeError):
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
        return sum(r["outcome"] == "success" for r in self.records.values())

    def missing(self) -> list[int]:
        return [e for e in range(self.episodes) if e not in self.records]

    def sorted_records(self) -> list[dict[str, Any]]:
        return [self.records[e] for e in sorted(self.records)]

    def close(self) -> None:
        self._inbox.close()


def start_actor(launcher: Launcher, session, cfg: EvalConfig, stop: threading.Event | None = None) -> None:
    """Start (and wait for) the driving actor of ``cfg`` and, for a student, its encoder."""
    if cfg.driver == "expert":
        launcher.start_vlnav(f"{cfg.run}-expert", *stack.expert_args(cfg.run, cfg.expert_policy,
                                                                      cfg.expert_checkpoint, cfg.profile),
                             service="expert")
        launcher.wait_alive(session, cfg.run, "expert", 1, cfg.start_timeout_s, stop)
        return
    if not cfg.checkpoint:
        raise EvaluationError("an embedded student evaluation needs --checkpoint (a BC checkpoint)")
    if not Path(cfg.checkpoint).exists():
        raise EvaluationError(f"student checkpoint not found: {cfg.checkpoint!r}")
    launcher.start_vlnav(f"{cfg.run}-encoder", *stack.encoder_args(cfg.run, cfg.model, "enc0", cfg.emb_kind),
                         service="encoder")
    launcher.start_vlnav(f"{cfg.run}-student", *stack.student_args(cfg.run, cfg.checkpoint), service="student")
    launcher.wait_alive(session, cfg.run, "encoder", 1, cfg.start_timeout_s, stop)
    launcher.wait_alive(session, cfg.run, "student", 1, cfg.start_timeout_s, stop)


def sim_spec(cfg: EvalConfig) -> stack.SimSpec:
    # The expert reads privileged state only: no rendering or encoding needed for it.
    return stack.SimSpec(run=cfg.run, driver=cfg.driver, episodes=cfg.episodes, seed=cfg.seed, profile=cfg.profile,
                         workers=cfg.workers, envs=cfg.envs,
                         obs_mode="state" if cfg.driver == "expert" else "pixels",
                         evaluation=True, prompt_style=cfg.prompt_style)


def evaluate(session, cfg: EvalConfig, stop: threading.Event, launcher: Launcher | None = None,
             progress: Progress | None = None) -> list[dict[str, Any]]:
    """Episode records of episodes 0..cfg.episodes-1 (sorted by episode), starting services if needed.

    ``session`` must be the hub of ``launcher``'s mesh when services are started. Embedded children started
    here are stopped before returning, whatever happens.
    """
    collector = EpisodeCollector(session, cfg.run, cfg.driver, cfg.seed, cfg.episodes)
    # Declared once the collector listens: workers started with `--wait-for evaluator/<driver>` begin then.
    presence = bus.Presence(session, cfg.run, "evaluator", cfg.driver,
                            stats=lambda: {"ended": len(collector.records), "episodes": cfg.episodes})
    started: list[str] = []
    try:
        embedded = cfg.embedded == "always" or (
            cfg.embedded == "auto" and not bus.alive(session, cfg.run, "sim", timeout_s=1.0))
        if embedded:
            if launcher is None:
                raise EvaluationError("no sim worker is alive for run %r and no launcher was given" % cfg.run)
            before = set(launcher.children)
            start_actor(launcher, session, cfg, stop)
            spec = sim_spec(cfg)
            for i in range(cfg.workers):
                launcher.start_vlnav(f"{cfg.run}-sim{i}", *stack.sim_args(spec, i), service="sim")
            started = [n for n in launcher.children if n not in before]
            log.info("evaluation %s: started %s", cfg.run, ", ".join(started))
        else:
            log.info("evaluation %s: using the running services (no embedded start)", cfg.run)
        _wait(collector, cfg, stop, launcher, started, progress)
    except LaunchError as exc:
        raise EvaluationError(str(exc)) from None
    finally:
        presence.close()
        collector.close()
        if launcher is not None and started:
            launcher.stop(started)
    if collector.counts["duplicate"]:
        log.info("ignored %d duplicate end events", collector.counts["duplicate"])
    return collector.sorted_records()


def _wait(collector: EpisodeCollector, cfg: EvalConfig, stop: threading.Event, launcher: Launcher | None,
          started: list[str], progress: Progress | None) -> None:
    deadline = time.monotonic() + cfg.timeout_s
    sims = [n for n in started if "-sim" in n]
    while not collector.done:
        if stop.is_set():
            raise EvaluationError(f"stopped with {len(collector.records)}/{cfg.episodes} episodes ended")
        if time.monotonic() > deadline:
            raise EvaluationError(f"timed out after {cfg.timeout_s:.0f} s: {len(collector.records)}/"
                                  f"{cfg.episodes} episodes ended; missing {collector.missing()[:10]}")
        if collector.drain(0.5) and progress is not None:
            progress(len(collector.records), cfg.episodes, collector.successes)
        if launcher is not None and started:
            launcher.check(started)
            if sims and all(not launcher.children[n].alive() for n in sims if n in launcher.children):
                # Every worker exited cleanly: its last events are already in flight; take them, then judge.
                collector.drain(1.0)
                if not collector.done:
                    raise EvaluationError(f"sim workers finished but episodes {collector.missing()[:10]} never "
                                          "ended (lost events?)")
