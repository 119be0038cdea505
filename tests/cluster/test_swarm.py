"""The swarm stack for real: a single-node Docker Swarm on this machine's engine (a real swarm), the stack file
of `vlnav swarm stack` deployed with `docker stack deploy`, scaled and faulted while it runs.

The whole staged experiment runs (collect, train, evaluate, report) with 3 shares of the demonstrations: the
sims start with 2 replicas and 1 encoder, are scaled to 3 sims and 2 encoders once on the bus, then one sim
task's container and one encoder task's container are killed (`docker kill`). Swarm starts both again in their
slots (restart_policy on-failure), the experiment still ends by itself with its report, every demonstration
episode is in collect.json and has its end event in the MCAP, and `docker stack rm` leaves nothing of the stack.
A second test deploys it with `--tls-secrets`: the services join over tls/ with the password, an outsider cannot.
The swarm is created by the tests when the engine had none, and left (`docker swarm leave --force`) at the end.

Needs root and a Docker engine it can start (docker/start-dockerd.sh); skips otherwise, like the compose tests.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest
from test_docker_cluster import ROOT, build_project_image, engine, sh  # noqa: F401  (engine: the fixture)
from vlnav_testing import IN_TREE_BUILDS

IMAGE = "vlnav:swarmtest"
"""The test's own tag: a `vlnav:test` rebuilt by another test meanwhile must not change running tasks' image."""
STACK = f"vlnavsw{os.getpid()}"
RUN = "sw"
EPISODES = 48
"""16 episodes a share: the sims must still be running when they are counted, scaled and killed."""
SHARES = 3
LONG_EPISODES = "success_radius_m=0.001"
"""No expert gets within 1 mm of a sphere's centre, so no episode ends early by success. Episodes still end
out of bounds (about 100 steps: a share of 4 episodes on 2 envs once lasted 10 s, and a CI run never saw 2 sims
live at once), hence the 16 episodes of a share (at least about 30 s)."""

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800), pytest.mark.xdist_group(IN_TREE_BUILDS)]


@pytest.fixture(scope="module")
def swarm_image(engine):  # noqa: F811
    t0 = time.monotonic()
    sh("docker/build-base-image.sh", "vlnav-base:bookworm", timeout=900)
    if not list((ROOT / "docker" / "wheels").glob("torch-*.whl")):
        sh("docker/fetch-wheels.sh", timeout=900)
    build_project_image(IMAGE)
    print(f"image built in {time.monotonic() - t0:.0f} s")
    return IMAGE


@pytest.fixture(scope="module")
def swarm(engine):  # noqa: F811
    """A single-node swarm: the engine's own when it is in one, else one made here and left at the end."""
    state = sh("docker", "info", "-f", "{{.Swarm.LocalNodeState}}").stdout.strip()
    made = state != "active"
    if made:
        sh("docker", "swarm", "init", "--advertise-addr", "127.0.0.1", timeout=120)
    yield
    if made:
        sh("docker", "swarm", "leave", "--force", check=False, timeout=120)


def generate(out: Path, *args: str) -> Path:
    from typer.testing import CliRunner

    from vlnav.services.cli import app

    done = CliRunner().invoke(app, ["swarm", "stack", "--out", str(out), *args])
    assert done.exit_code == 0, done.output
    return out


def containers(service: str) -> list[str]:
    return sh("docker", "ps", "-q", "--filter", f"label=com.docker.swarm.service.name={STACK}_{service}").stdout.split()


def status() -> list[dict]:
    """`vlnav status` inside the router's task (the bus is reachable from there)."""
    for c in containers("router"):
        done = sh("docker", "exec", c, "vlnav", "status", "--json", "--run", RUN, "--timeout-s", "2", check=False)
        if done.returncode == 0 and done.stdout.strip().startswith("["):
            return json.loads(done.stdout)
    return []


def live(kind: str) -> int:
    return sum(r.get("service") == kind for r in status())


def recorded_episode_ends() -> int:
    for row in status():
        if row.get("service") == "recorder":
            return int((row.get("stats") or {}).get("episode_ends", 0))
    return 0


def tasks(service: str) -> list[str]:
    """`docker service ps` lines (slot name, current state, error) of a service, every task ever."""
    out = sh(
        "docker",
        "service",
        "ps",
        "--no-trunc",
        "--format",
        "{{.Name}}|{{.CurrentState}}|{{.Error}}",
        f"{STACK}_{service}",
        check=False,
    )
    return out.stdout.splitlines()


def logs() -> str:
    out = []
    for service in ("router", "encoder", "sim", "collect", "recorder", "train", "report"):
        done = sh("docker", "service", "logs", "--tail", "15", f"{STACK}_{service}", check=False, timeout=60)
        out.append(f"--- {service}\n{done.stdout[-2500:]}{done.stderr[-1000:]}")
    return "\n".join(out)


def wait_for(what: str, test, timeout_s: float, every_s: float = 3.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not test():
        assert time.monotonic() < deadline, f"{what} not within {timeout_s:.0f} s\n" + logs()
        time.sleep(every_s)


def leftovers() -> dict[str, list[str]]:
    label = f"label=com.docker.stack.namespace={STACK}"
    return {
        kind: sh("docker", *cmd, "--filter", label, check=False).stdout.split()
        for kind, cmd in (
            ("services", ("service", "ls", "-q")),
            ("networks", ("network", "ls", "-q")),
            ("configs", ("config", "ls", "-q")),
            ("containers", ("ps", "-aq")),
        )
    }


def test_swarm_stack_deploys_scales_survives_kills_and_ends_with_every_episode(swarm_image, swarm, tmp_path):
    from vlnav.common import dataset

    stack_file = generate(
        tmp_path / "stack.yml",
        "--image",
        swarm_image,
        "--sims",
        str(SHARES),
        "--replicas",
        "sim=2",
        "--router-port",
        "0",
        *("--set", f"run={RUN}", "--set", f"train_episodes={EPISODES}", "--set", "eval_episodes=4"),
        *("--set", "envs=2", "--set", f"sim_task={LONG_EPISODES}", "--set", "epochs=5"),
        *("--set", "stage_timeout_s=1200"),
    )
    t0 = time.monotonic()
    removed = False
    try:
        sh("docker", "stack", "deploy", "--resolve-image", "never", "-c", str(stack_file), STACK, timeout=300)
        wait_for("2 sims and 1 encoder on the bus", lambda: live("sim") >= 2 and live("encoder") >= 1, 600)
        t_up = time.monotonic() - t0

        sh("docker", "service", "scale", "--detach", f"{STACK}_sim=3", f"{STACK}_encoder=2", timeout=120)
        third = f"{STACK}_sim.3"
        wait_for(
            "a third sim task and 2 encoders on the bus",
            lambda: any(line.startswith(third) for line in tasks("sim")) and live("encoder") == 2,
            300,
            2,
        )
        t_scaled = time.monotonic() - t0
        wait_for("2 recorded episodes", lambda: recorded_episode_ends() >= 2, 600, 1)

        running = {service: containers(service) for service in ("sim", "encoder")}
        assert all(running.values()), running
        victims = {service: ids[0] for service, ids in running.items()}
        for container in victims.values():
            sh("docker", "kill", container)
        t_kill = time.monotonic() - t0

        # The experiment ends by itself: every task of the stack exits (the report's .done stops the rest).
        wait_for(
            "the stack's tasks to end",
            lambda: (
                not sh("docker", "ps", "-q", "--filter", f"label=com.docker.stack.namespace={STACK}").stdout.split()
            ),
            1500,
            5,
        )
        t_done = time.monotonic() - t0

        mount = sh("docker", "volume", "inspect", "-f", "{{.Mountpoint}}", f"{STACK}_runs").stdout.strip()
        run_dir = Path(mount) / RUN
        assert (run_dir / ".done").exists(), sorted(p.name for p in run_dir.iterdir()) + [logs()]
        collect = json.loads((run_dir / "collect.json").read_text())
        assert sorted(r["episode"] for r in collect["records"]) == list(range(EPISODES))
        files = sorted((run_dir / "demos").glob("*.mcap"))
        ends = {episode for (r, episode) in dataset.episode_outcomes(files) if r == RUN}
        assert ends == set(range(EPISODES)), sorted(ends)
        report = json.loads((run_dir / "report" / "report.json").read_text())
        assert "student (joint, spatial prompt)" in json.dumps(report)
        student = json.loads((run_dir / "eval_student.json").read_text())
        assert sorted(r["episode"] for r in student["records"]) == [0, 1, 2, 3]

        # Swarm restarted both killed tasks in their slots (a failed task, then a new one), and every task
        # that remains ended with exit 0 (Complete), none failed for good.
        for service in victims:
            lines = tasks(service)
            assert any("Failed" in line and "137" in line for line in lines), lines
        for service in ("sim", "encoder", "router", "recorder", "collect", "train", "report"):
            lines = tasks(service)
            slots = {line.split("|")[0].strip("\\_ ") for line in lines}
            complete = {line.split("|")[0].strip("\\_ ") for line in lines if line.split("|")[1].startswith("Complete")}
            assert slots == complete, (service, lines)
        print(
            json.dumps(
                {
                    "up_s": round(t_up),
                    "scaled_s": round(t_scaled),
                    "killed_at_s": round(t_kill),
                    "done_s": round(t_done),
                    "episodes": EPISODES,
                    "mcap_files": len(files),
                    "killed": victims,
                }
            )
        )

        sh("docker", "stack", "rm", STACK, timeout=300)
        removed = True
        wait_for("the stack to be removed", lambda: not any(leftovers().values()), 180, 2)
    finally:
        if not removed:
            print(logs())
            sh("docker", "stack", "rm", STACK, check=False, timeout=300)
            deadline = time.monotonic() + 180
            while any(leftovers().values()) and time.monotonic() < deadline:
                time.sleep(2)
        for volume in ("runs", "models"):
            sh("docker", "volume", "rm", f"{STACK}_{volume}", check=False, timeout=120)
    assert not any(leftovers().values()), leftovers()


def test_swarm_stack_over_tls_with_secrets(swarm_image, swarm, tmp_path):
    """docker/make-secrets.sh's files as swarm secrets (`--tls-secrets`): the router and the services reach
    each other over tls/ with the password, every task reads its files at /run/vlnav; a container on the
    overlay network without them cannot join. Only the start of the run is watched, then the stack removed."""
    stack = f"{STACK}tls"
    secrets = tmp_path / "secrets"
    env = {"VLNAV_IMAGE": swarm_image, "VLNAV_SECRETS_DIR": str(secrets)}
    sh("docker/make-secrets.sh", env=env, timeout=300)
    stack_file = generate(
        tmp_path / "stack.yml", "--image", swarm_image, "--router-port", "0", "--tls-secrets", str(secrets),
        "--set", "run=tls",
    )  # fmt: skip
    text = stack_file.read_text()
    assert "PRIVATE KEY" not in text and "BEGIN CERTIFICATE" not in text

    def kinds() -> list[str]:
        for c in sh(
            "docker", "ps", "-q", "--filter", f"label=com.docker.swarm.service.name={stack}_router"
        ).stdout.split():
            done = sh("docker", "exec", c, "vlnav", "status", "--json", "--run", "tls", "--timeout-s", "2", check=False)
            if done.returncode == 0 and done.stdout.strip().startswith("["):
                return sorted(r["service"] for r in json.loads(done.stdout))
        return []

    try:
        sh("docker", "stack", "deploy", "--resolve-image", "never", "-c", str(stack_file), stack, timeout=300)
        deadline = time.monotonic() + 600
        while not {"router", "encoder", "expert", "recorder"} <= set(kinds()):
            assert time.monotonic() < deadline, kinds()
            time.sleep(3)
        outsider = sh(
            "docker", "run", "--rm", "--network", f"{stack}_bus", "-e", "VLNAV_CONNECT_TIMEOUT_S=2", swarm_image,
            "status", "--mode", "client", "--connect", "tls/router:7447", "--run", "tls",
            check=False, timeout=120,
        )  # fmt: skip
        assert outsider.returncode != 0, outsider.stdout
    finally:
        sh("docker", "stack", "rm", stack, check=False, timeout=300)
        deadline = time.monotonic() + 180
        label = f"label=com.docker.stack.namespace={stack}"
        while sh("docker", "ps", "-aq", "--filter", label, check=False).stdout.split() and time.monotonic() < deadline:
            time.sleep(2)
        for volume in ("runs", "models"):
            sh("docker", "volume", "rm", f"{stack}_{volume}", check=False, timeout=120)
    assert not sh(
        "docker", "secret", "ls", "-q", "--filter", f"label=com.docker.stack.namespace={stack}"
    ).stdout.split()
