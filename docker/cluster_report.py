"""Last stage of the compose experiment: the report from the stages' JSON files, then the `.done` marker.

    python3 cluster_report.py RUN_DIR

Reads RUN_DIR/collect.json (expert demonstrations), eval_student.json and eval_expert.json (written by
`vlnav evaluate --json`) and RUN_DIR/bc/bc_loss.csv, and writes RUN_DIR/report/ with the evaluator's report
writer (services/evaluator/report/, write_report), the same one `vlnav pipeline` uses. Touching RUN_DIR/.done then stops
every long-running service of the run (docker/entrypoint.sh VLNAV_STOP_FILE), so `docker compose up` exits.
The marker is written even when the report fails, so a broken stage never leaves the cluster hanging; the
exit status says whether the report was written.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import sys
import time
from pathlib import Path

log = logging.getLogger("cluster_report")


def load(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SystemExit(f"cluster_report: cannot read {path}: {exc}") from None


def meta(run_dir: Path, collect: dict, student: dict) -> dict:
    from vlnav.common import __version__

    model = os.environ.get("VLNAV_MODEL", "tiny-siglip")
    return {
        "model": model,
        "is_tiny": model.startswith("tiny-"),
        "profile": student["config"].get("profile", os.environ.get("VLNAV_PROFILE", "paper")),
        "prompt_style": student["config"].get("prompt_style", "spatial"),
        "seed": int(student["config"]["seed"]),
        "train_episodes": int(collect["config"]["episodes"]),
        "eval_episodes": int(student["config"]["episodes"]),
        "vlnav_version": __version__,
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": f"docker compose on {socket.gethostname()}",
        "train_seed": int(collect["config"]["seed"]),
        "expert": os.environ.get("VLNAV_EXPERT_POLICY", "pursuit"),
        "bus run": run_dir.name,
    }


def main(argv: list[str]) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s report %(levelname)s: %(message)s")
    if len(argv) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    run_dir = Path(argv[0])
    try:
        from vlnav.services.evaluator import write_report

        collect = load(run_dir / "collect.json")
        student = load(run_dir / "eval_student.json")
        expert = load(run_dir / "eval_expert.json")
        expert_label = f"expert ({os.environ.get('VLNAV_EXPERT_POLICY', 'pursuit')})"
        results = {expert_label: expert["records"], "student (joint, spatial prompt)": student["records"]}
        history = run_dir / "bc" / "bc_loss.csv"
        extras = {"demonstrations": collect["summary"], "cluster": "docker compose (compose.yaml)"}
        paths = write_report(
            run_dir / "report",
            results,
            meta(run_dir, collect, student),
            bc_history_csv=history if history.is_file() else None,
            extras=extras,
        )
        for name, path in paths.items():
            log.info("%s: %s", name, path)
        s, e = student["summary"], expert["summary"]
        log.info(
            "student success %.3f, expert success %.3f over %d episodes", s["success_rate"], e["success_rate"], s["n"]
        )
        return 0
    finally:
        (run_dir / ".done").touch()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
