"""The expert actor over zenoh: a real `vlnav expert serve` process answers observation batches built from the
real env with the right ids and shapes, and rejects bad input without replying or dying."""

from __future__ import annotations

import time

import numpy as np
from vlnav_testing import vlnav

from vlnav.common import bus, keys
from vlnav.common import task as task_mod
from vlnav.common.env import VecEnv
from vlnav.common.messages import ActBatch, ObsBatch, decode
from vlnav.common.pursuit import PursuitExpert
from vlnav.services.expert.config import ServeConfig
from vlnav.services.expert.service import Actor


def _obs_batch(
    run: str, worker: str, seq: int, profile: str = "paper", n: int = 3, env_ids: list[int] | None = None
) -> ObsBatch:
    task = task_mod.get_profile(profile)
    with VecEnv(task, n, obs_mode="state") as env:
        for i in range(n):
            env.reset(i, 7, i)
        o = env.observe()
    ids = np.asarray(env_ids if env_ids is not None else list(range(n)), dtype=np.int64)
    return ObsBatch.from_observation(o, run, worker, seq, "expert", profile, np.arange(n, dtype=np.int64), ids)


def test_actor_core_answers_and_rejects() -> None:
    actor = Actor(ServeConfig(run="r", policy="pursuit"))
    obs = _obs_batch("r", "w1", 5, env_ids=[4, 0, 2])
    key = keys.obs("r", "w1")
    reply = actor.answer(key, obs.encode())
    assert reply is not None and reply.seq == 5 and reply.worker == "w1" and reply.actor == "expert"
    assert reply.env_ids.tolist() == [4, 0, 2] and reply.actions.shape == (3, 2)
    np.testing.assert_allclose(reply.actions, PursuitExpert(task_mod.get_profile("paper")).act(obs.state))
    stateless = _obs_batch("r", "w1", 6)
    stateless.state = stateless.state[:, :10]  # only the authors' 10 values, not our privileged fields
    assert actor.answer(key, stateless.encode()) is None
    assert actor.answer(key, b"\x00not msgpack") is None
    unknown = _obs_batch("r", "w1", 7)
    unknown.profile = "no-such-profile"
    assert actor.answer(key, unknown.encode()) is None
    # A batch whose payload names another worker than its key is refused (a lying peer).
    assert actor.answer(keys.obs("r", "w9"), _obs_batch("r", "w1", 8).encode()) is None
    assert actor.counters == {"received": 5, "answered": 0, "rejected": 4, "rows": 3}


def test_serve_over_zenoh(endpoint: str, start_service) -> None:
    run = "exptest"
    svc = start_service(
        "expert",
        "serve",
        "--run",
        run,
        "--policy",
        "ppo",
        "--id",
        "t1",
        "--log-level",
        "info",
        "--mode",
        "peer",
        "--listen",
        endpoint,
    )
    with bus.open_session(bus.BusConfig(mode="peer", connect=(endpoint,))) as session:
        with bus.LivenessWatch(session, run, "expert") as watch:
            assert watch.wait_for(lambda ids: "t1" in ids, timeout_s=60), svc.log()
        with bus.Inbox(session, keys.act_all(run, "expert")) as inbox:
            # Bad input first: garbage bytes, then a batch without privileged state. Neither gets an answer.
            session.put(keys.obs(run, "wA", keys.NO_ROUTE), b"garbage")
            stateless = _obs_batch(run, "wA", 0)
            stateless.state = stateless.state[:, :10]
            session.put(keys.obs(run, "wA", keys.NO_ROUTE), stateless.encode())
            sent = {
                ("wA", 1): _obs_batch(run, "wA", 1, env_ids=[2, 5, 9]),
                ("wB", 0): _obs_batch(run, "wB", 0, profile="reference", n=4),
            }
            for (worker, _), obs in sent.items():
                session.put(keys.obs(run, worker, keys.NO_ROUTE), obs.encode())
            replies = {}
            deadline = time.monotonic() + 30
            while len(replies) < 2 and time.monotonic() < deadline:
                item = inbox.get(timeout=0.5)
                if item is not None:
                    act = decode(item.payload, expect=ActBatch)
                    assert item.key == keys.act(run, "expert", act.worker)
                    replies[(act.worker, act.seq)] = act
            assert set(replies) == set(sent), svc.log()
            for ident, obs in sent.items():
                act = replies[ident]
                assert act.env_ids.tolist() == obs.env_ids.tolist()
                assert act.actions.shape == (len(obs.env_ids), 2) and act.actions.dtype == np.float32
                assert np.all(np.abs(act.actions) <= 1.0)
            assert inbox.get(timeout=0.5) is None  # nothing for the rejected batches
            info = [i for i in bus.query_info(session, run, timeout_s=2.0) if i.get("service") == "expert"]
            assert info and info[0]["stats"]["rejected"] == 2 and info[0]["stats"]["answered"] == 2
    assert svc.proc.poll() is None, "the actor must keep running after bad input"
    svc.stop()
    log = svc.log_path.read_text()
    assert "malformed message" in log and "without privileged state" in log


def test_serve_refuses_missing_checkpoint(tmp_path) -> None:
    proc = vlnav("expert", "serve", "--checkpoint", str(tmp_path / "none.zip"), check=False, timeout=60)
    assert proc.returncode != 0 and "checkpoint file not found" in proc.stderr


def test_evaluation_over_bus_matches_in_process(tmp_path) -> None:
    """A real `vlnav sim` worker driven by a real `vlnav expert serve` runs the same episodes as the
    in-process evaluation (episodes are fixed by seed and index; pursuit is deterministic)."""
    from vlnav.services.experiments import expert_eval as evaluate
    from vlnav.services.expert.config import ExpertEvalConfig

    cfg = ExpertEvalConfig(profile="reference", policy="pursuit", episodes=6, num_envs=3, seed=11)
    over_bus = evaluate.run_over_bus(cfg, tmp_path / "logs", run="expbus", timeout_s=120)
    local = evaluate.run_in_process(cfg)
    assert [r["episode"] for r in over_bus] == list(range(6))
    assert [(r["target"], r["outcome"], r["steps"]) for r in over_bus] == [
        (r["target"], r["outcome"], r["steps"]) for r in local
    ]


def test_serve_options_match_config_fields() -> None:
    """The typer command is a thin adapter: every ServeConfig setting a user may choose has an option."""
    import dataclasses

    from typer.main import get_command

    from vlnav.services.cli import app

    serve = get_command(app).commands["expert"].commands["serve"]
    options = {p.name for p in serve.params}
    fields = {f.name for f in dataclasses.fields(ServeConfig)} - {"inbox_size"}
    assert fields <= options, fields - options
