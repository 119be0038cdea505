"""`vlnav evaluate` against real sim worker processes: same seeds give the same result with 1 or 2 workers."""

from __future__ import annotations

import dataclasses
import json
import threading

from vlnav.services.evaluator import summarize
from vlnav.services.stack import description
from vlnav.services.stack.config import EvalConfig
from vlnav.services.stack.evaluate import evaluate
from vlnav.services.stack.launcher import Launcher, hub_session

# Which worker or env slot ran an episode is allowed to differ; nothing else is.
PLACEMENT = ("worker", "env_id")


def _scripted(**fields) -> EvalConfig:
    """An evaluation of the scripted expert (no model to load), with time for a loaded machine."""
    return EvalConfig(driver="expert", expert_policy="scripted", timeout_s=240, **fields)


def _run(tmp_path, run, workers, envs, serial=False):
    cfg = _scripted(run=run, episodes=8, seed=11, num_workers=workers, num_envs=envs, embedded="always")
    seen = []
    with hub_session() as (session, hub), Launcher(tmp_path / run, hub, serial=serial) as launcher:
        records = evaluate(session, cfg, threading.Event(), launcher, lambda d, n, ok: seen.append(d))
        assert launcher.children == {}, "embedded services must be stopped after the evaluation"
    assert seen[-1] == 8
    return records


def test_one_and_two_workers_agree(tmp_path):
    one = _run(tmp_path, "w1", workers=1, envs=4)
    two = _run(tmp_path, "w2", workers=2, envs=2)
    assert [r["episode"] for r in one] == list(range(8))
    assert {r["worker"] for r in two} == {"sim0", "sim1"}
    strip = [[{k: v for k, v in r.items() if k not in PLACEMENT} for r in rs] for rs in (one, two)]
    assert strip[0] == strip[1]
    assert json.dumps(summarize(one)) == json.dumps(summarize(two))
    assert summarize(one)["success_rate"] > 0.5  # the scripted pursuit expert reaches most targets


def test_serial_mode_runs_the_same_stack_in_this_process(tmp_path):
    """The same stack description, its services as threads of this process: the same records."""
    serial = _run(tmp_path, "s1", workers=2, envs=2, serial=True)
    procs = _run(tmp_path, "p1", workers=2, envs=2)
    assert [{k: v for k, v in r.items() if k not in PLACEMENT} for r in serial] == [
        {k: v for k, v in r.items() if k not in PLACEMENT} for r in procs
    ]
    assert (tmp_path / "s1" / "configs" / "s1-sim0.json").is_file()  # the run records each service's config
    assert "in-process" in (tmp_path / "s1" / "s1-sim0.log").read_text()
    assert not [t.name for t in threading.enumerate() if t.name.startswith("vlnav-")]  # every service stopped


def test_auto_uses_running_services(tmp_path):
    """With sims of the run already alive, evaluate starts nothing and collects what they produce."""
    cfg = _scripted(run="live", episodes=4, seed=2, num_workers=1, num_envs=4, embedded="auto")
    (sim,) = description.sims(
        "live", "expert", 4, 2, profile="paper", num_workers=1, num_envs=4, evaluation=True, obs_mode="state", prefix=""
    )
    with hub_session() as (session, hub), Launcher(tmp_path, hub) as cluster:
        cluster.start_service(sim)
        cluster.wait_alive(session, "live", "sim", 1, timeout_s=120)
        # The sims wait for their driver; it appears only once the evaluator listens (started from a thread).
        result = {}
        t = threading.Thread(target=lambda: result.setdefault("r", evaluate(session, cfg, threading.Event(), None)))
        t.start()
        cluster.start_service(description.expert("live", "scripted", name="expert"))
        t.join(240)
        assert not t.is_alive()
        assert set(cluster.children) == {"sim0", "expert"}  # nothing else was started
    assert [r["episode"] for r in result["r"]] == [0, 1, 2, 3]


def test_a_step_limit_ends_every_episode_at_it(tmp_path):
    """`max_episode_steps` replaces the profile's 1,000: the scripted expert, which needs 100 steps or more
    here, times out at the limit in every episode (the stack in this process: a test of the setting's path)."""
    cfg = _scripted(run="short", episodes=3, seed=11, num_workers=1, num_envs=3, embedded="always")
    cfg = dataclasses.replace(cfg, max_episode_steps=6)
    with hub_session() as (session, hub), Launcher(tmp_path / "short", hub, serial=True) as launcher:
        records = evaluate(session, cfg, threading.Event(), launcher, lambda d, n, ok: None)
    assert [(r["steps"], r["outcome"]) for r in records] == [(6, "timeout")] * 3
