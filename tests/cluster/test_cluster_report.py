"""docker/cluster_report.py, the compose experiment's last stage, in this process: from the stages' JSON files
(as `vlnav evaluate --json` writes them) to the report, with the meta the report writer requires (a key it no
longer knew once failed the compose and swarm runs in containers, and nothing outside them showed it)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from vlnav_testing import episode_record

from vlnav.services.evaluator import summarize

ROOT = Path(__file__).resolve().parents[2]


def _cluster_report():
    spec = importlib.util.spec_from_file_location("cluster_report", ROOT / "docker" / "cluster_report.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _stage(path: Path, episodes: int, seed: int, outcomes: list[str]) -> None:
    records = [episode_record(i, outcome=o, seed=seed) for i, o in enumerate(outcomes)]
    config = {"episodes": episodes, "seed": seed, "profile": "paper", "prompt_style": "spatial"}
    path.write_text(json.dumps({"config": config, "summary": summarize(records), "records": records}))


def test_the_cluster_report_writes_the_report_from_the_stages_json(tmp_path: Path) -> None:
    run = tmp_path / "exp"
    run.mkdir()
    _stage(run / "collect.json", 3, 0, ["success"] * 3)
    _stage(run / "eval_student.json", 3, 7, ["success", "timeout", "out_of_bounds"])
    _stage(run / "eval_expert.json", 3, 7, ["success"] * 3)
    assert _cluster_report().main([str(run)]) == 0
    doc = json.loads((run / "report" / "report.json").read_text())
    assert doc["meta"]["model"] == "tiny-siglip" and doc["meta"]["bus run"] == "exp"
    assert doc["policies"]["student (joint, spatial prompt)"]["summary"]["successes"] == 1
    assert (run / ".done").is_file()  # the marker that stops the cluster's long-running services
