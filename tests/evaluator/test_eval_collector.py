"""EpisodeCollector over a real zenoh session pair: filters by driver and seed, drops duplicates and junk."""

from __future__ import annotations

import time

import pytest
from vlnav_testing import episode_event, reached

from vlnav.common import bus, keys
from vlnav.services.evaluator.service import EpisodeCollector
from vlnav.services.experiments.config import PipelineConfig
from vlnav.services.stack.config import EvalConfig


def ev(episode, driver="student", seed=3, event="end", outcome="success", worker="sim0"):
    return episode_event(
        "c", worker, episode, event=event, outcome=outcome, target=1, seed=seed, driver=driver, steps=10
    ).encode()


def test_collector_keeps_first_end_of_wanted_episodes(endpoint):
    with (
        bus.open_session(bus.embedded_config(endpoint, listen_hub=True)) as hub,
        bus.open_session(bus.embedded_config(endpoint)) as peer,
    ):
        col = EpisodeCollector(hub, "c", "student", 3, 3)
        # The collector's subscription has reached the peer when the peer's publishers match it.
        pubs = dict(
            zip(("sim0", "sim1"), reached(peer, keys.episode("c", "sim0"), keys.episode("c", "sim1")), strict=True)
        )
        payloads = [
            ev(0, event="start"),
            ev(0),
            ev(0, outcome="timeout", worker="sim1"),
            ev(1, driver="expert"),
            ev(1, seed=4),
            ev(7),
            b"junk",
            ev(1, outcome="wrong_sphere"),
            ev(2),
        ]
        workers = ["sim0"] * len(payloads)
        workers[2] = "sim1"  # each on its own worker's key: a payload contradicting its key is refused
        for w, p in zip(workers, payloads, strict=True):
            pubs[w].put(p)
        deadline = time.monotonic() + 10
        while not col.done and time.monotonic() < deadline:
            col.drain(0.2)
        col.close()
    assert col.done and col.missing() == []
    recs = col.sorted_records()
    assert [r["outcome"] for r in recs] == ["success", "wrong_sphere", "success"]
    assert col.successes == 2
    assert col.counts["duplicate"] == 1 and col.counts["malformed"] == 1 and col.counts["other"] == 3


def test_configs_reject_bad_values():
    with pytest.raises(ValueError, match="'pilot'"):
        EvalConfig(driver="pilot")
    with pytest.raises(ValueError, match="eval_seed"):
        PipelineConfig(train_seed=5, eval_seed=5)
    assert PipelineConfig(num_workers=2, num_envs=0).envs_for(30) == 15
    assert PipelineConfig(num_workers=2, num_envs=0).envs_for(100) == 16
    assert PipelineConfig(num_workers=2, num_envs=3).envs_for(100) == 3
