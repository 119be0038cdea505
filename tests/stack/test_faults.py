"""Faults as a test: a demonstration stage's stack (two sim workers in pixels mode, two encoder replicas in the
deterministic mode, `expert serve`, a recorder; real processes from the stack description, started by the
Launcher) run undisturbed, then again while a fault injector SIGKILLs and restarts, at seeded moments, one
encoder replica (the stable route of worker 1), the expert actor and the recorder.

What must hold: the per-episode records are identical to the undisturbed run's; with the recorder left
alone, the drain barrier confirms every episode and the recording holds exactly what the sims published
(each observation batch they put, resends included; each step of each episode once on every stream), read
back with the independent `mcap` reader. A killed recorder loses its open chunk and what was published while
it was down (zenoh keeps no history): restarted with --resume in its folder, it counts what the files hold
and the sims publish again what it still lacks (services/sim/unrecorded.py), so the recording is whole
again; restarted elsewhere without --resume it knows nothing of the first files, and the barrier must say
so, naming the episodes, instead of letting the stage end as if the recording were whole.
"""

from __future__ import annotations

import ast
import collections
import os
import re
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from vlnav.common import bus, messages
from vlnav.common import recording_schema as schema
from vlnav.services.evaluator import EpisodeCollector
from vlnav.services.stack import description
from vlnav.services.stack.evaluate import RecordingIncomplete, drain_recorders
from vlnav.services.stack.launcher import Launcher, hub_session

EPISODES = 4
WORKERS = 2
ENVS = 2
SEED = 0
STREAMS = ("obs", "emb", "act/expert")


@dataclass
class Outcome:
    records: list[dict]
    faults: list[tuple[str, int]] = field(default_factory=list)
    """(service, sim0's applied batches when it was killed)."""
    drained: object = None
    drain_error: str = ""
    published: dict[str, dict] = field(default_factory=dict)
    rec_dirs: list[Path] = field(default_factory=list)
    wall_s: float = 0.0


def _applied(session, run: str) -> int:
    for reply in bus.query_info(session, run, timeout_s=1.0):
        if reply.get("service") == "sim" and reply.get("id") == "sim0":
            return int(reply["stats"]["batches"])
    return -1


def _published(log_path: Path) -> dict:
    found = re.findall(r"sim worker \S+ done: (\{.*\})", log_path.read_text())
    assert found, log_path.read_text()[-2000:]
    return ast.literal_eval(found[-1])


def run_stack(tmp: Path, run: str, faults: dict[str, int], resume: bool = True) -> Outcome:
    """The stack of one demonstration stage; ``faults``: service -> sim0's applied batches at which it is
    SIGKILLed and started again (a recorder with ``resume``: in its folder with --resume; else in a new
    folder)."""
    t0 = time.monotonic()
    rec_dirs = [tmp / "rec0"]
    svcs = {
        "enc0": description.encoder(run, "tiny-siglip", ident="enc0", name="enc0", deterministic=True),
        "enc1": description.encoder(run, "tiny-siglip", ident="enc1", name="enc1", deterministic=True),
        "expert": description.expert(run, "pursuit", name="expert"),
        "recorder": description.recorder(run, rec_dirs[0], name="recorder"),
    }
    workers = description.sims(
        run,
        "expert",
        EPISODES,
        SEED,
        profile="paper",
        num_workers=WORKERS,
        num_envs=ENVS,
        evaluation=False,
        wait_for=("recorder", "evaluator/expert"),
        prefix="",
    )
    out = Outcome(records=[], rec_dirs=rec_dirs)
    pending = sorted(faults.items(), key=lambda kv: kv[1])
    with hub_session() as (session, hub), Launcher(tmp / "logs", hub, config_dir=tmp / "configs") as launcher:
        for svc in svcs.values():
            launcher.start_service(svc)
        launcher.wait_alive(session, run, "encoder", 2, 300)
        launcher.wait_alive(session, run, "expert", 1, 300)
        launcher.wait_alive(session, run, "recorder", 1, 300)
        collector = EpisodeCollector(session, run, "expert", SEED, EPISODES)
        collector.announce()
        try:
            for svc in workers:
                launcher.start_service(svc)
            deadline = time.monotonic() + 600
            while not (collector.done and all(not launcher.children[w.name].alive() for w in workers)):
                assert time.monotonic() < deadline, f"{len(collector.records)}/{EPISODES} episodes"
                collector.drain(0.2)
                if pending and (at := _applied(session, run)) >= pending[0][1]:
                    name, _ = pending.pop(0)
                    out.faults.append((name, at))
                    _kill_and_restart(launcher, session, run, svcs, name, tmp, rec_dirs, resume)
                launcher.check()
        finally:
            collector.close()
        out.records = collector.sorted_records()
        try:
            out.drained = drain_recorders(session, run, out.records, STREAMS, timeout_s=20)
        except RecordingIncomplete as exc:
            out.drain_error = str(exc)
        codes = launcher.stop()
        assert all(c == 0 for n, c in codes.items()), codes
    out.published = {w.config.ident: _published(tmp / "logs" / f"{w.name}.log") for w in workers}
    out.wall_s = round(time.monotonic() - t0, 1)
    return out


def _kill_and_restart(launcher, session, run, svcs, name, tmp, rec_dirs, resume) -> None:
    child = launcher.children[name]
    os.kill(child.proc.pid, signal.SIGKILL)
    child.proc.wait()
    svc = svcs[name]
    with bus.LivenessWatch(session, run, svc.kind) as watch:  # the old token goes with its session
        watch.wait_for(lambda ids: svc.config.ident not in ids, 30)
    if name == "recorder" and resume:  # the next file index in the same folder, the old files counted
        svc = svcs[name] = description.recorder(run, rec_dirs[0], name="recorder", resume=True)
    elif name == "recorder":  # recordings are never overwritten: without --resume, a folder of its own
        rec_dirs.append(tmp / f"rec{len(rec_dirs)}")
        svc = svcs[name] = description.recorder(run, rec_dirs[-1], name="recorder")
    launcher.start_service(svc)
    launcher.wait_alive(session, run, svc.kind, 2 if svc.kind == "encoder" else 1, 300)


def read_back(rec_dirs: list[Path]) -> tuple[collections.Counter, collections.Counter, set, set]:
    """(messages per /bus topic, rows per (stream, worker, episode), episode events, (worker, seq) of the
    observation batches) of every file, killed ones included (read linearly: a SIGKILLed recorder leaves no
    summary, its last chunk cut off)."""
    per_topic: collections.Counter = collections.Counter()
    rows: collections.Counter = collections.Counter()
    events: set = set()
    batches: dict = {}
    acts: dict = {}
    for folder in rec_dirs:
        for path in sorted(folder.glob("*.mcap")):
            channels: dict[int, str] = {}
            with open(path, "rb") as f:
                try:
                    for record in StreamReader(f).records:
                        if isinstance(record, Channel):
                            channels[record.id] = record.topic
                        if not isinstance(record, Message) or not channels[record.channel_id].startswith("/bus/"):
                            continue
                        per_topic[channels[record.channel_id]] += 1
                        msg = messages.decode(schema.decode(record.data)[1])
                        if isinstance(msg, messages.EpisodeEvent):
                            events.add((msg.worker, msg.episode, msg.event))
                        elif isinstance(msg, messages.ActBatch):
                            acts.setdefault((msg.actor, msg.worker, msg.seq), msg)
                        elif isinstance(msg, (messages.ObsBatch, messages.EmbBatch)):
                            if (msg.KIND, msg.worker, msg.seq) in batches:
                                continue  # re-published: one step, sent twice
                            batches[(msg.KIND, msg.worker, msg.seq)] = dict(
                                zip(msg.env_ids.tolist(), msg.episodes.tolist(), strict=True)
                            )
                            for ep in msg.episodes:
                                rows[(msg.KIND, msg.worker, int(ep))] += 1
                except Exception as exc:
                    if path == max(folder.glob("*.mcap")) and folder == rec_dirs[-1]:  # only a killed one's may
                        raise
                    print(f"{path.name}: read up to its cut ({type(exc).__name__}: {exc})")
    for (actor, worker, seq), act in acts.items():
        episode_of = batches.get(("obs", worker, seq), {})
        for env in act.env_ids.tolist():
            rows[(f"act/{actor}", worker, episode_of.get(env, -1))] += 1
    return per_topic, rows, events, {(w, seq) for kind, w, seq in batches if kind == "obs"}


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory: pytest.TempPathFactory) -> Outcome:
    return run_stack(tmp_path_factory.mktemp("calm"), "faults-calm", {})


def _moments(seed: int, names: list[str], calm: Outcome) -> dict[str, int]:
    """Seeded fault moments, in sim0's applied batches: between 10 % and 70 % of the undisturbed stage's,
    in the order given."""
    total = calm.published["sim0"]["batches"]
    fractions = sorted(np.random.default_rng(seed).uniform(0.1, 0.7, len(names)).tolist())
    return {n: max(1, int(f * total)) + i for i, (n, f) in enumerate(zip(names, fractions, strict=True))}


def _unchanged_and_whole(faulty: Outcome, undisturbed: Outcome) -> tuple[collections.Counter, set]:
    """The records are the undisturbed run's, the barrier confirmed every episode, and the files hold both
    events and every step on every stream of each; returns (messages per /bus topic, obs (worker, seq))."""
    assert faulty.records == undisturbed.records and len(faulty.records) == EPISODES
    assert faulty.drained is not None and faulty.drained.complete, faulty.drain_error
    per_topic, rows, events, seqs = read_back(faulty.rec_dirs)
    for r in faulty.records:
        w, ep = r["worker"], r["episode"]
        assert {(w, ep, "start"), (w, ep, "end")} <= events
        assert [rows[(s, w, ep)] for s in STREAMS] == [r["steps"]] * len(STREAMS), (r, rows)
    return per_topic, seqs


@pytest.mark.slow
def test_encoder_and_expert_killed_and_restarted_lose_nothing(undisturbed: Outcome, tmp_path: Path) -> None:
    # The expert first: while it restarts no batch is answered, so the sims wait and the encoder's later moment
    # still comes; an encoder restart (torch, the model, its probe) can outlast a loaded machine's whole run.
    faulty = run_stack(tmp_path, "faults-actors", _moments(19, ["expert", "enc1"], undisturbed))
    print(f"undisturbed {undisturbed.wall_s} s; faults {faulty.faults} in {faulty.wall_s} s")
    assert [n for n, _ in faulty.faults] == ["expert", "enc1"]
    per_topic, _ = _unchanged_and_whole(faulty, undisturbed)
    resends = 0
    for w, pub in faulty.published.items():
        assert per_topic[f"/bus/obs/{w}"] == pub["batches"] + pub["resends"] + pub["replays"], (w, pub, per_topic)
        assert per_topic[f"/bus/episode/{w}"] == 2 * pub["episodes"]
        resends += pub["resends"]
    assert resends >= 1  # the faults did make the sims re-publish
    print(
        f"faults {len(faulty.faults)}, episodes {len(faulty.records)}, records compared {len(faulty.records)}, "
        f"obs batches recorded {sum(per_topic[f'/bus/obs/{w}'] for w in faulty.published)} = published "
        f"{sum(p['batches'] + p['resends'] for p in faulty.published.values())} (resends {resends})"
    )


@pytest.mark.slow
def test_a_recorder_killed_and_restarted_with_resume_leaves_the_recording_whole(
    undisturbed: Outcome, tmp_path: Path
) -> None:
    faulty = run_stack(tmp_path, "faults-resume", _moments(21, ["recorder"], undisturbed))
    assert [n for n, _ in faulty.faults] == ["recorder"]
    per_topic, seqs = _unchanged_and_whole(faulty, undisturbed)
    files = sorted(p.name for p in faulty.rec_dirs[0].glob("*.mcap"))
    assert len(faulty.rec_dirs) == 1 and len(files) == 2, files  # the killed one's file and the next index
    replays = 0
    for w, pub in faulty.published.items():
        # Every batch the worker published is in the files (a batch both files hold counts once).
        assert {seq for worker, seq in seqs if worker == w} == set(range(pub["batches"])), (w, pub)
        replays += pub["replays"]
    assert replays >= 1, faulty.published  # what the killed recorder never wrote was published again
    recorded = sum(per_topic[f"/bus/obs/{w}"] for w in faulty.published)
    print(
        f"faults {faulty.faults} in {faulty.wall_s} s; files {files}; distinct obs batches recorded {len(seqs)} = "
        f"published {sum(p['batches'] for p in faulty.published.values())}; raw obs messages {recorded} "
        f"(replays {replays}, resends {sum(p['resends'] for p in faulty.published.values())})"
    )


@pytest.mark.slow
def test_a_recorder_restarted_without_resume_is_named_by_the_barrier_and_the_run_is_unchanged(
    undisturbed: Outcome, tmp_path: Path
) -> None:
    faulty = run_stack(tmp_path, "faults-recorder", _moments(21, ["recorder"], undisturbed), resume=False)
    print(f"faults {faulty.faults} in {faulty.wall_s} s; barrier: {faulty.drain_error[:300]}")
    assert faulty.records == undisturbed.records
    per_topic, rows, events, _ = read_back(faulty.rec_dirs)
    lost = [
        r
        for r in faulty.records
        if [rows[(s, r["worker"], r["episode"])] for s in STREAMS] != [r["steps"]] * len(STREAMS)
        or (r["worker"], r["episode"], "end") not in events
    ]
    published = sum(p["batches"] + p["resends"] for p in faulty.published.values())
    recorded = sum(per_topic[f"/bus/obs/{w}"] for w in faulty.published)
    print(f"episodes incomplete in the recordings: {len(lost)}; obs batches recorded {recorded} of {published}")
    # The new recorder never saw what the first one confirmed before it died (its files are elsewhere, and it
    # was not told to resume): the barrier refuses to call its recording whole.
    assert faulty.drained is None and "did not confirm every episode" in faulty.drain_error
