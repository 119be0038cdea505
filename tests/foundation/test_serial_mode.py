"""Serial mode (common.cli.InProcess): the same command bodies that `vlnav <command>` runs, as threads of one
process on a real zenoh mesh, so a test can run a stack without a process start per service."""

from __future__ import annotations

import threading

from vlnav.common import bus
from vlnav.common.cli import InProcess
from vlnav.services.evaluator import EpisodeCollector
from vlnav.services.sim import ActorConfig, SimConfig
from vlnav.services.stack.description import command_of


def _command(config: type):
    return command_of(config)[1]


def test_a_sim_worker_and_an_actor_run_as_threads_and_finish_their_episodes(endpoint: str) -> None:
    hub = bus.embedded_config(endpoint, listen_hub=True)
    peer = bus.embedded_config(endpoint)
    with bus.open_session(hub) as session:
        collector = EpisodeCollector(session, "serial", "expert", seed=3, episodes=6)
        actor = InProcess(_command(ActorConfig), ActorConfig(run="serial", ident="pursuit"), peer)
        sims = [
            InProcess(
                _command(SimConfig),
                SimConfig(
                    run="serial",
                    obs_mode="state",
                    num_envs=2,
                    episodes=6,
                    seed=3,
                    worker_index=i,
                    num_workers=2,
                    wait_for=("expert",),
                ),
                peer,
                name=f"sim{i}",
            )
            for i in range(2)
        ]
        try:
            for sim in sims:
                sim.thread.join(60)
                assert not sim.alive() and sim.error is None, sim.error
            collector.drain(2.0)
            assert collector.done, collector.missing()
            assert sorted(r["episode"] for r in collector.sorted_records()) == list(range(6))
            assert actor.alive()  # a service thread runs until its own stop event
        finally:
            assert actor.stop(10.0)
            collector.close()
    assert actor.error is None and actor.result["answered"] > 0
    assert threading.active_count() < 50  # nothing left spinning per service
