"""The student actor over zenoh, as a real `vlnav student` process: ids, hot swap, refusal of mismatches."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from vlnav_testing import emb_batch

from vlnav.common import bus, keys
from vlnav.common.messages import ActBatch, EmbBatch, decode
from vlnav.services.learner.checkpoint import save_checkpoint, to_policy_update
from vlnav.services.learner.model import BCPolicy
from vlnav.services.stack.launcher import peer_args

DIM = 12
MODEL_ID = "tiny-siglip"


def _policy(seed: int) -> BCPolicy:
    import torch

    torch.manual_seed(seed)
    m = BCPolicy(DIM, (16, 16))
    m.fit_standardizer(np.random.default_rng(seed).normal(size=(64, DIM)).astype(np.float32))
    return m


def _meta(version: int, model_id: str = MODEL_ID, instance: str = "L1") -> dict:
    return {
        "model": model_id,
        "embedding_kind": "joint",
        "profile": "paper",
        "prompt_style": "spatial",
        "vlnav_version": "0.1.0",
        "training_data": {},
        "policy_version": version,
        "extra": {"learner_instance": instance},
    }


def _emb(run: str, worker: str, seq: int, env_ids, model_id: str = MODEL_ID, dim: int = DIM) -> EmbBatch:
    ids = np.asarray(env_ids, np.int64)
    x = np.random.default_rng(seq).normal(size=(len(ids), dim)).astype(np.float32)
    return emb_batch(worker, seq, ids, x, run=run, encoder="enc-0", model=model_id, t_obs_ns=time.time_ns())


def _peer(hub: str) -> list[str]:
    return [*peer_args(hub), "--log-level", "info"]


def _wait_student(session, run: str, svc, timeout_s: float = 90.0) -> None:
    with bus.LivenessWatch(session, run, "student") as watch:
        ok = watch.wait_for(bool, timeout_s=timeout_s)
    assert ok, f"student never came up:\n{svc.log()}"


def _answer(inbox: bus.Inbox, worker: str, seq: int, timeout_s: float = 20.0) -> ActBatch:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        r = inbox.get(timeout=0.5)
        if r is not None:
            msg = decode(r.payload, expect=ActBatch)
            if (msg.worker, msg.seq) == (worker, seq):
                return msg
    raise AssertionError(f"no answer for ({worker}, {seq})")


def test_student_answers_every_batch_with_its_ids(tmp_path, endpoint, start_service):
    run = "stu-ids"
    model = _policy(0)
    save_checkpoint(tmp_path / "ckpt", model, _meta(7))
    with bus.open_session(bus.embedded_config(endpoint, listen_hub=True)) as session:
        answers = bus.Inbox(session, keys.act_all(run, "student"))
        svc = start_service("student", "--run", run, "--checkpoint", str(tmp_path / "ckpt"), *_peer(endpoint))
        _wait_student(session, run, svc)
        sent = {}
        for seq in range(6):
            for worker, env_ids in (("w0", [0, 1, 2]), ("w1", [5, 3])):
                msg = _emb(run, worker, seq, env_ids)
                sent[(worker, seq)] = msg
                bus.put(session, keys.emb(run, worker), msg.encode())
        got = {}
        deadline = time.monotonic() + 30
        while len(got) < len(sent) and time.monotonic() < deadline:
            r = answers.get(timeout=0.5)
            if r is not None:
                msg = decode(r.payload, expect=ActBatch)
                assert r.key == keys.act(run, "student", msg.worker)
                got[(msg.worker, msg.seq)] = msg
        answers.close()
        (info,) = [i for i in bus.query_info(session, run, timeout_s=2.0) if i.get("service") == "student"]
    assert set(got) == set(sent), svc.log_path.read_text()
    # What `vlnav status` shows: every counter, zeros included, and the student's own figures.
    assert info["stats"]["answered"] == len(sent) and info["stats"]["dropped_batches"] == 0, info
    assert "callback error" not in svc.log_path.read_text()
    for k, reply in got.items():
        assert reply.actor == "student" and reply.policy_version == 7
        assert reply.env_ids.tolist() == sent[k].env_ids.tolist()
        assert np.allclose(reply.actions, model.act(sent[k].emb), atol=1e-6)
    assert svc.stop() == 0


def test_hot_swap_changes_the_version_with_no_missed_step(tmp_path, endpoint, start_service):
    run = "stu-swap"
    v0, v1, v2 = _policy(0), _policy(1), _policy(2)
    save_checkpoint(tmp_path / "ckpt", v0, _meta(0))
    with bus.open_session(bus.embedded_config(endpoint, listen_hub=True)) as session:
        answers = bus.Inbox(session, keys.act_all(run, "student"))
        svc = start_service(
            "student", "--run", run, "--checkpoint", str(tmp_path / "ckpt"), "--follow", run, *_peer(endpoint)
        )
        _wait_student(session, run, svc)
        policy_pub = bus.declare_publisher(session, keys.policy(run))
        versions, sent = [], {}
        for seq in range(200):  # lock-step like a sim worker: the next batch only after the answer
            if seq == 5:
                policy_pub.put(to_policy_update(run, v1, _meta(1)).encode())
            if seq > 5 and versions[-1] == 1 and 2 not in versions and seq % 3 == 0:
                stale = to_policy_update(run, v2, _meta(0))  # older version of the same learner: ignored
                policy_pub.put(stale.encode())
            msg = _emb(run, "w0", seq, [0, 1])
            sent[seq] = msg
            bus.put(session, keys.emb(run, "w0"), msg.encode())
            reply = _answer(answers, "w0", seq)
            versions.append(reply.policy_version)
            model = {0: v0, 1: v1}[reply.policy_version]
            assert np.allclose(reply.actions, model.act(msg.emb), atol=1e-6)
            if seq > 12 and versions[-1] == 1:
                break
        policy_pub.undeclare()
        answers.close()
        stats = svc.stop()
    assert versions[0] == 0 and versions[-1] == 1, versions
    assert versions == sorted(versions), versions  # one switch, never back
    assert len(versions) == len(sent)  # every step answered
    assert stats == 0
    summary = json.loads(svc.log_path.read_text().strip().splitlines()[-1])
    assert summary["stale_updates"] >= 1 and summary["swaps"] == 1
    assert summary["answered"] == len(sent)


def test_late_student_gets_the_latest_policy_by_query(endpoint, start_service):
    run = "stu-late"
    v3 = _policy(3)
    payload = to_policy_update(run, v3, _meta(3)).encode()
    with bus.open_session(bus.embedded_config(endpoint, listen_hub=True)) as session:
        # stands in for the learner's latest-policy queryable
        q = session.declare_queryable(keys.policy(run), lambda query: query.reply(query.key_expr, payload))
        answers = bus.Inbox(session, keys.act_all(run, "student"))
        svc = start_service("student", "--run", run, "--follow", run, *_peer(endpoint))
        _wait_student(session, run, svc)
        msg = _emb(run, "w0", 0, [0])
        bus.put(session, keys.emb(run, "w0"), msg.encode())
        reply = _answer(answers, "w0", 0, timeout_s=30)
        answers.close()
        q.undeclare()
    assert reply.policy_version == 3
    assert np.allclose(reply.actions, v3.act(msg.emb), atol=1e-6)
    svc.stop()


@pytest.mark.parametrize(
    "model_id, dim, expected",
    [
        ("tiny-clip", DIM, "encoder model: checkpoint 'tiny-siglip', stream 'tiny-clip'"),
        (MODEL_ID, 32, f"embedding size: checkpoint {DIM}, stream 32"),
    ],
)
def test_mismatched_checkpoint_is_refused(tmp_path, endpoint, start_service, model_id, dim, expected):
    run = "stu-mismatch"
    save_checkpoint(tmp_path / "ckpt", _policy(0), _meta(0))
    with bus.open_session(bus.embedded_config(endpoint, listen_hub=True)) as session:
        answers = bus.Inbox(session, keys.act_all(run, "student"))
        svc = start_service("student", "--run", run, "--checkpoint", str(tmp_path / "ckpt"), *_peer(endpoint))
        _wait_student(session, run, svc)
        bus.put(session, keys.emb(run, "w0"), _emb(run, "w0", 0, [0, 1], model_id=model_id, dim=dim).encode())
        code = svc.proc.wait(timeout=30)
        assert answers.get(timeout=0.5) is None  # no action was sent for the refused stream
        answers.close()
    assert code == 2
    assert expected in svc.log_path.read_text()


def test_student_needs_a_policy_source():
    from vlnav.services.learner.config import StudentConfig

    with pytest.raises(ValueError, match="checkpoint, a run to follow"):
        StudentConfig(run="r")


def test_waiting_student_drops_old_batches_instead_of_stalling_the_stream(endpoint):
    import threading

    from vlnav.services.learner import student
    from vlnav.services.learner.config import StudentConfig

    run = "stu-wait"
    stop = threading.Event()
    out = {}
    cfg = StudentConfig(run=run, follow=run, inbox_size=8, latest_query_timeout_s=0.5)
    with bus.open_session(bus.embedded_config(endpoint, listen_hub=True)) as session:
        answers = bus.Inbox(session, keys.act_all(run, "student"))
        thread = threading.Thread(target=lambda: out.update(s=student.run(cfg, bus.embedded_config(endpoint), stop)))
        thread.start()
        try:
            with bus.LivenessWatch(session, run, "student") as watch:
                assert watch.wait_for(bool, timeout_s=30)
            pub = bus.declare_publisher(session, keys.emb(run, "w0"))
            t0 = time.monotonic()
            for seq in range(60):  # no policy yet: the student cannot answer any of these
                pub.put(_emb(run, "w0", seq, [0, 1]).encode())
            assert time.monotonic() - t0 < 10  # the must-arrive publisher was never held up for long
            time.sleep(1.0)
            bus.put(session, keys.policy(run), to_policy_update(run, _policy(1), _meta(1)).encode())
            seqs = set()
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and 59 not in seqs:
                r = answers.get(timeout=0.5)
                if r is not None:
                    seqs.add(decode(r.payload, expect=ActBatch).seq)
            pub.undeclare()
        finally:
            stop.set()
            thread.join(timeout=30)
            answers.close()
    stats = out["s"]
    assert 59 in seqs and len(seqs) <= 9  # the newest batches (inbox + the one in hand) were answered
    assert stats["dropped_batches"] >= 60 - 9 and stats["answered"] == len(seqs)
