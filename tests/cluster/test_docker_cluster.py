"""The cluster for real: Docker engine, image built without Docker Hub, compose up, faults, MCAP read back.

The test installs docker.io and docker-compose from apt when they are missing, starts dockerd itself
(docker/start-dockerd.sh), builds a bookworm base image with debootstrap (docker/build-base-image.sh), the
project image from local wheels, then brings up the collection stage of compose.yaml with two sim workers
and two encoders (and the self-heal watchdog). Once some episodes are recorded it kills one sim and one
encoder container; the run must still end every episode, the recorder must close its file cleanly, and the
MCAP must read back with an end event for every episode. Everything is torn down at the end.

It takes minutes (the first image build most of them) and needs root; it skips, saying why, where a Docker
engine cannot be started at all (not root, no apt, no debootstrap).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from vlnav_testing import IN_TREE_BUILDS

ROOT = Path(__file__).resolve().parents[2]
ENGINE_ROOT = os.environ.get("VLNAV_DOCKER_ROOT", "/var/lib/vlnav-docker")
IMAGE = "vlnav:test"
EPISODES = 16
KILL_AFTER = 2  # recorded episode ends before the faults (early: each sim still has most of its share)

SHORT = {"envs": 2, "sim_task": "max_steps=90"}
"""compose.yaml settings of a short collection: two envs per sim, episodes of at most 90 steps."""

pytestmark = [pytest.mark.slow, pytest.mark.timeout(2400), pytest.mark.xdist_group(IN_TREE_BUILDS)]


def compose_env(image: str, run: str, **settings: object) -> dict[str, str]:
    """The variables of compose.yaml for run ``run`` on ``image``, its router on a free host port; each of
    ``settings`` is the variable ``VLNAV_<NAME>``."""
    env = {"VLNAV_IMAGE": image, "VLNAV_RUN": run, "VLNAV_ROUTER_PORT": "0"}
    return env | {f"VLNAV_{name.upper()}": str(value) for name, value in settings.items()}


def sh(
    *args: str, timeout: float = 900, check: bool = True, env: dict | None = None, **kw
) -> subprocess.CompletedProcess:
    done = subprocess.run(
        list(args), capture_output=True, text=True, timeout=timeout, cwd=ROOT, env={**os.environ, **(env or {})}, **kw
    )
    if check and done.returncode != 0:
        raise AssertionError(f"{' '.join(args)} -> {done.returncode}\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    return done


def apt_install(*packages: str) -> None:
    env = {"DEBIAN_FRONTEND": "noninteractive"}
    if sh("apt-get", "install", "-y", "-qq", *packages, check=False, env=env).returncode != 0:
        sh("apt-get", "update", "-qq", env=env)
        sh("apt-get", "install", "-y", "-qq", *packages, env=env)


@pytest.fixture(scope="module")
def engine():
    if os.geteuid() != 0:
        pytest.skip("starting a Docker engine (and apt-get install docker.io) needs root")
    if shutil.which("apt-get") is None and shutil.which("dockerd") is None:
        pytest.skip("no dockerd and no apt-get to install docker.io")
    needed = [
        p
        for p, exe in (("docker.io", "dockerd"), ("docker-compose", "docker-compose"), ("debootstrap", "debootstrap"))
        if shutil.which(exe) is None
    ]
    if needed:
        apt_install(*needed)
    out = sh("docker/start-dockerd.sh", env={"VLNAV_DOCKER_ROOT": ENGINE_ROOT}, timeout=300)
    host = out.stdout.strip().splitlines()[-1].split("=", 1)[1]
    os.environ["DOCKER_HOST"] = host
    return host


@pytest.fixture(scope="module")
def image(engine):
    t0 = time.monotonic()
    sh("docker/build-base-image.sh", "vlnav-base:bookworm", timeout=900)
    sh("docker/fetch-wheels.sh", env={"PYTHON": sys.executable}, timeout=900)
    build_project_image(IMAGE)
    print(f"image built in {time.monotonic() - t0:.0f} s")
    return IMAGE


BUILD_LABEL = "org.vlnav.test-build=1"


def build_project_image(tag: str) -> None:
    """The project image from the checkout, tagged ``tag``, on the base image built above."""
    sh(
        "docker",
        "build",
        "-q",
        "--label",
        BUILD_LABEL,
        "--build-arg",
        "BASE_IMAGE=vlnav-base:bookworm",
        "-t",
        tag,
        ".",
        timeout=1500,
    )
    # The image the tag named before is left dangling: 2 GB a build, 25 GB on this engine after a day of runs,
    # until the disk filled and a run failed. Only this suite's own builds carry the label.
    sh("docker", "image", "prune", "-f", "--filter", f"label={BUILD_LABEL}", check=False)


class Cluster:
    def __init__(self, project: str, env: dict[str, str]) -> None:
        self.project, self.env = project, env

    def compose(self, *args: str, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
        return sh(
            "docker-compose",
            "-p",
            self.project,
            "-f",
            "compose.yaml",
            "--profile",
            "self-heal",
            *args,
            timeout=timeout,
            check=check,
            env=self.env,
        )

    def container(self, service: str, index: int = 1) -> str:
        out = self.compose("ps", "-q", service).stdout.split()
        names = [sh("docker", "inspect", "-f", "{{.Name}}", c).stdout.strip().lstrip("/") for c in out]
        wanted = [n for n in names if n.endswith(f"_{index}") or n.endswith(f"-{index}")]
        assert wanted, f"no container {index} of {service}: {names}"
        return wanted[0]

    def status(self) -> list[dict]:
        """`vlnav status` run inside the router's container (the bus is reachable from there)."""
        done = sh(
            "docker",
            "exec",
            self.container("router"),
            "vlnav",
            "status",
            "--json",
            "--run",
            "*",
            "--timeout-s",
            "2",
            check=False,
            timeout=60,
        )
        return json.loads(done.stdout) if done.returncode == 0 and done.stdout.strip() else []

    def recorded_episode_ends(self) -> int:
        for row in self.status():
            if row.get("service") == "recorder":
                return int((row.get("stats") or {}).get("episode_ends", 0))
        return 0

    def logs(self) -> str:
        return self.compose("logs", "--no-color", "--tail", "60", check=False, timeout=120).stdout[-20000:]


def test_cluster_survives_killed_sim_and_encoder_and_the_recording_reads_back(image, tmp_path):
    from mcap.reader import make_reader

    run = "ci"
    project = f"vlnavci{os.getpid()}"
    env = compose_env(
        image, run, train_episodes=EPISODES, sims=2, docker_socket=engine_socket(), stage_timeout_s=1500, **SHORT
    )
    cluster = Cluster(project, env)
    t0 = time.monotonic()
    try:
        cluster.compose(
            "up", "-d", "--scale", "sim=2", "--scale", "encoder=2", "sim", "collect", "watchdog", timeout=900
        )
        deadline = time.monotonic() + 300
        while True:
            kinds = sorted(r["service"] for r in cluster.status() if r.get("run") == run)
            if kinds.count("encoder") == 2 and kinds.count("sim") == 2:
                break
            assert time.monotonic() < deadline, f"services on the bus: {kinds}\n" + cluster.logs()
            time.sleep(3)
        t_up = time.monotonic() - t0

        deadline = time.monotonic() + 900
        while cluster.recorded_episode_ends() < KILL_AFTER:
            assert time.monotonic() < deadline, "no episodes recorded in time\n" + cluster.logs()
            time.sleep(1)
        victims = [cluster.container("sim", 2), cluster.container("encoder", 1)]
        for name in victims:
            sh("docker", "kill", name)
        t_kill = time.monotonic() - t0

        collect = cluster.container("collect")
        done = sh("docker", "wait", collect, timeout=1800)
        assert done.stdout.strip() == "0", "collect failed\n" + cluster.logs()
        recorder = cluster.container("recorder")
        assert sh("docker", "wait", recorder, timeout=300).stdout.strip() == "0", cluster.logs()
        t_done = time.monotonic() - t0

        # The killed sim was restarted by the watchdog and reran its share under a new worker id.
        wd = sh("docker", "logs", cluster.container("watchdog"), check=False).stderr
        assert f"{victims[0]} exited with status 137" in wd, wd

        out = tmp_path / "run"
        sh("docker", "cp", f"{recorder}:/data/runs/{run}", str(out))
        summary = json.loads((out / "collect.json").read_text())
        assert sorted(r["episode"] for r in summary["records"]) == list(range(EPISODES))

        # Every message of every file decodes at the MCAP level (no corrupt chunk), then the project's reader.
        per_topic: dict[str, int] = {}
        files = sorted((out / "demos").glob("*.mcap"))
        assert files, list(out.rglob("*"))
        for path in files:
            with path.open("rb") as f:
                for _schema, channel, _message in make_reader(f).iter_messages():
                    per_topic[channel.topic] = per_topic.get(channel.topic, 0) + 1
        from vlnav.common import dataset

        ends = {episode for (r, episode) in dataset.episode_outcomes(files) if r == run}
        assert ends == set(range(EPISODES)), (sorted(ends), sorted(per_topic)[:20])
        demos = dataset.load(files)
        assert len(demos) > 0 and set(demos.episodes.tolist()) <= set(range(EPISODES))
        report = {
            "up_s": round(t_up),
            "killed_at_s": round(t_kill),
            "done_s": round(t_done),
            "episodes": EPISODES,
            "mcap_files": len(files),
            "messages": sum(per_topic.values()),
            "demo_rows": len(demos),
            "join_stats": demos.stats,
        }
        print(json.dumps(report))
    finally:
        cluster.compose("stop", "-t", "5", "watchdog", check=False)
        cluster.compose("down", "-v", "-t", "20", check=False, timeout=300)
    assert not cluster.compose("ps", "-q", check=False).stdout.strip()


def engine_socket() -> str:
    return os.environ.get("DOCKER_HOST", "unix:///var/run/docker.sock").removeprefix("unix://")


def test_compose_up_runs_a_whole_experiment_and_exits_cleanly(image, tmp_path):
    """`docker compose up` alone: collect, train, evaluate, report, then every container exits with 0."""
    run = "exp"
    project = f"vlnavexp{os.getpid()}"
    env = compose_env(image, run, train_episodes=8, eval_episodes=4, epochs=5, **SHORT)
    compose = ["docker-compose", "-p", project, "-f", "compose.yaml"]
    t0 = time.monotonic()
    try:
        up = sh(*compose, "up", "--no-color", timeout=1800, check=False, env=env)
        wall_s = time.monotonic() - t0
        assert up.returncode == 0, up.stdout[-5000:] + up.stderr[-3000:]
        ids = sh(*compose, "ps", "-q", env=env).stdout.split()
        states = {
            sh("docker", "inspect", "-f", "{{.Name}}", c).stdout.strip(): sh(
                "docker", "inspect", "-f", "{{.State.Status}} {{.State.ExitCode}}", c
            ).stdout.strip()
            for c in ids
        }
        assert len(states) >= 14 and all(s == "exited 0" for s in states.values()), states
        out = tmp_path / "run"
        sh("docker", "cp", f"{project}_report_1:/data/runs/{run}", str(out))
        report = json.loads((out / "report" / "report.json").read_text())
        text = json.dumps(report)
        assert "student (joint, spatial prompt)" in text and "expert (pursuit)" in text
        for name in ("report.md", "success.png", "bc_loss.png"):
            assert (out / "report" / name).stat().st_size > 0, name
        student = json.loads((out / "eval_student.json").read_text())
        assert sorted(r["episode"] for r in student["records"]) == [0, 1, 2, 3]
        print(json.dumps({"experiment_wall_s": round(wall_s), "containers": len(states)}))
    finally:
        sh(*compose, "down", "-v", "-t", "10", check=False, timeout=300, env=env)


def test_tls_and_password_cluster_in_containers(image, tmp_path):
    """docker/make-secrets.sh, then router and expert over tls/ with a password; a container without the
    config, or on plain tcp, cannot join."""
    secrets = tmp_path / "secrets"
    project = f"vlnavtls{os.getpid()}"
    env = compose_env(image, "tls", secrets_dir=secrets, proto="tls", zenoh_config="/run/vlnav/cluster.json5")
    sh("docker/make-secrets.sh", env=env, timeout=300)
    compose = ["docker-compose", "-p", project, "-f", "compose.yaml"]
    try:
        sh(*compose, "up", "-d", "expert", env=env, timeout=600)  # waits for the router's health check (over TLS)
        router = f"{project}_router_1"
        deadline = time.monotonic() + 180
        while True:
            done = sh("docker", "exec", router, "vlnav", "status", "--json", "--run", "tls", check=False)
            services = sorted(r["service"] for r in json.loads(done.stdout or "[]")) if done.returncode == 0 else []
            if services == ["expert", "router"]:
                break
            assert time.monotonic() < deadline, (services, done.stderr[-500:])
            time.sleep(3)
        network = f"{project}_default"
        outsider = [
            "docker",
            "run",
            "--rm",
            "--network",
            network,
            "-e",
            "VLNAV_CONNECT_TIMEOUT_S=2",
            image,
            "status",
            "--mode",
            "client",
            "--run",
            "tls",
        ]
        assert sh(*outsider, "--connect", "tcp/router:7447", check=False, timeout=120).returncode != 0
        assert sh(*outsider, "--connect", "tls/router:7447", check=False, timeout=120).returncode != 0
        inside = sh(
            "docker",
            "run",
            "--rm",
            "--network",
            network,
            "-v",
            f"{secrets}:/run/vlnav:ro",
            image,
            "status",
            "--mode",
            "client",
            "--connect",
            "tls/router:7447",
            "--zenoh-config",
            "/run/vlnav/cluster.json5",
            "--run",
            "tls",
            "--json",
            timeout=120,
        )
        assert sorted(r["service"] for r in json.loads(inside.stdout)) == ["expert", "router"]
    finally:
        sh(*compose, "down", "-v", "-t", "10", check=False, timeout=300, env=env)
