"""Health-based routing: a real sim worker beside a silent encoder token and a healthy replica routes around
the silent one at once; a replica that answers its info query but misses a deadline is demoted (and
`vlnav status` says so), and is routed to again once it answers."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from vlnav_testing import vlnav

from vlnav.common import bus, keys
from vlnav.common.messages import EmbBatch, ObsBatch
from vlnav.common.node import Node
from vlnav.common.routing import EncoderHealth, pick_encoder


def test_health_rules() -> None:
    h = EncoderHealth(confirm_wait_s=0.2, retry_after_s=0.3)
    live = ["enc0", "enc1"]
    assert pick_encoder(0, live, [], h) is None  # nobody confirmed yet, and they may still confirm: wait
    h.confirmed("enc1")
    assert pick_encoder(0, live, [], h) == "enc1"  # the unconfirmed enc0 (worker 0's stable choice) is skipped
    h.confirmed("enc0")
    assert pick_encoder(0, live, [], h) == "enc0"
    h.missed("enc0")
    assert [pick_encoder(0, live, [], h) for _ in range(3)] == ["enc1"] * 3 and "enc0" in h.report()
    time.sleep(0.35)
    assert pick_encoder(0, live, [], h) == "enc0"  # one trial batch once the back-off has passed
    assert pick_encoder(0, live, [], h) == "enc1"  # and only one while it is out
    h.missed("enc0")  # the trial missed too: backs off longer
    assert "missed 2 deadline(s)" in h.report()["enc0"]
    assert h.answered("enc0") and h.report() == {}  # any answer brings it back
    h2 = EncoderHealth(confirm_wait_s=0.0)
    assert pick_encoder(0, ["x"], [], h2) == "x"  # nothing ever confirmed: the stable choice, someone must try


def _status(endpoint: str, run: str) -> list[dict]:
    return json.loads(vlnav("status", "--run", run, "--json", "--connect", endpoint, "--mode", "client").stdout)


def _sim_stats(endpoint: str, run: str) -> dict:
    rows = [r for r in _status(endpoint, run) if r["service"] == "sim" and "stats" in r]
    return rows[0]["stats"] if rows else {}


def _until(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        assert time.monotonic() < deadline, what
        time.sleep(0.3)
    return value


class FakeEncoder(threading.Thread):
    """An encoder replica in this process: its token and info query answer; it answers batches only while
    ``healthy`` is set (a hung model thread otherwise)."""

    def __init__(self, session, run: str, ident: str) -> None:
        super().__init__(daemon=True)
        self.run_name, self.enc_id = run, ident
        self.node = Node(session, run, "encoder", ident, counters=("encoded",))
        self.box = self.node.inbox(keys.obs_for_encoder(run, ident))
        self.healthy = threading.Event()
        self.node.announce()

    def run(self) -> None:
        for _key, obs in self.node.receive(self.box, ObsBatch):
            if obs is None or not self.healthy.is_set():
                continue
            zeros = np.zeros((len(obs.env_ids), 4), np.float32)
            emb = EmbBatch.answering(obs, zeros, encoder=self.enc_id, model="fake", kind="image")
            self.node.put(keys.emb(self.run_name, obs.worker), emb.encode())
            self.node.counters["encoded"] += 1


@pytest.mark.slow
def test_a_silent_token_and_a_hung_replica_are_routed_around(endpoint: str, start_service) -> None:
    run = "rh"
    with bus.open_session(bus.BusConfig(mode="router", listen=(endpoint,))) as session:
        start_service("scripted-actor", "--run", run, "--connect", endpoint, "--mode", "client")
        silent = session.liveliness().declare_token(keys.alive(run, "encoder", "enc0"))  # a token, nothing else
        healthy = FakeEncoder(session, run, "enc1")
        healthy.healthy.set()
        healthy.start()
        sim = start_service(
            "sim", "--run", run, "--obs-mode", "pixels", "--num-envs", "1", "--episodes", "0",
            "--task", "image_size_px=32", "--resend-after-s", "1", "--connect", endpoint, "--mode", "client",
        )  # fmt: skip
        stats = _until(lambda: (s := _sim_stats(endpoint, run)).get("batches", 0) >= 30 and s, 120, sim.log())
        assert stats["resends"] == 0 and stats["encoder_demotions"] == 0  # enc0 never got a batch
        assert "unconfirmed" in stats["encoders_not_healthy"]["enc0"]
        rows = {(r["service"], r["id"]): r for r in _status(endpoint, run)}
        assert "no info reply" in rows[("encoder", "enc0")]["health"]
        assert "sim0: unconfirmed" in rows[("encoder", "enc0")]["health"]
        assert "health" not in rows[("encoder", "enc1")]

        # A hung replica: its info query answers (so it is confirmed), its batches do not.
        silent.undeclare()
        hung = FakeEncoder(session, run, "enc0")
        hung.start()
        stats = _until(lambda: (s := _sim_stats(endpoint, run)).get("encoder_demotions", 0) >= 1 and s, 60, sim.log())
        assert "demoted" in stats["encoders_not_healthy"]["enc0"]
        table = vlnav("status", "--run", run, "--connect", endpoint, "--mode", "client").stdout
        assert "encoder/enc0: ! sim0: demoted: missed 1 deadline(s)" in table, table
        before = _sim_stats(endpoint, run)["batches"]
        # Routed around: the worker keeps going (ten more batches, however long a loaded machine takes for them).
        _until(lambda: _sim_stats(endpoint, run)["batches"] > before + 10, 60, sim.log())

        hung.healthy.set()  # it answers again: after its trial batch it is healthy and gets batches again
        _until(lambda: _sim_stats(endpoint, run).get("encoders_not_healthy") == {}, 60, sim.log())
        assert hung.node.counters["encoded"] >= 1
        assert sim.stop() == 0
        for enc in (healthy, hung):
            enc.node.stop.set()
            enc.join(5)
            enc.node.close()
