"""Online DAgger as a user runs it: `vlnav dagger --online`, every service a real process over zenoh (tiny-siglip,
one iteration, two BC seeds). Seed 0's iteration runs undisturbed: the learner joined exactly the labelled steps
the iteration published (counted in its recording), its policy versions rose and the student acted with them.
Seed 1's learner is killed (SIGKILL) once it has published: the student keeps driving with its last policy, the
stage restarts the learner, and the iteration completes with the restarted learner's final policy as its
student. The report labels the run as not repeatable."""

from __future__ import annotations

import collections
import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from vlnav_testing import LAYOUT, layout_topics

from vlnav.common import messages
from vlnav.common import recording_schema as schema
from vlnav.services.learner import policy_from_bytes
from vlnav.services.stack.launcher import vlnav_argv

ONLINE = "DAgger online, iteration 1 (joint, spatial prompt)"
EPISODES = 4


def _pid_with(text: str) -> int | None:
    """The process whose command line names ``text`` (a config file of this test's run directory)."""
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if text in (entry / "cmdline").read_bytes().decode(errors="replace"):
                    return int(entry.name)
            except OSError:
                continue
    return None


def _kill_learner_once_published(out: Path, name: str, done: threading.Event, killed: dict) -> None:
    """SIGKILL learner ``name`` of the run in ``out`` once its log shows a published policy."""
    log = out / "logs" / f"{name}.log"
    config = str(out / "configs" / f"{name}.json")
    while not done.is_set():
        if log.is_file() and "published policy v" in log.read_text(errors="replace"):
            pid = _pid_with(config)
            if pid is not None:
                killed["t_ns"] = time.time_ns()
                os.kill(pid, signal.SIGKILL)
                killed["pid"] = pid
                return
        time.sleep(0.05)


def _read(folder: Path) -> dict:
    """The iteration's recording: episode ends, rows per (stream, worker, episode), policy updates, and the
    student's answers (worker, seq, policy version, receive time)."""
    rows: collections.Counter = collections.Counter()
    ends, batches, acts, updates, answers = {}, {}, {}, [], []
    for path in sorted(folder.glob("*.mcap")):
        with open(path, "rb") as f:
            for _s, channel, message in make_reader(f, validate_crcs=True).iter_messages():
                if not channel.topic.startswith("/bus/"):
                    continue
                _key, payload, recv_ns = schema.decode(message.data)
                msg = messages.decode(payload)
                if isinstance(msg, messages.EpisodeEvent) and msg.event == "end":
                    ends[(msg.worker, msg.episode)] = msg.steps
                elif isinstance(msg, messages.ObsBatch):
                    batches.setdefault(
                        (msg.worker, msg.seq), dict(zip(msg.env_ids.tolist(), msg.episodes.tolist(), strict=True))
                    )
                elif isinstance(msg, messages.ActBatch):
                    acts.setdefault((msg.actor, msg.worker, msg.seq), msg.env_ids.tolist())
                    if msg.actor == "student":
                        answers.append((msg.worker, msg.seq, msg.policy_version, recv_ns))
                elif isinstance(msg, messages.PolicyUpdate):
                    meta = policy_from_bytes(msg.weights)[1]
                    updates.append((recv_ns, meta["extra"]["learner_instance"], msg.version))
    for (actor, worker, seq), env_ids in acts.items():
        for env in env_ids:
            rows[(actor, worker, batches[(worker, seq)][env])] += 1
    return {"ends": ends, "rows": rows, "updates": sorted(updates), "answers": sorted(answers, key=lambda a: a[3])}


@pytest.fixture(scope="module")
def online_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("online") / "run"
    done, killed = threading.Event(), {}
    killer = threading.Thread(
        target=_kill_learner_once_published, args=(out, "run-dagger1-s1-learner", done, killed), daemon=True
    )
    killer.start()
    args = ("--train-episodes", "3", "--eval-episodes", "2", "--epochs", "8", "--bc-seeds", "2")
    args += ("--dagger-iterations", "1", "--dagger-episodes", str(EPISODES), "--publish-every", "2")
    t0 = time.monotonic()
    try:
        proc = subprocess.run(
            vlnav_argv("dagger", "--online", *args, "--out", str(out)),
            capture_output=True,
            text=True,
            timeout=1100,
            env={**os.environ, "MUJOCO_GL": "egl"},
        )
    finally:
        done.set()
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    print(f"vlnav dagger --online: {time.monotonic() - t0:.0f} s")
    return out, killed, json.loads((out / "pipeline.json").read_text())


def _student(out: Path, seed: int) -> tuple[dict, dict]:
    ckpt = out / "bc-dagger-online1-joint-spatial" / f"seed{seed}"
    return json.loads((ckpt / "config.json").read_text()), _read(out / "dagger" / f"seed{seed}" / "iter1")


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_the_learner_joins_every_labelled_step_of_the_iteration(online_run) -> None:
    out, _killed, doc = online_run
    final, rec = _student(out, 0)
    assert len(rec["ends"]) == EPISODES
    labelled = sum(rec["ends"].values())
    for (worker, episode), steps in rec["ends"].items():  # every step labelled by the expert, answered by the student
        assert rec["rows"][("expert", worker, episode)] == rec["rows"][("student", worker, episode)] == steps
    data = final["training_data"]
    assert data["rows_received"] == labelled and data["source"].startswith("online:")
    demo_steps = doc["demonstrations"]["expert demonstrations (spatial)"]["steps_total"]
    assert data["prefilled_rows"] == demo_steps and data["initialised_from"].endswith("bc-joint-spatial/seed0")
    online = doc["students"][f"{ONLINE} · seed 0"]
    assert online["labels"] == demo_steps + labelled and online["online"]["restarts"] == 0


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_policy_versions_rise_and_the_student_applies_them(online_run) -> None:
    out, _killed, doc = online_run
    final, rec = _student(out, 0)
    versions = [v for _t, _instance, v in rec["updates"]]
    assert len({i for _t, i, _v in rec["updates"]}) == 1 and versions == sorted(versions) and versions[-1] >= 2
    assert final["policy_version"] == versions[-1]  # the evaluated student is the learner's last policy
    by_worker = collections.defaultdict(list)
    for worker, _seq, version, _t in sorted(rec["answers"]):
        by_worker[worker].append(version)
    for seen in by_worker.values():
        assert seen == sorted(seen), seen  # swapped between batches, never back
    assert len({v for seen in by_worker.values() for v in seen}) >= 2  # the student acted with the updates
    student_log = (out / "logs" / "run-dagger1-s0-student.log").read_text().splitlines()
    stats = json.loads(next(line for line in reversed(student_log) if line.startswith("{")))
    assert stats["swaps"] >= 2 and stats["answered"] == sum(stats["versions"].values())
    assert "not bit-for-bit repeatable" in (out / "report.md").read_text()
    assert ONLINE in json.loads((out / "report.json").read_text())["settings"]


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_a_killed_learner_leaves_the_student_driving_and_the_iteration_completes(online_run) -> None:
    out, killed, doc = online_run
    assert "pid" in killed, "the learner was never seen publishing"
    final, rec = _student(out, 1)
    online = doc["students"][f"{ONLINE} · seed 1"]["online"]
    assert online["restarts"] == 1 and online["exit_codes"] == [-signal.SIGKILL]
    assert (out / "logs" / "run-dagger1-s1-learner.log").read_text().count("\n$ ") == 1  # started twice
    # The iteration completed: every step of every episode labelled and answered.
    assert len(rec["ends"]) == EPISODES
    for (worker, episode), steps in rec["ends"].items():
        assert rec["rows"][("expert", worker, episode)] == rec["rows"][("student", worker, episode)] == steps
    instances = list(dict.fromkeys(i for _t, i, _v in rec["updates"]))
    assert len(instances) == 2 and final["extra"]["learner_instance"] == instances[1]
    first, second = instances
    last_of_first = max(v for _t, i, v in rec["updates"] if i == first)
    back_ns = min(t for t, i, _v in rec["updates"] if i == second)
    # Between the kill and the restarted learner's first update the student drove with the dead one's policy.
    outage = [v for _w, _s, v, t in rec["answers"] if killed["t_ns"] + 200_000_000 < t < back_ns]
    assert outage and set(outage) <= {last_of_first}, (outage, last_of_first)
    assert final["training_data"]["rows_received"] < sum(rec["ends"].values())  # what the restarted one saw
    assert any("restarted 1 time" in n for n in doc.get("notes", []))


@pytest.mark.slow
def test_every_recording_kind_fills_the_layout_or_says_why_not(online_run) -> None:
    """Each kind of recording a pipeline makes (demonstrations, a student's and the expert's evaluation, a DAgger
    iteration) has every channel foxglove/layout.json's panels name, or its `vlnav.recording` metadata says why
    that channel is absent: no camera in a state-mode run, no student in a demonstration, no expert in a
    student's evaluation (issue 35)."""
    out, _killed, _doc = online_run
    kinds = {
        "demonstrations": out / "demos",
        "student evaluation": out / "eval-recordings" / "eval-joint-spatial-seed0",
        "expert evaluation": out / "eval-recordings" / "eval-expert",
        "DAgger iteration": out / "dagger" / "seed0" / "iter1",
    }
    named = layout_topics()
    layout = json.loads(LAYOUT.read_text())
    titles = {k: v.get("foxglovePanelTitle", "") for k, v in layout["configById"].items()}
    absent_by_kind = {}
    for kind, folder in kinds.items():
        files = sorted(folder.glob("*.mcap"))
        assert files, f"no {kind} recording in {folder}"
        with open(files[0], "rb") as f:
            reader = make_reader(f)
            topics = {c.topic for c in reader.get_summary().channels.values()}
            meta = {m.name: m.metadata for m in reader.iter_metadata()}["vlnav.recording"]
        absent = named - topics
        for topic in absent:
            if topic.endswith(("/camera", "/calibration")):
                assert meta["camera"].startswith("none: "), (kind, topic, meta["camera"])
                assert "state-mode recording has none" in titles["Image!camera"]
            elif "/action/" in topic:
                actor = topic.rsplit("/", 1)[1]
                assert actor not in meta["actions"].split(" on ")[0], (kind, topic, meta["actions"])
                assert meta["actions"].endswith("no other actor answered in this file"), meta["actions"]
                assert f"no {actor}" in titles["Plot!actions"]
            else:
                raise AssertionError(f"{kind}: the layout names {topic}, absent from {files[0]} with no reason")
        absent_by_kind[kind] = {t.rsplit("/", 1)[1] for t in absent}
    assert absent_by_kind == {
        "demonstrations": {"student"},
        "student evaluation": {"expert"},
        "expert evaluation": {"student", "camera", "calibration"},
        "DAgger iteration": set(),
    }
