"""The whole online loop as processes: a stand-in pipeline, `vlnav learner serve`, `vlnav student --follow`."""

from __future__ import annotations

import json
import multiprocessing as mp
import time

import pytest

from vlnav.common import bus, keys
from vlnav.common.messages import ActBatch, decode
from vlnav.services.bench.learner import publish_stream
from vlnav.services.stack.launcher import peer_args


def _peer(hub: str) -> list[str]:
    return [*peer_args(hub), "--log-level", "info"]


@pytest.mark.slow
def test_student_follows_the_online_learner(tmp_path, endpoint, start_service):
    run, dim, workers, envs, rate_hz, seconds = "follow-e2e", 8, 2, 4, 20.0, 5.0
    with bus.open_session(bus.embedded_config(endpoint, listen_hub=True)) as session:
        answers = bus.Inbox(session, keys.act_all(run, "student"))
        learner = start_service(
            "learner",
            "serve",
            "--run",
            run,
            "--publish-every",
            "20",
            "--min-samples",
            "64",
            "--batch-size",
            "64",
            "--hidden",
            "32,32",
            "--idle-exit-s",
            "3",
            "--out",
            str(tmp_path / "online"),
            *_peer(endpoint),
        )
        student = start_service("student", "--run", run, "--follow", run, *_peer(endpoint))
        for service, svc in (("learner", learner), ("student", student)):
            with bus.LivenessWatch(session, run, service) as watch:
                assert watch.wait_for(bool, timeout_s=90), svc.log_path.read_text()
        stream = mp.get_context("spawn").Process(
            target=publish_stream, args=(endpoint, run, dim, workers, envs, rate_hz, seconds)
        )
        stream.start()
        stream.join(timeout=120)
        assert stream.exitcode == 0
        assert learner.proc.wait(timeout=60) == 0, learner.log_path.read_text()
        sent = workers * int(rate_hz * seconds)
        got: dict[tuple[str, int], ActBatch] = {}
        deadline = time.monotonic() + 60
        while len(got) < sent and time.monotonic() < deadline:
            r = answers.get(timeout=0.5)
            if r is not None:
                msg = decode(r.payload, expect=ActBatch)
                got[(msg.worker, msg.seq)] = msg
        answers.close()
        assert student.stop() == 0
    learner_summary = json.loads(learner.log_path.read_text().strip().splitlines()[-1])
    final_version = learner_summary["policy_version"]
    assert final_version >= 2 and learner_summary["join"]["missing_emb"] == 0
    # every published step was answered, each worker's versions only grow, and the student caught up
    assert abs(len(got) - sent) <= workers, (len(got), sent)  # the rate loop may fit one step more or less
    for w in ("w0", "w1"):
        versions = [got[k].policy_version for k in sorted(k for k in got if k[0] == w)]
        assert versions == sorted(versions) and versions[0] >= 1
    assert max(m.policy_version for m in got.values()) >= 2
    assert (tmp_path / "online" / "config.json").is_file()
