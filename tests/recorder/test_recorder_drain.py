"""The drain barrier (docs/protocol.md): a run ends only when its recorder confirms that every episode is on
disk. Real processes: a `vlnav record`, the scripted expert and two state-mode sim workers started through the
stack description and the Launcher; a stopped (SIGSTOP) recorder holds the barrier; what it confirms is read
back with the independent `mcap` reader and compared with what the sims say they published."""

from __future__ import annotations

import ast
import collections
import json
import os
import re
import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from vlnav.common import drain, messages
from vlnav.common import recording_schema as schema
from vlnav.services.evaluator import EpisodeCollector
from vlnav.services.stack import description
from vlnav.services.stack.description import Service
from vlnav.services.stack.evaluate import drain_recorders
from vlnav.services.stack.launcher import Launcher, hub_session

EPISODES = 6


def read_back(rec_dir: Path, killed: bool = False) -> tuple[collections.Counter, collections.Counter, set, int]:
    """(messages per /bus topic, rows per (stream, worker, episode), (worker, episode, event), newest policy
    version) of every file in ``rec_dir``, through the `mcap` reader and the messages' own decoder."""
    per_topic: collections.Counter = collections.Counter()
    rows: collections.Counter = collections.Counter()
    events: set = set()
    policy = -1
    batches: dict = {}
    acts: dict = {}
    for path in sorted(rec_dir.glob("*.mcap")):
        for topic, data in _messages(path, killed):
            if not topic.startswith("/bus/"):
                continue
            per_topic[topic] += 1
            _key, payload, _t = schema.decode(data)
            msg = messages.decode(payload)
            if isinstance(msg, messages.EpisodeEvent):
                events.add((msg.worker, msg.episode, msg.event))
            elif isinstance(msg, messages.PolicyUpdate):
                policy = max(policy, msg.version)
            elif isinstance(msg, messages.ActBatch):
                acts.setdefault((msg.actor, msg.worker, msg.seq), msg)  # a second answer: one step
            elif isinstance(msg, (messages.ObsBatch, messages.EmbBatch)):
                if (msg.KIND, msg.worker, msg.seq) in batches:  # re-published: one step, sent twice
                    continue
                batches[(msg.KIND, msg.worker, msg.seq)] = dict(
                    zip(msg.env_ids.tolist(), msg.episodes.tolist(), strict=True)
                )
                for ep in msg.episodes:
                    rows[(msg.KIND, msg.worker, int(ep))] += 1
    for (actor, worker, seq), act in acts.items():
        episode_of = batches.get(("obs", worker, seq), {})
        for env in act.env_ids.tolist():
            rows[(f"act/{actor}", worker, episode_of.get(env, -1))] += 1
    return per_topic, rows, events, policy


def _messages(path: Path, killed: bool):
    """(topic, data) of every message, read linearly with CRCs checked. With ``killed`` (a SIGKILLed recorder's
    file: no summary, it may end inside a record after its last complete chunk) reading stops at the cut."""
    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        records = StreamReader(f, validate_crcs=True).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except Exception as exc:
                if not killed:
                    raise
                print(f"{path.name}: read up to its cut ({type(exc).__name__}: {exc})")
                return
            if isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Message):
                yield channels[record.channel_id], record.data


def sim_published(log_path: Path) -> dict:
    """The final counters a sim worker logs ('sim worker X done: {...}')."""
    found = re.findall(r"sim worker \S+ done: (\{.*\})", log_path.read_text())
    assert found, log_path.read_text()[-2000:]
    return ast.literal_eval(found[-1])


def _start_recorder_and_expert(
    launcher: Launcher, session: Any, run: str, rec_dir: Path
) -> tuple[Service, Service, list[Service]]:
    """Starts a recorder and the scripted expert of ``run`` and waits until both are live; returns them and the
    two state-mode sim workers (not started) of EPISODES evaluation episodes that wait for the recorder."""
    recorder = description.recorder(run, rec_dir)
    actor = description.expert(run, "scripted")
    workers = description.sims(
        run,
        "expert",
        EPISODES,
        0,
        profile="paper",
        num_workers=2,
        num_envs=2,
        evaluation=True,
        obs_mode="state",
        wait_for=("recorder",),
    )
    for svc in (recorder, actor):
        launcher.start_service(svc)
    for svc in (recorder, actor):
        launcher.wait_alive(session, run, svc.kind, 1, 120)
    return recorder, actor, workers


def test_a_stopped_recorder_holds_the_barrier_until_everything_is_on_disk(tmp_path: Path) -> None:
    run = "drain"
    rec_dir = tmp_path / "rec"
    with hub_session() as (session, hub), Launcher(tmp_path / "logs", hub, config_dir=tmp_path / "configs") as launcher:
        recorder, actor, workers = _start_recorder_and_expert(launcher, session, run, rec_dir)
        collector = EpisodeCollector(session, run, "expert", 0, EPISODES)
        try:
            for svc in workers:
                launcher.start_service(svc)
            deadline = time.monotonic() + 120
            while not (collector.done and all(not launcher.children[s.name].alive() for s in workers)):
                assert time.monotonic() < deadline, "the sims did not finish"
                collector.drain(0.2)
                launcher.check()
        finally:
            collector.close()
        records = collector.sorted_records()
        assert len(records) == EPISODES

        # A recorder that gets no CPU (SIGSTOP): the barrier must wait for it, whatever the sims did.
        pid = launcher.children[recorder.name].proc.pid
        os.kill(pid, signal.SIGSTOP)
        answer: dict = {}
        waiter = threading.Thread(
            target=lambda: answer.update(r=drain_recorders(session, run, records, ("obs", "act/expert"), 60)),
        )
        t0 = time.monotonic()
        waiter.start()
        time.sleep(1.5)
        held = waiter.is_alive()
        os.kill(pid, signal.SIGCONT)
        waiter.join(60)
        waited = time.monotonic() - t0
        assert held, "the flush request was answered while the recorder could not run"
        result = answer["r"]
        assert result.complete, result.replies
        reply = result.replies["recorder"]
        assert reply["missing"] == [] and waited >= 1.5
        codes = launcher.stop([recorder.name])
        assert codes[recorder.name] == 0

    per_topic, rows, events, _ = read_back(rec_dir)
    for r in records:
        w, ep, steps = r["worker"], r["episode"], r["steps"]
        assert (w, ep, "start") in events and (w, ep, "end") in events
        assert rows[("obs", w, ep)] == rows[("act/expert", w, ep)] == steps, (w, ep, steps, rows)
    # Recorded counts equal published counts: every observation batch the sims put (resends included) and
    # every episode event; every batch answered once by the actor.
    for svc in workers:
        w = svc.config.ident
        pub = sim_published(tmp_path / "logs" / f"{svc.name}.log")
        assert per_topic[f"/bus/obs/{w}"] == pub["batches"] + pub["resends"], (w, per_topic, pub)
        assert per_topic[f"/bus/episode/{w}"] == 2 * pub["episodes"]
        assert per_topic[f"/bus/act/expert/{w}"] >= pub["batches"]
    # What the recorder said it had is what is in the files.
    assert reply["received"] == {k: v for k, v in per_topic.items()}, (reply["received"], per_topic)


def test_sims_that_exit_have_their_episodes_on_disk_even_if_the_recorder_dies_at_once(tmp_path: Path) -> None:
    """Each sim worker holds its session open until the recorders confirm its own episodes (--drain-s): when
    its process has exited, its episodes are on disk. The recorder is SIGKILLed the moment the last worker exits,
    with no barrier of the stage's: the killed file still holds every batch the workers published."""
    run = "drain-sims"
    rec_dir = tmp_path / "rec"
    with hub_session() as (session, hub), Launcher(tmp_path / "logs", hub, config_dir=tmp_path / "configs") as launcher:
        recorder, actor, workers = _start_recorder_and_expert(launcher, session, run, rec_dir)
        for svc in workers:
            launcher.start_service(svc)
        deadline = time.monotonic() + 120
        while any(launcher.children[s.name].alive() for s in workers):
            assert time.monotonic() < deadline, "the sims did not finish"
            launcher.check()
            time.sleep(0.01)
        os.kill(launcher.children[recorder.name].proc.pid, signal.SIGKILL)
        launcher.children[recorder.name].proc.wait(10)
        launcher.stop([actor.name])

    per_topic, rows, events, _ = read_back(rec_dir, killed=True)
    for svc in workers:
        w = svc.config.ident
        log_text = (tmp_path / "logs" / f"{svc.name}.log").read_text()
        pub = sim_published(tmp_path / "logs" / f"{svc.name}.log")
        assert f"sim worker {w}: recorder(s) recorder confirmed its {pub['episodes']} episodes on disk" in log_text
        assert per_topic[f"/bus/obs/{w}"] == pub["batches"] + pub["resends"], (w, per_topic, pub)
        assert per_topic[f"/bus/episode/{w}"] == 2 * pub["episodes"]
        mine = [ep for (stream, worker, ep) in rows if stream == "obs" and worker == w]
        assert len(mine) == pub["episodes"]
        for ep in mine:
            assert (w, ep, "start") in events and (w, ep, "end") in events
            assert rows[("obs", w, ep)] == rows[("act/expert", w, ep)] > 0, (w, ep, rows)


def test_flush_requests_it_cannot_satisfy_are_answered_with_what_is_missing(tmp_path: Path) -> None:
    run = "drain-missing"
    recorder = description.recorder(run, tmp_path / "rec")
    with hub_session() as (session, hub), Launcher(tmp_path / "logs", hub, config_dir=tmp_path / "configs") as launcher:
        launcher.start_service(recorder)
        launcher.wait_alive(session, run, "recorder", 1, 120)
        request = drain.FlushRequest(
            episodes=(("sim7", 3, 12),), streams=("obs", "act/expert"), policy_version=2, timeout_s=0.5
        )
        t0 = time.monotonic()
        result = drain.request_flush(session, run, request)
        assert 0.4 <= time.monotonic() - t0 < 5
        assert not result.complete
        assert result.missing() == [
            "recorder: sim7 episode 3: no start event",
            "recorder: sim7 episode 3: no end event",
            "recorder: sim7 episode 3: 0/12 obs rows",
            "recorder: sim7 episode 3: 0/12 act/expert rows",
            "recorder: policy version 2 (newest written: -1)",
        ]
        # A request of nothing: what has arrived is written, at once.
        empty = drain.request_flush(session, run, drain.FlushRequest(timeout_s=5))
        assert empty.complete and empty.replies["recorder"]["waited_s"] < 5
        # A malformed request is refused in one line, not ignored.
        bad = [
            json.loads(r.ok.payload.to_string())
            for r in session.get("vlnav/drain-missing/recorder/*/flush", payload='{"episodes": [[1, 2]]}', timeout=5)
            if r.ok is not None
        ]
        assert len(bad) == 1 and not bad[0]["complete"]
        assert bad[0]["missing"][0].startswith("malformed flush request: episodes: each item must be")
        with pytest.raises(Exception, match="did not confirm every episode"):
            drain_recorders(session, run, [{"worker": "sim7", "episode": 0, "steps": 3}], ("obs",), timeout_s=0.3)
        assert launcher.stop([recorder.name])[recorder.name] == 0


def test_a_stopped_learner_publishes_its_final_policy_and_the_recording_holds_it(tmp_path: Path) -> None:
    """`vlnav learner serve` on SIGTERM publishes a last policy version, waits for the recorder to confirm it,
    and exits 0 within 5 s; the MCAP holds that version."""
    import multiprocessing as mp

    from vlnav.services.bench.learner import publish_stream
    from vlnav.services.learner import LearnerConfig

    run = "drain-learner"
    rec_dir = tmp_path / "rec"
    recorder = description.recorder(run, rec_dir)
    learner = description.Service(
        "learner",
        LearnerConfig(run=run, min_samples=32, publish_every_steps=10_000, steps_per_sample=0, batch_size=32),
        "learner",
    )
    with hub_session() as (session, hub), Launcher(tmp_path / "logs", hub, config_dir=tmp_path / "configs") as launcher:
        for svc in (recorder, learner):
            launcher.start_service(svc)
            launcher.wait_alive(session, run, svc.kind, 1, 120)
        stream = mp.get_context("spawn").Process(target=publish_stream, args=(hub, run, 8, 2, 4, 20.0, 30.0))
        stream.start()
        try:
            log_path = tmp_path / "logs" / "learner.log"
            deadline = time.monotonic() + 90
            while "learning from" not in log_path.read_text():  # it has data, so it trains and has a policy
                assert time.monotonic() < deadline, log_path.read_text()[-2000:]
                time.sleep(0.2)
            time.sleep(2.0)
            child = launcher.children["learner"]
            child.proc.send_signal(signal.SIGTERM)
            t0 = time.monotonic()
            code = child.proc.wait(10)
            took = time.monotonic() - t0
        finally:
            stream.terminate()
            stream.join(10)
        text = log_path.read_text()
        assert code == 0 and took < 5.0, (code, took, text[-2000:])
        final = int(re.findall(r"published policy v(\d+) \(final\)", text)[-1])
        assert f"policy v{final} recorded by recorder" in text, text[-2000:]
        assert launcher.stop([recorder.name])[recorder.name] == 0
    _, _, _, newest = read_back(rec_dir)
    assert newest == final
