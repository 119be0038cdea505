"""`vlnav evaluate` against real sim worker processes: same seeds give the same result with 1 or 2 workers."""

from __future__ import annotations

import json
import threading

from services.evaluator.config import EvalConfig
from services.evaluator.launcher import Launcher, hub_session
from services.evaluator.metrics import summarize
from services.evaluator.service import evaluate

# Which worker or env slot ran an episode is allowed to differ; nothing else is.
PLACEMENT = ("worker", "env_id")


def _run(tmp_path, run, workers, envs):
    cfg = EvalConfig(run=run, driver="expert", expert_policy="scripted", episodes=8, seed=11, workers=workers,
                     envs=envs, embedded="always", timeout_s=240)
    seen = []
    with hub_session() as (session, hub), Launcher(tmp_path / run, hub) as launcher:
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
