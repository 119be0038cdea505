"""Strict trust: a version that is not an int, a payload contradicting its key, a shape too large, each refused
with a message naming the field; a real sim worker never applies an action batch whose actor lies."""

from __future__ import annotations

import json
import subprocess
import time

import msgpack
import numpy as np
import pytest
from vlnav_testing import VLNAV, episode_event, reached

from vlnav.common import bus, keys
from vlnav.common.messages import ActBatch, MessageError, ObsBatch, check_key, decode


def _act(actor: str = "expert", worker: str = "sim0", seq: int = 0, n: int = 1) -> ActBatch:
    return ActBatch(
        run="t", worker=worker, seq=seq, actor=actor, env_ids=np.arange(n), actions=np.zeros((n, 2), np.float32)
    )


def _with(payload: bytes, **changes) -> bytes:
    body = msgpack.unpackb(payload, raw=False)
    body.update(changes)
    return msgpack.packb(body, use_bin_type=True)


@pytest.mark.parametrize("version", [True, 1.0, "1", None])
def test_version_must_be_an_int(version) -> None:
    with pytest.raises(MessageError, match="v: the schema version must be an integer"):
        decode(_with(_act().encode(), v=version))
    assert decode(_with(_act().encode(), v=1)).actor == "expert"  # the same payload with an int passes


def test_payload_must_agree_with_its_key() -> None:
    payload = _act(actor="student").encode()
    with pytest.raises(MessageError, match=r"act.actor: the payload says 'student'.*'expert'"):
        decode(payload, key=keys.act("t", "expert", "sim0"))
    with pytest.raises(MessageError, match="act.worker"):
        decode(_act(worker="sim9").encode(), key=keys.act("t", "expert", "sim0"))
    with pytest.raises(MessageError, match="act.run"):
        decode(_act().encode(), key=keys.act("other", "expert", "sim0"))
    with pytest.raises(MessageError, match="on a 'emb' key"):
        decode(_act().encode(), key=keys.emb("t", "sim0"))
    check_key(decode(payload), keys.act("t", "student", "sim0"))  # the truthful key passes


def test_a_huge_shape_says_what_limit_it_broke() -> None:
    body = msgpack.unpackb(_act().encode(), raw=False)
    body["actions"] = {"dtype": "float32", "shape": [2, 2**40], "data": b""}
    with pytest.raises(MessageError, match=r"act.actions: shape \[2, 1099511627776\] has a dimension over 2147483648"):
        decode(msgpack.packb(body, use_bin_type=True))


def _info(session, run: str, service: str, ident: str) -> dict:
    for reply in session.get(keys.info(run, service, ident), timeout=2.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_string())
    return {}


def test_a_real_worker_refuses_an_action_batch_whose_actor_lies(endpoint: str, tmp_path) -> None:
    """`act/expert/sim0` carrying `actor: "student"`: counted as bad, never applied; the truthful one is."""
    run = "trust"
    log = (tmp_path / "sim.log").open("w")
    with bus.open_session(bus.BusConfig(mode="peer", listen=(endpoint,))) as session:
        obs = bus.Inbox(session, keys.obs_all(run))
        proc = subprocess.Popen(
            [*VLNAV, "sim", "--run", run, "--obs-mode", "state", "--num-envs", "2", "--episodes", "0",
             "--resend-after-s", "30", "--mode", "peer", "--connect", endpoint],
            stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        try:
            item = obs.get(timeout=60)
            assert item is not None, (tmp_path / "sim.log").read_text()
            first = decode(item.payload, expect=ObsBatch)
            lie = ActBatch(
                run=run, worker=first.worker, seq=first.seq, actor="student",
                env_ids=first.env_ids, actions=np.zeros((len(first.env_ids), 2), np.float32),
            )  # fmt: skip
            bus.put(session, keys.act(run, "expert", first.worker), lie.encode())
            deadline = time.monotonic() + 20
            while _info(session, run, "sim", first.worker).get("stats", {}).get("bad_act", 0) < 1:
                assert time.monotonic() < deadline, "the lying batch was never counted"
                time.sleep(0.2)
            stats = _info(session, run, "sim", first.worker)["stats"]
            assert stats["env_steps"] == 0 and stats["batches"] == 1  # not applied: the worker still waits
            truth = ActBatch(
                run=run, worker=first.worker, seq=first.seq, actor="expert",
                env_ids=first.env_ids, actions=np.zeros((len(first.env_ids), 2), np.float32),
            )  # fmt: skip
            bus.put(session, keys.act(run, "expert", first.worker), truth.encode())
            second = obs.get(timeout=20)
            assert second is not None and decode(second.payload).seq == first.seq + 1
            stats = _info(session, run, "sim", first.worker)["stats"]
            assert stats["env_steps"] == 2 and stats["bad_act"] == 1
        finally:
            proc.terminate()
            assert proc.wait(20) == 0
            obs.close()
            log.close()


def test_duplicate_episode_ends_are_counted_once(endpoint: str) -> None:
    """The evaluator (the counter of episodes outside the recorder) keeps the first end of an episode."""
    from vlnav.services.evaluator import EpisodeCollector

    def end(outcome: str) -> bytes:
        return episode_event("d", "sim0", 0, outcome=outcome, seed=1, steps=5).encode()

    with (
        bus.open_session(bus.embedded_config(endpoint, listen_hub=True)) as hub,
        bus.open_session(bus.embedded_config(endpoint)) as peer,
    ):
        col = EpisodeCollector(hub, "d", "expert", 1, 1)
        (pub,) = reached(peer, keys.episode("d", "sim0"))  # the collector's subscription has reached the peer
        for outcome in ("success", "success", "timeout"):
            pub.put(end(outcome))
        deadline = time.monotonic() + 10
        while col.counts["duplicate"] < 2 and time.monotonic() < deadline:
            col.drain(0.2)
        col.close()
    assert len(col.records) == 1 and col.records[0]["outcome"] == "success" and col.counts["duplicate"] == 2
