"""`vlnav swarm stack` (services/deploy/swarm.py), checked without an engine: the file is what `docker stack
config` (the CLI's own loader, offline) accepts and reads back, every `vlnav` task runs the config that
``cluster()`` builds, the stages wait for what compose.yaml waits for (through k8s.WORKLOADS, which
test_k8s_manifests.py checks against compose.yaml), the preludes really wait and give each slot its share
(run here with the real docker/entrypoint.sh), and the options (replicas, placement, secrets) and their
one-line errors. tests/cluster/test_swarm.py deploys it on a real swarm."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner
from vlnav_testing import user_error

from vlnav.services.deploy import k8s, swarm
from vlnav.services.stack import description

ROOT = Path(__file__).resolve().parents[2]


def generate(out: Path, *args: str) -> tuple[dict[str, Any], Path]:
    """Run `vlnav swarm stack --out OUT ARGS`; the document as `docker stack deploy` reads it ($$ is $)."""
    from vlnav.services.cli import app

    done = CliRunner().invoke(app, ["swarm", "stack", "--out", str(out), "--deploy-id", "t1", *args])
    assert done.exit_code == 0, done.output
    return unescape(yaml.safe_load(out.read_text())), swarm.config_dir(out)


def unescape(doc: Any) -> Any:
    return swarm.map_strings(doc, lambda text: text.replace("$$", "$"))


def prelude(svc: dict[str, Any]) -> str:
    assert svc["entrypoint"][:2] == ["sh", "-c"], svc["entrypoint"]
    return svc["entrypoint"][2]


def test_docker_stack_config_accepts_the_file_and_reads_it_back(tmp_path: Path) -> None:
    if shutil.which("docker") is None:
        pytest.skip("no docker CLI (docker stack config loads a stack file offline)")
    if subprocess.run(["docker", "stack", "config", "--help"], capture_output=True, timeout=60).returncode != 0:
        pytest.skip("this docker CLI has no `docker stack config` (Docker 23 onwards)")
    doc, _ = generate(tmp_path / "stack.yml", "--tls-secrets", str(tmp_path), "--gpu-label", "gpu")
    done = subprocess.run(
        ["docker", "stack", "config", "-c", "stack.yml"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={**os.environ, "DOCKER_HOST": "unix:///nonexistent.sock"},
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    read = yaml.safe_load(done.stdout)
    assert set(read["services"]) == set(doc["services"])
    for name, svc in doc["services"].items():
        got = read["services"][name]
        assert got["entrypoint"] == svc["entrypoint"] and got.get("command", []) == svc["command"], name
        assert got["environment"] == svc["environment"], name
        assert got["deploy"]["replicas"] == svc["deploy"]["replicas"], name
    assert read["networks"][swarm.NETWORK]["driver"] == "overlay"
    assert {Path(c["file"]).name for c in read["configs"].values()} == {f"{n}.json" for n in description.cluster()}


def test_every_service_runs_the_config_the_description_states(tmp_path: Path) -> None:
    from vlnav.services import commands as top_level

    args = ("--sims", "3", "--set", "run=sw", "--set", "model=tiny-clip", "--set", "sim_task=max_steps=90")
    doc, folder = generate(tmp_path / "stack.yml", *args)
    settings = dataclasses.replace(description.ClusterSettings(), run="sw", model="tiny-clip", sims=3)
    settings = dataclasses.replace(settings, sim_task="max_steps=90")
    expected = description.cluster(settings)
    assert set(doc["services"]) == set(expected) | {"init", "router", "report"}
    assert {Path(c["file"]).name for c in doc["configs"].values()} == {f"{n}.json" for n in expected}
    for name, svc in expected.items():
        task = doc["services"][name]
        (config,) = task["configs"]
        assert config["target"] == f"{swarm.CONFIG_DIR}/{name}.json"
        assert doc["configs"][config["source"]]["file"] == f"./{folder.name}/{name}.json"
        argv = [
            a.replace(swarm.CONFIG_DIR, str(folder)).replace("{replica}", "0").replace("{boot}", "0")
            for a in task["command"]
        ]
        env = {**{k: None for k in os.environ if k.startswith("VLNAV_")}, **task["environment"]}
        assert description.config_of_argv(argv, env) == svc.config, name
        assert task["image"] == ("vlnav-gpu:latest" if name == "encoder-gpu" else "vlnav:latest"), name
    router = doc["services"]["router"]
    command = next(c for c in top_level.COMMANDS if c.name == "router")
    env = {**{k: None for k in os.environ if k.startswith("VLNAV_")}, **router["environment"]}
    assert description.config_of_argv(router["command"], env, command) == top_level.RouterConfig(
        listen=("tcp/0.0.0.0:7447",), run="sw"
    )


def test_a_service_added_to_the_description_and_not_in_the_workloads_is_refused(tmp_path: Path, monkeypatch) -> None:
    real = description.cluster
    monkeypatch.setattr(
        swarm,
        "cluster",
        lambda *a, **kw: {**real(*a, **kw), "probe-sim": dataclasses.replace(real()["sim"], name="probe-sim")},
    )
    with pytest.raises(LookupError, match=r"missing \['probe-sim'\]"):
        swarm.stack(swarm.SwarmConfig(out=tmp_path / "s.yml"))


def test_stages_wait_for_what_compose_waits_for(tmp_path: Path) -> None:
    """Each task's prelude waits for init's marker, then for k8s.WORKLOADS' `after` (compose's depends_on):
    the marker a stage leaves (its VLNAV_DONE_FILE) or the kind live on the bus; long-running services stop on
    the report's .done, the recorder on collect's marker."""
    doc, _ = generate(tmp_path / "stack.yml")
    services = doc["services"]
    cluster = description.cluster()
    init_marker = "/data/runs/cluster/.swarm-t1-done-init"
    assert init_marker in services["init"]["entrypoint"][2]
    for name, w in k8s.WORKLOADS.items():
        script = prelude(services[name])
        assert f"[ -e {init_marker} ]" in script, name
        for dep in w.after:
            how, other = dep.split(":")
            if how == "done":
                assert f"[ -e {services[other]['environment']['VLNAV_DONE_FILE']} ]" in script, (name, dep)
            else:
                kind = "router" if other == "router" else cluster[other].kind
                assert f'"{kind}"' in script and "status.collect(s, " in script, (name, dep)
    env = {name: svc["environment"] for name, svc in services.items()}
    assert env["recorder"]["VLNAV_STOP_FILE"] == env["collect"]["VLNAV_DONE_FILE"]
    for name in swarm.LONG_RUNNING:
        assert env[name]["VLNAV_STOP_FILE"] == "/data/runs/cluster/.done" and "VLNAV_DONE_FILE" not in env[name]
    assert "cluster_report.py" in prelude(services["report"]) and services["report"]["command"] == [
        "/data/runs/cluster"
    ]
    for svc in services.values():
        assert svc["deploy"]["restart_policy"]["condition"] == "on-failure"


def run_prelude(tmp_path: Path, svc: dict[str, Any], slot: int, live: list[str]) -> subprocess.Popen:
    """A task's entry point as swarm starts it in ``slot``, on this machine: /data/runs in tmp_path, the real
    docker/entrypoint.sh, a fake `vlnav` that writes its arguments, and a `python3` whose bus check sees the
    kinds ``live`` (it reads the kinds the prelude's check needs from the check's last line)."""
    bindir = tmp_path / "bin"
    bindir.mkdir(exist_ok=True)
    (bindir / "vlnav").write_text('#!/bin/sh\nprintf \'%s\\n\' "$@" > "$FAKE_ARGS"\n')
    (bindir / "python3").write_text(
        f"#!{sys.executable}\nimport re, sys\n"
        "need = set(re.findall(r'\"([a-z-]+)\"', sys.argv[2].split('sys.exit')[-1]))\n"
        f"sys.exit(not need <= {set(live)!r})\n"
    )
    for exe in ("vlnav", "python3"):
        (bindir / exe).chmod(0o755)
    script = (
        prelude(svc)
        .replace("/data/runs", str(tmp_path / "runs"))
        .replace(swarm.ENTRYPOINT, str(ROOT / "docker" / "entrypoint.sh"))
    )
    env = {
        **{k: v for k, v in os.environ.items() if not k.startswith("VLNAV_")},
        **{k: v.replace("/data/runs", str(tmp_path / "runs")) for k, v in svc["environment"].items()},
        "VLNAV_TASK_SLOT": str(slot),
        "PATH": f"{bindir}:{os.environ['PATH']}",
        "FAKE_ARGS": str(tmp_path / "args"),
    }
    return subprocess.Popen(
        ["sh", "-c", script, "vlnav-swarm", *svc["command"]], env=env, stdout=subprocess.PIPE, text=True
    )


def test_a_sim_task_waits_then_runs_its_slots_share(tmp_path: Path) -> None:
    """Slot 2 of the sims waits until init's marker exists and the encoder, expert and recorder are live, then
    runs worker 1's config (the real entry point fills {replica} and {boot}); a slot beyond the shares exits 0."""
    doc, folder = generate(tmp_path / "stack.yml", "--sims", "3")
    sim = doc["services"]["sim"]
    (tmp_path / "runs" / "cluster").mkdir(parents=True)
    proc = run_prelude(tmp_path, sim, slot=2, live=["encoder", "expert", "recorder"])
    time.sleep(1.5)
    assert proc.poll() is None and not (tmp_path / "args").exists()  # waiting for init
    (tmp_path / "runs" / "cluster" / ".swarm-t1-done-init").touch()
    assert proc.wait(timeout=30) == 0
    argv = (tmp_path / "args").read_text().splitlines()
    boot = argv[argv.index("--id") + 1].rsplit("-", 1)[1]
    argv = [a.replace(swarm.CONFIG_DIR, str(folder)) for a in argv]
    got = description.config_of_argv(argv, {k: None for k in os.environ if k.startswith("VLNAV_")})
    settings = dataclasses.replace(description.ClusterSettings(), sims=3, eval_sims=2)  # eval-sim has a replica 1
    assert got == description.cluster(settings, replica=1, boot=boot)["sim"].config
    assert (tmp_path / "runs" / "cluster" / ".swarm-t1-done-sim").exists()  # the entry point's marker

    (tmp_path / "args").unlink()
    beyond = run_prelude(tmp_path, sim, slot=4, live=[])
    out, _ = beyond.communicate(timeout=30)
    assert beyond.returncode == 0 and "beyond its 3 share(s)" in out and not (tmp_path / "args").exists()


def test_a_task_waits_for_services_live_on_the_bus(tmp_path: Path) -> None:
    doc, _ = generate(tmp_path / "stack.yml")
    (tmp_path / "runs" / "cluster").mkdir(parents=True)
    (tmp_path / "runs" / "cluster" / ".swarm-t1-done-init").touch()
    proc = run_prelude(tmp_path, doc["services"]["sim"], slot=1, live=["encoder", "expert"])  # no recorder
    done = threading.Event()
    threading.Thread(target=lambda: (proc.wait(), done.set()), daemon=True).start()
    assert not done.wait(7) and not (tmp_path / "args").exists()
    proc.kill()
    proc.wait()


def test_replicas_placement_and_ports_follow_the_options(tmp_path: Path) -> None:
    args = ("--sims", "4", "--replicas", "sim=2", "--replicas", "encoder=3", "--replicas", "encoder-gpu=2")
    args += ("--place", "sim=node.labels.vlnav.sim==true", "--place", "router=node.role==manager", "--router-port", "0")
    doc, _ = generate(tmp_path / "stack.yml", *args)
    s = doc["services"]
    replicas = {name: svc["deploy"]["replicas"] for name, svc in s.items()}
    assert replicas == {**{n: 1 for n in s}, "sim": 2, "encoder": 3, "encoder-gpu": 2}
    assert s["encoder-gpu"]["deploy"]["placement"]["constraints"] == ["node.labels.vlnav.gpu==true"]
    assert "placement" not in s["encoder"]["deploy"]  # the CPU encoder runs anywhere
    assert s["sim"]["deploy"]["placement"]["constraints"] == ["node.labels.vlnav.sim==true"]
    assert s["router"]["deploy"]["placement"]["constraints"] == ["node.role==manager"]
    assert "ports" not in s["router"] and s["router"]["deploy"]["endpoint_mode"] == "dnsrr"  # no IPVS needed
    doc, _ = generate(tmp_path / "two.yml", "--gpu-label", "gpu.a100")
    assert doc["services"]["encoder-gpu"]["deploy"]["placement"]["constraints"] == ["node.labels.gpu.a100==true"]
    assert doc["services"]["router"]["ports"] == [
        {"target": 7447, "published": 7447, "protocol": "tcp", "mode": "host"}
    ]
    assert doc["services"]["encoder-gpu"]["deploy"]["replicas"] == 0
    for svc in doc["services"].values():
        assert svc["networks"] == [swarm.NETWORK]
        assert {"type": "tmpfs", "target": "/dev/shm", "tmpfs": {"size": 1 << 30}} in svc["volumes"]


def test_tls_material_is_swarm_secrets_read_at_deploy_never_written(tmp_path: Path) -> None:
    secrets = tmp_path / "secrets"
    secrets.mkdir()
    (secrets / "router.key").write_text("-----BEGIN PRIVATE KEY-----\nsecret\n")
    doc, _ = generate(tmp_path / "stack.yml", "--tls-secrets", str(secrets), "--nfs", "nas:/srv/vlnav")
    text = (tmp_path / "stack.yml").read_text().lower()
    assert "private key" not in text and "secret\n" not in text
    files = (*swarm.TLS_FILES, "cluster.json5")
    assert {v["file"] for v in doc["secrets"].values()} == {str(secrets / f) for f in files}
    for name, svc in doc["services"].items():
        assert {m["target"] for m in svc["secrets"]} == {f"/run/vlnav/{f}" for f in files}, name
        assert all(m["mode"] == 0o400 and m["uid"] == "1000" for m in svc["secrets"]), name
        assert svc["environment"]["VLNAV_ZENOH_CONFIG"] == "/run/vlnav/cluster.json5"
        assert svc["environment"]["VLNAV_CONNECT"] in ("tls/router:7447", "tls/localhost:7447"), name
    assert doc["services"]["router"]["command"][:3] == ["router", "--listen", "tls/0.0.0.0:7447"]
    assert doc["volumes"]["runs"]["driver_opts"] == {
        "type": "nfs",
        "o": "addr=nas,rw,nfsvers=4",
        "device": ":/srv/vlnav/runs",
    }


def test_a_second_run_replaces_its_own_files_only(tmp_path: Path) -> None:
    out = tmp_path / "stack.yml"
    generate(out)
    stale = swarm.config_dir(out) / "gone.json"
    stale.write_text("{}")
    generate(out, "--sims", "3")
    assert not stale.exists() and "- sim=3" not in out.read_text()
    foreign = tmp_path / "mine.yml"
    foreign.write_text("services: {}\n")
    from vlnav.services.cli import app

    assert "was not written by vlnav swarm stack" in user_error(app, ["swarm", "stack", "--out", str(foreign)])
    assert foreign.read_text() == "services: {}\n"


def test_bad_out_paths_are_one_line_and_exit_2(tmp_path: Path) -> None:
    from vlnav.services.cli import app

    assert "missing --out" in user_error(app, ["swarm", "stack"])
    assert "is a folder" in user_error(app, ["swarm", "stack", "--out", str(tmp_path)])
    assert "does not exist" in user_error(app, ["swarm", "stack", "--out", str(tmp_path / "no" / "stack.yml")])
    assert not (tmp_path / "no").exists()
