"""Demonstration collection on Docker Swarm at S sims x E encoders, beside compose on one host, in one run.

    DOCKER_HOST=... python3 docker/bench_swarm.py --image vlnav:latest [--swarm 1x1,2x1,2x2] [--compose 1x1]
                                                  [--episodes 8] [--json OUT]

Each swarm setting is `vlnav swarm stack --sims S --replicas encoder=E` deployed as its own stack; it is timed
from "every sim is on the bus" to collect's marker (every episode ended), then the recorder's marker (MCAP
closed), and the stack is removed. Each compose setting is docker/bench_scaling.py's measurement (the
collection stage of compose.yaml). The episodes are the same everywhere (seed 0, 2 envs per sim, max_steps=90),
so the env steps are the same and the rates compare directly; the accounting (batches encoded once) is read
from each recording. Needs a running engine in a swarm (docker swarm init) and docker-compose; run as root
(it reads the runs volume's mount point).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "docker"))
from bench_scaling import encode_accounting, measure, report, result_row, run_options  # noqa: E402


def sh(*args: str, timeout: float = 600, check: bool = True) -> str:
    done = subprocess.run(list(args), capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    if check and done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} -> {done.returncode}: {done.stderr[-2000:]}")
    return done.stdout


def live_sims(stack: str, run: str) -> int:
    for c in sh("docker", "ps", "-q", "--filter", f"label=com.docker.swarm.service.name={stack}_router").split():
        out = sh("docker", "exec", c, "vlnav", "status", "--json", "--run", run, "--timeout-s", "2", check=False)
        if out.strip().startswith("["):
            return sum(r.get("service") == "sim" for r in json.loads(out))
    return 0


def measure_swarm(image: str, sims: int, encoders: int, episodes: int, envs: int, task: str) -> dict:
    stack, run = f"vlnavbench{sims}x{encoders}s{os.getpid()}", "bench"
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "stack.yml"
        sh(
            os.environ.get("VLNAV", str(ROOT / ".venv" / "bin" / "vlnav")), "swarm", "stack", "--out", str(out), "--image", image,
            "--sims", str(sims), "--replicas", f"encoder={encoders}", "--router-port", "0",
            "--set", f"run={run}", "--set", f"train_episodes={episodes}", "--set", f"envs={envs}",
            "--set", f"sim_task={task}",
        )  # fmt: skip
        try:
            sh("docker", "stack", "deploy", "--resolve-image", "never", "-c", str(out), stack)
            while live_sims(stack, run) < sims:
                time.sleep(1)
            t0 = time.monotonic()
            mount = sh("docker", "volume", "inspect", "-f", "{{.Mountpoint}}", f"{stack}_runs").strip()
            run_dir = Path(mount) / run
            while not list(run_dir.glob(".swarm-*-done-collect")):
                time.sleep(0.5)
            wall = time.monotonic() - t0
            while not list(run_dir.glob(".swarm-*-done-recorder")):
                time.sleep(0.5)
            summary = json.loads((run_dir / "collect.json").read_text())
            accounting = encode_accounting(run_dir / "demos")
        finally:
            sh("docker", "stack", "rm", stack, check=False)
            for _ in range(90):
                if not sh("docker", "ps", "-aq", "--filter", f"label=com.docker.stack.namespace={stack}").split():
                    break
                time.sleep(2)
            for volume in ("runs", "models"):
                sh("docker", "volume", "rm", f"{stack}_{volume}", check=False)
    return result_row(f"swarm: {sims} sim x {encoders} encoder", sims, encoders, summary["records"], wall, accounting)


def main() -> int:
    p = run_options(argparse.ArgumentParser(description=__doc__.split("\n\n")[0]))
    p.add_argument("--swarm", default="1x1,2x1,2x2", help="SIMSxENCODERS on swarm, comma separated")
    p.add_argument("--compose", default="1x1", help="SIMSxENCODERS on compose (one host), comma separated; '' none")
    a = p.parse_args()
    plan = [("compose", s) for s in a.compose.split(",") if s] + [("swarm", s) for s in a.swarm.split(",") if s]
    rows = []
    for how, setting in plan:
        sims, encoders = (int(x) for x in setting.split("x"))
        if how == "swarm":
            row = measure_swarm(a.image, sims, encoders, a.episodes, a.envs, a.task)
        else:
            row = measure(a.image, sims, encoders, a.episodes, a.envs, a.task)
            row["setting"] = f"compose: {row['setting']}"
        row["ratio"] = round(row["env_steps_per_s"] / (rows[0] if rows else row)["env_steps_per_s"], 2)
        rows.append(row)
        print(json.dumps(row), flush=True)
    report(rows, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
