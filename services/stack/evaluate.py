"""`vlnav evaluate`: an evaluation run against a running cluster, or on services started here for it.

When no sim worker of the run is alive it starts what the evaluation needs (sim workers, the driving actor,
for a student also an encoder) as child processes on the embedded mesh, and stops them afterwards; against a
running cluster it only listens (services.evaluator.service.EpisodeCollector).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vlnav.common import bus, drain
from vlnav.common.errors import UserError
from vlnav.services.evaluator import EpisodeCollector, EvaluationError, Progress
from vlnav.services.stack import description
from vlnav.services.stack.config import EvalConfig, resolve_model
from vlnav.services.stack.launcher import Launcher, LaunchError

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

DRAIN_TIMEOUT_S = 120.0
"""How long a finished run waits for its recorders to confirm every episode is written (an idle-priority
recorder on a saturated host can be far behind)."""
DRAIN_ON_STOP_S = 1.0
"""The same after a stop signal: the process must be gone within 5 s of SIGTERM."""


class EvaluationStopped(EvaluationError):
    """A stop signal ended the evaluation early; ``records`` are the episodes that ended before it."""

    def __init__(self, message: str, records: list[dict[str, Any]]) -> None:
        super().__init__(message)
        self.records = records


class RecordingIncomplete(EvaluationError):
    """A recorder of the run did not confirm that every episode is written; ``records`` are the evaluation's
    own episode records, which do not depend on the recording."""

    records: list[dict[str, Any]] = []


def drain_recorders(
    session: zenoh.Session,
    run: str,
    records: list[dict[str, Any]],
    streams: tuple[str, ...],
    timeout_s: float = DRAIN_TIMEOUT_S,
    expect: list[str] | None = None,
) -> drain.FlushResult:
    """The drain barrier (docs/protocol.md): wait until every recorder of ``run`` (default: those live now)
    has written each episode of ``records`` (both events, one row per step on each of ``streams``) and put it
    on disk; a RecordingIncomplete naming what is missing otherwise. No recorder: nothing to wait for."""
    request = drain.FlushRequest(episodes=drain.episodes_of(records), streams=streams, timeout_s=timeout_s)
    t0 = time.monotonic()
    result = drain.request_flush(session, run, request, expect=expect)
    if not result.replies:
        return result
    if not result.complete:
        missing = result.missing()
        raise RecordingIncomplete(
            f"run {run}: the recorder did not confirm every episode within {timeout_s:.0f} s: "
            f"{len(missing)} missing, e.g. {'; '.join(missing[:5])}"
        )
    log.info(
        "run %s: recorder(s) %s confirmed %d episodes on disk in %.2f s",
        run,
        ", ".join(sorted(result.replies)),
        len(records),
        time.monotonic() - t0,
    )
    return result


def streams_of(cfg: EvalConfig) -> tuple[str, ...]:
    """The row streams the recording of an evaluation must hold: observations, the driver's actions, and for a
    student (pixels mode) the embeddings."""
    return drain.streams_of(cfg.driver, pixels=cfg.driver == "student")


def embedded_stack(cfg: EvalConfig) -> tuple[list[description.Service], list[description.Service]]:
    """(actors, sim workers) an embedded evaluation starts; a UserError, before anything starts, when a student
    has no readable checkpoint or its encoder cannot load here.

    The student's encoder, embedding kind, profile and prompt style are the checkpoint's unless given (and then
    they must agree): EvalConfig settles them when it is built (services/learner/facts.py)."""
    check_embedded(cfg)
    return description.evaluation(cfg)


def check_embedded(cfg: EvalConfig) -> None:
    """A UserError when an embedded evaluation of ``cfg`` cannot start: a student without a readable checkpoint
    or whose encoder cannot load here (`vlnav evaluate` asks before it makes its run folder or shows progress)."""
    if cfg.driver == "student":
        if cfg.checkpoint is None:
            raise UserError("an embedded student evaluation needs --checkpoint (a BC checkpoint)")
        if not Path(cfg.checkpoint).exists():
            raise UserError(f"student checkpoint not found: {str(cfg.checkpoint)!r}")
        from vlnav.services.learner import load_checkpoint

        load_checkpoint(cfg.checkpoint)  # a broken checkpoint is named now, not by the student 20 s later
        assert cfg.model is not None  # settled by EvalConfig
        resolve_model(cfg.model)


def start_actors(
    launcher: Launcher,
    session: zenoh.Session,
    cfg: EvalConfig,
    actors: list[description.Service],
    stop: threading.Event | None = None,
) -> None:
    """Start (and wait for) the driving actor of ``cfg`` and, for a student, its encoder."""
    for svc in actors:
        launcher.start_service(svc)
    for svc in actors:
        # Watch this stack's own child: other evaluations may share the launcher, and theirs end as they finish.
        assert svc.kind is not None  # an actor declares a token
        launcher.wait_alive(session, cfg.run, svc.kind, 1, cfg.start_timeout_s, stop, names=[svc.name])


def evaluate(
    session: zenoh.Session,
    cfg: EvalConfig,
    stop: threading.Event,
    launcher: Launcher | None = None,
    progress: Progress | None = None,
) -> list[dict[str, Any]]:
    """Episode records of episodes 0..cfg.episodes-1 (sorted by episode), starting services if needed.

    ``session`` must be the hub of ``launcher``'s mesh when services are started. Embedded children started
    here are stopped before returning, whatever happens.
    """
    collector = EpisodeCollector(session, cfg.run, cfg.driver, cfg.seed, cfg.episodes)
    # Declared once the collector listens: workers started with `--wait-for evaluator/<driver>` begin then.
    collector.announce()
    started: list[str] = []
    sims: list[str] = []
    recording: list[str] = []
    expect: list[str] | None = None
    try:
        embedded = cfg.embedded == "always" or (
            cfg.embedded == "auto" and not bus.alive(session, cfg.run, "sim", timeout_s=1.0)
        )
        if embedded:
            if launcher is None:
                raise EvaluationError(f"no sim worker is alive for run {cfg.run!r} and no launcher was given")
            actors, workers = embedded_stack(cfg)
            started = [svc.name for svc in (*actors, *workers)]
            recording = [svc.name for svc in actors if svc.kind == "recorder"]
            # Its own recorder must answer the barrier: one that died is a recording nobody confirmed.
            expect = [svc.config.ident for svc in actors if svc.kind == "recorder"] or None
            start_actors(launcher, session, cfg, actors, stop)
            for svc in workers:
                launcher.start_service(svc)
            sims = [svc.name for svc in workers]
            log.info("evaluation %s: started %s", cfg.run, ", ".join(started))
        else:
            log.info("evaluation %s: using the running services (no embedded start)", cfg.run)
        try:
            _wait(collector, cfg, stop, launcher, started, sims, progress)
        except EvaluationStopped:
            # What ended is kept; the recorder gets a short while to confirm it (a partial recording), once
            # the sims and actors are gone and the bus is quiet.
            if launcher is not None:
                launcher.stop([n for n in started if n not in recording])
            with contextlib.suppress(EvaluationError):
                drain_recorders(session, cfg.run, collector.sorted_records(), streams_of(cfg), DRAIN_ON_STOP_S, expect)
            raise
        try:
            drain_recorders(session, cfg.run, collector.sorted_records(), streams_of(cfg), expect=expect)
        except RecordingIncomplete as exc:
            exc.records = collector.sorted_records()
            raise
    except LaunchError as exc:
        raise EvaluationError(str(exc)) from None
    finally:
        collector.close()
        if launcher is not None and started:
            launcher.stop(started)
    if collector.counts["duplicate"]:
        log.info("ignored %d duplicate end events", collector.counts["duplicate"])
    return collector.sorted_records()


def _wait(
    collector: EpisodeCollector,
    cfg: EvalConfig,
    stop: threading.Event,
    launcher: Launcher | None,
    started: list[str],
    sims: list[str],
    progress: Progress | None,
) -> None:
    deadline = time.monotonic() + cfg.timeout_s
    while not collector.done:
        if stop.is_set():
            collector.drain(0.0)  # the end events already here count
            raise EvaluationStopped(
                f"stopped with {len(collector.records)}/{cfg.episodes} episodes ended", collector.sorted_records()
            )
        if time.monotonic() > deadline:
            raise EvaluationError(
                f"timed out after {cfg.timeout_s:.0f} s: {len(collector.records)}/"
                f"{cfg.episodes} episodes ended; missing {collector.missing()[:10]}"
            )
        if collector.drain(0.5) and progress is not None:
            progress(len(collector.records), cfg.episodes, collector.successes)
        if launcher is not None and started:
            launcher.check(started)
            if sims and all(not launcher.children[n].alive() for n in sims if n in launcher.children):
                # Every worker exited cleanly: its last events are already in flight; take them, then judge.
                collector.drain(1.0)
                if not collector.done:
                    raise EvaluationError(
                        f"sim workers finished but episodes {collector.missing()[:10]} never ended (lost events?)"
                    )
