"""`vlnav k8s manifests` (services/deploy/k8s.py), checked offline: every object against the Kubernetes schemas
(kubernetes-validate's bundled JSON schemas, strict), every `vlnav` container against the stack description
(its command line, with the ConfigMap's file, parses to the very config ``cluster()`` builds), the stage order
against compose.yaml's depends_on, and the options (replicas, GPU, TLS secret, probes). No cluster is
started: what a real API server, scheduler or kubelet would do is not tested here."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner
from vlnav_testing import user_error

from vlnav.services.deploy import k8s
from vlnav.services.stack import description

ROOT = Path(__file__).resolve().parents[2]
K8S_VERSION = "1.33"
"""The Kubernetes version whose schemas the manifests must pass (kubernetes-validate bundles 1.25 onwards)."""
PLACEHOLDERS = {"{replica}": "0", "{boot}": "0", "{hostname}": "pod-0"}
"""What docker/entrypoint.sh fills in: replica 0 as the description's cluster() renders it, and a pod name."""


def generate(out: Path, *args: str) -> dict[tuple[str, str], dict[str, Any]]:
    """Run `vlnav k8s manifests --out OUT ARGS` and read back every object, keyed by (kind, name)."""
    from vlnav.services.cli import app

    done = CliRunner().invoke(app, ["k8s", "manifests", "--out", str(out), *args])
    assert done.exit_code == 0, done.output
    objects: dict[tuple[str, str], dict[str, Any]] = {}
    for path in sorted(out.glob("*.yaml")):
        for obj in yaml.safe_load_all(path.read_text()):
            key = (obj["kind"], obj["metadata"]["name"])
            assert key not in objects, key
            objects[key] = obj
    return objects


def workloads(objects: dict) -> dict[str, dict[str, Any]]:
    return {name: obj for (kind, name), obj in objects.items() if kind in ("Deployment", "Job")}


def pod_of(obj: dict) -> dict[str, Any]:
    return obj["spec"]["template"]["spec"]


def main_container(obj: dict) -> dict[str, Any]:
    (container,) = pod_of(obj)["containers"]
    return container


def env_of(container: dict, fill: str = "0") -> dict[str, str]:
    """A container's environment; a value from the downward API (the Job's completion index) as ``fill``."""
    return {e["name"]: e["value"] if "value" in e else fill for e in container.get("env", [])}


def configs(objects: dict) -> dict[str, str]:
    return objects[("ConfigMap", k8s.CONFIGMAP)]["data"]


def described_by(objects: dict) -> dict[str, list[str]]:
    """{service: argv} of every container that runs `vlnav ... --config /etc/vlnav/<service>.json`."""
    out = {}
    for obj in workloads(objects).values():
        args = main_container(obj).get("args", [])
        if "--config" in args:
            path = Path(args[args.index("--config") + 1])
            assert str(path.parent) == k8s.CONFIG_DIR, args
            out[path.stem] = args
    return out


SCALED = ("--sims", "3", "--eval-sims", "2", "--encoders", "2", "--gpu-encoders", "1")
SETTINGS = ("--set", "run=scaled", "--set", "model=tiny-clip", "--set", "train_episodes=40")
SETTINGS += ("--set", "expert_policy=ppo", "--set", "sim_task=prompt_style=color-only")
VARIANTS = {
    "defaults": (),
    "scaled, tls, settings": (*SCALED, "--tls-secret", "vlnav-tls", "--namespace", "nav", *SETTINGS),
}


# --- the schemas -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("args", VARIANTS.values(), ids=VARIANTS.keys())
def test_every_object_passes_the_kubernetes_schemas(tmp_path: Path, args: tuple[str, ...]) -> None:
    import kubernetes_validate

    objects = generate(tmp_path, *args)
    assert {kind for kind, _ in objects} == {
        "Namespace",
        "PersistentVolumeClaim",
        "ConfigMap",
        "Service",
        "Deployment",
        "Job",
    }
    for key, obj in objects.items():
        assert kubernetes_validate.validate(obj, K8S_VERSION, strict=True) == K8S_VERSION, key


def test_the_validator_refuses_what_kubernetes_would(tmp_path: Path) -> None:
    """The check above is a real one: a misspelt field, a text where a number goes, a missing name."""
    import kubernetes_validate

    obj = generate(tmp_path)[("Deployment", "encoder")]
    broken = [
        {**obj, "spec": {**obj["spec"], "replica": 2}},
        {**obj, "spec": {**obj["spec"], "replicas": "two"}},
        {**obj, "spec": {**obj["spec"], "template": {"spec": {"containers": [{"image": "vlnav:latest"}]}}}},
    ]
    for bad in broken:
        with pytest.raises(kubernetes_validate.ValidationError):
            kubernetes_validate.validate(bad, K8S_VERSION, strict=True)


def test_names_refer_to_what_exists(tmp_path: Path) -> None:
    """What the schemas cannot see: each mount names a volume of its pod, each claim and config exists, each
    selector selects its own pods, and each --config file is in the ConfigMap."""
    objects = generate(tmp_path, "--tls-secret", "vlnav-tls")
    claims = {name for kind, name in objects if kind == "PersistentVolumeClaim"}
    for name, obj in workloads(objects).items():
        assert obj["metadata"]["namespace"] == "vlnav"
        pod = pod_of(obj)
        volumes = {v["name"]: v for v in pod["volumes"]}
        for c in pod["containers"] + pod.get("initContainers", []):
            assert {m["name"] for m in c["volumeMounts"]} <= set(volumes), (name, c["name"])
        for v in volumes.values():
            if "persistentVolumeClaim" in v:
                assert v["persistentVolumeClaim"]["claimName"] in claims
            if "configMap" in v:
                assert ("ConfigMap", v["configMap"]["name"]) in objects
        if obj["kind"] == "Deployment":
            labels = obj["spec"]["template"]["metadata"]["labels"]
            assert obj["spec"]["selector"]["matchLabels"].items() <= labels.items(), name
    router = objects[("Deployment", "router")]["spec"]["template"]["metadata"]["labels"]
    assert objects[("Service", "router")]["spec"]["selector"].items() <= router.items()
    assert {f"{n}.json" for n in described_by(objects)} == set(configs(objects))


# --- the stack description --------------------------------------------------------------------------------


def _settings_of(args: tuple[str, ...]) -> description.ClusterSettings:
    """The ClusterSettings the options name, read from the command line the way the command reads it."""
    from vlnav.common.config import build
    from vlnav.services.cli import app

    done = CliRunner().invoke(app, ["k8s", "manifests", "--out", "unused", *args, "--print-config"])
    assert done.exit_code == 0, done.output
    return build(k8s.K8sConfig, json.loads(done.output)).cluster_settings()


@pytest.mark.parametrize("args", VARIANTS.values(), ids=VARIANTS.keys())
def test_every_service_runs_the_config_the_description_states(tmp_path: Path, args: tuple[str, ...]) -> None:
    """Both sides derived: the services whose config the manifests run, and cluster()'s; each container's
    command line (its --config file from the ConfigMap, the placeholders as the entry point fills them for
    replica 0) parses through the real CLI, in the container's environment, to the described config. Only
    the fields that differ between replicas are on the command line, and a Deployment's replica is its pod."""
    from vlnav.services import commands as top_level

    objects = generate(tmp_path / "out", *args)
    settings = _settings_of(args)
    expected = description.cluster(settings)
    got = described_by(objects)
    assert set(got) == set(expected), "a service of cluster() is missing from the manifests, or one is extra"
    assert set(workloads(objects)) == set(expected) | {"router", "report"}

    folder = tmp_path / "configs"
    folder.mkdir()
    for key, text in configs(objects).items():
        (folder / key).write_text(text)
    two = dataclasses.replace(settings, sims=2, eval_sims=2)
    first, second = description.cluster(two, replica=0, boot="0"), description.cluster(two, replica=1, boot="1")
    for name, argv in got.items():
        svc = expected[name]
        assert tuple(argv[: len(svc.command[0])]) == svc.command[0], name
        argv = [a.replace(k8s.CONFIG_DIR, str(folder)) for a in argv]
        for placeholder, value in PLACEHOLDERS.items():
            argv = [a.replace(placeholder, value) for a in argv]
        container = main_container(workloads(objects)[name])
        env = {**{k: None for k in os.environ if k.startswith("VLNAV_")}, **env_of(container)}
        config = description.config_of_argv(argv, env)
        varies = {
            f.name
            for f in dataclasses.fields(svc.config)
            if getattr(first[name].config, f.name) != getattr(second[name].config, f.name)
        }
        flags = {a for a in argv if a.startswith("--")} - {"--config"}
        assert len(flags) == len(varies), (name, flags, varies)
        by_pod = {f: "pod-0" for f in varies if getattr(config, f) == "pod-0"}
        if by_pod:
            assert workloads(objects)[name]["kind"] == "Deployment", name
        assert config == dataclasses.replace(svc.config, **by_pod), name

    router = main_container(workloads(objects)["router"])
    command = next(c for c in top_level.COMMANDS if c.name == "router")
    env = {**{k: None for k in os.environ if k.startswith("VLNAV_")}, **env_of(router)}
    proto = "tls" if "--tls-secret" in args else "tcp"
    assert description.config_of_argv(router["args"], env, command) == top_level.RouterConfig(
        listen=(f"{proto}/0.0.0.0:7447",), run=settings.run
    )  # its zenoh config file comes from VLNAV_ZENOH_CONFIG, as every service's (the TLS test below)


def test_a_service_added_to_the_description_and_not_here_is_refused(tmp_path: Path, monkeypatch) -> None:
    """The generator names what its table lacks instead of leaving a service out of the cluster."""
    real = description.cluster

    def more(*args, **kwargs):
        services = real(*args, **kwargs)
        return {**services, "probe-sim": dataclasses.replace(services["sim"], name="probe-sim")}

    monkeypatch.setattr(k8s, "cluster", more)
    cfg = k8s.K8sConfig(out=tmp_path)
    with pytest.raises(LookupError, match=r"missing \['probe-sim'\]"):
        k8s.manifests(cfg)
    monkeypatch.setattr(k8s, "cluster", lambda *a, **kw: {n: s for n, s in real(*a, **kw).items() if n != "train"})
    with pytest.raises(LookupError, match=r"unknown \['train'\]"):
        k8s.manifests(cfg)


def test_a_sim_replica_gets_its_share_through_the_entry_point(tmp_path: Path) -> None:
    """The sim Job's container as the kubelet would start it for completion index 1: the real
    docker/entrypoint.sh fills {replica} from VLNAV_REPLICA (the downward API) and {boot}, and the command
    line it runs is worker 1's config of cluster(), with that boot token in its id."""
    objects = generate(tmp_path / "out", "--sims", "3")
    container = main_container(workloads(objects)["sim"])
    (index,) = [e for e in container["env"] if e["name"] == "VLNAV_REPLICA"]
    assert index["valueFrom"]["fieldRef"]["fieldPath"].endswith("['batch.kubernetes.io/job-completion-index']")
    bindir, seen = tmp_path / "bin", tmp_path / "args"
    bindir.mkdir()
    (bindir / "vlnav").write_text('#!/bin/sh\nprintf \'%s\\n\' "$@" > "$FAKE_ARGS"\n')
    (bindir / "vlnav").chmod(0o755)
    env = {
        **{k: v for k, v in os.environ.items() if not k.startswith("VLNAV_")},
        **env_of(container, fill="1"),
        "VLNAV_DONE_FILE": str(tmp_path / "done"),
        "PATH": f"{bindir}:{os.environ['PATH']}",
        "FAKE_ARGS": str(seen),
    }
    subprocess.run(["sh", str(ROOT / "docker" / "entrypoint.sh"), *container["args"]], env=env, check=True, timeout=30)
    assert (tmp_path / "done").exists()  # the marker the next stage waits for
    argv = seen.read_text().splitlines()
    boot = argv[argv.index("--id") + 1].rsplit("-", 1)[1]
    folder = tmp_path / "configs"
    folder.mkdir()
    (folder / "sim.json").write_text(configs(objects)["sim.json"])
    argv = [a.replace(k8s.CONFIG_DIR, str(folder)) for a in argv]
    got = description.config_of_argv(argv, {k: None for k in os.environ if k.startswith("VLNAV_")})
    settings = dataclasses.replace(description.ClusterSettings(), sims=3, eval_sims=2)  # eval-sim has a replica 1
    assert got == description.cluster(settings, replica=1, boot=boot)["sim"].config


def test_stages_wait_for_what_compose_waits_for(tmp_path: Path) -> None:
    """compose.yaml's depends_on, read from the file: service_healthy X is a wait for X live on the bus,
    service_completed_successfully X a wait for X's marker; and the manifests' init containers wait so."""
    compose = yaml.safe_load((ROOT / "compose.yaml").read_text())["services"]
    mapped = {"service_healthy": "live", "service_completed_successfully": "done"}
    want = {
        name: {f"{mapped[d['condition']]}:{dep}" for dep, d in (svc.get("depends_on") or {}).items() if dep != "init"}
        for name, svc in compose.items()
        if name not in ("init", "watchdog")
    }
    assert set(want) == set(k8s.WORKLOADS)
    assert {name: set(w.after) for name, w in k8s.WORKLOADS.items()} == want
    assert compose["recorder"]["environment"]["VLNAV_STOP_FILE"] == compose["collect"]["environment"]["VLNAV_DONE_FILE"]

    objects = workloads(generate(tmp_path))
    cluster = description.cluster()
    for name, obj in objects.items():
        scripts = " ".join(" ".join(c["command"]) for c in pod_of(obj).get("initContainers", []))
        for dep in k8s.WORKLOADS[name].after:
            how, other = dep.split(":")
            if how == "done":
                marker = env_of(main_container(objects[other]))["VLNAV_DONE_FILE"]
                assert f"[ -e {marker} ]" in scripts, (name, dep)
            else:
                kind = "router" if other == "router" else cluster[other].kind
                assert f'"{kind}"' in scripts and "vlnav status --json" in scripts, (name, dep)
    recorder, collect = env_of(main_container(objects["recorder"])), env_of(main_container(objects["collect"]))
    assert recorder["VLNAV_STOP_FILE"] == collect["VLNAV_DONE_FILE"]  # the recorder closes its files after collect


# --- the options ------------------------------------------------------------------------------------------


def test_replicas_follow_the_options(tmp_path: Path) -> None:
    objects = generate(tmp_path, *SCALED)
    w = workloads(objects)
    for name, n in (("sim", 3), ("eval-sim", 2)):
        spec = w[name]["spec"]
        assert (spec["completionMode"], spec["completions"], spec["parallelism"]) == ("Indexed", n, n), name
        fields = json.loads(configs(objects)[f"{name}.json"])["fields"]
        assert fields["num_workers"] == n and fields["worker_index"] == 0, name
    assert w["encoder"]["spec"]["replicas"] == 2 and w["encoder-gpu"]["spec"]["replicas"] == 1
    assert all(w[n]["spec"]["replicas"] == 1 for n in ("router", "expert", "student"))
    assert w["expert-sim"]["spec"].get("completionMode") is None  # one worker, all the episodes
    defaults = workloads(generate(tmp_path / "defaults"))
    assert defaults["sim"]["spec"]["parallelism"] == description.ClusterSettings.sims
    assert defaults["encoder"]["spec"]["replicas"] == 1 and defaults["encoder-gpu"]["spec"]["replicas"] == 0


def test_the_gpu_encoder_requests_a_gpu_and_the_cpu_one_does_not(tmp_path: Path) -> None:
    objects = generate(tmp_path, "--gpu-encoders", "2", "--gpu-image", "reg.example/vlnav-gpu:1")
    w = workloads(objects)
    gpu, cpu = main_container(w["encoder-gpu"]), main_container(w["encoder"])
    assert gpu["resources"]["limits"] == {"nvidia.com/gpu": 1} and gpu["image"] == "reg.example/vlnav-gpu:1"
    assert {"key": "nvidia.com/gpu", "operator": "Exists", "effect": "NoSchedule"} in pod_of(w["encoder-gpu"])[
        "tolerations"
    ]
    assert json.loads(configs(objects)["encoder-gpu.json"])["fields"]["device"] == "cuda"
    assert json.loads(configs(objects)["encoder.json"])["fields"]["device"] == "cpu"
    for name, obj in w.items():
        if name != "encoder-gpu":
            assert "resources" not in main_container(obj) and "tolerations" not in pod_of(obj), name
    assert cpu["image"] == "vlnav:latest"


def test_tls_material_is_a_referenced_secret_never_written(tmp_path: Path) -> None:
    objects = generate(tmp_path / "tls", "--tls-secret", "vlnav-tls")
    assert not [key for key in objects if key[0] == "Secret"]
    text = "".join(p.read_text() for p in (tmp_path / "tls").glob("*.yaml")).lower()
    for secret in ("private key", "begin certificate", "password", "credentials.txt"):
        assert secret not in text, secret
    for name, obj in workloads(objects).items():
        pod = pod_of(obj)
        (volume,) = [v for v in pod["volumes"] if "secret" in v]
        assert volume["secret"]["secretName"] == "vlnav-tls", name
        for c in pod["containers"] + pod.get("initContainers", []):
            assert {"name": volume["name"], "mountPath": "/run/vlnav", "readOnly": True} in c["volumeMounts"]
            env = env_of(c)
            assert env["VLNAV_ZENOH_CONFIG"] == "/run/vlnav/cluster.json5", (name, c["name"])
            want = "tls/localhost:7447" if name == "router" else "tls/router:7447"
            assert env["VLNAV_CONNECT"] == want or c["name"] != name, (name, c["name"])
    assert main_container(objects[("Deployment", "router")])["args"][-1] == "tls/0.0.0.0:7447"

    plain = workloads(generate(tmp_path / "plain"))
    for name, obj in plain.items():
        assert not [v for v in pod_of(obj)["volumes"] if "secret" in v], name
        assert "VLNAV_ZENOH_CONFIG" not in env_of(main_container(obj)), name


def test_every_service_has_status_probes(tmp_path: Path) -> None:
    """Every container of a service that declares liveliness is probed by docker/healthcheck.py (the code
    of `vlnav status`, the image's compose health check), for its own kind; jobs that declare none are not."""
    objects = workloads(generate(tmp_path))
    cluster = description.cluster()
    kinds = {name: svc.kind for name, svc in cluster.items()} | {"router": "router", "report": None}
    for name, obj in objects.items():
        container = main_container(obj)
        if kinds[name] is None:
            assert not any(p in container for p in ("startupProbe", "readinessProbe", "livenessProbe")), name
            continue
        assert env_of(container)["VLNAV_SERVICE"] == kinds[name], name
        for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
            assert container[probe]["exec"]["command"] == k8s.HEALTHCHECK, (name, probe)
    dockerfile = (ROOT / "Dockerfile").read_text()
    for script in (k8s.HEALTHCHECK[1], k8s.REPORT_SCRIPT[1]):
        assert f"docker/{Path(script).name}" in dockerfile and str(Path(script).parent) in dockerfile


def test_the_recording_lands_on_a_volume_claim(tmp_path: Path) -> None:
    objects = generate(tmp_path, "--storage-class", "nfs", "--runs-size", "50Gi")
    claim = objects[("PersistentVolumeClaim", k8s.RUNS_CLAIM)]["spec"]
    assert claim == {
        "accessModes": ["ReadWriteMany"],
        "resources": {"requests": {"storage": "50Gi"}},
        "storageClassName": "nfs",
    }
    out_dir = json.loads(configs(objects)["recorder.json"])["fields"]["out_dir"]
    recorder = pod_of(workloads(objects)["recorder"])
    (runs,) = [
        v["name"] for v in recorder["volumes"] if v.get("persistentVolumeClaim", {}).get("claimName") == k8s.RUNS_CLAIM
    ]
    (mount,) = [m["mountPath"] for m in recorder["containers"][0]["volumeMounts"] if m["name"] == runs]
    assert out_dir.startswith(mount + "/")


def test_a_second_run_replaces_its_own_files_only(tmp_path: Path) -> None:
    generate(tmp_path)
    mine, stale = tmp_path / "kustomization.yaml", tmp_path / "50-gone.yaml"
    mine.write_text("resources: []\n")
    stale.write_text(k8s.HEADER + "kind: Job\n")
    k8s.write(k8s.K8sConfig(out=tmp_path, sims=4))
    assert mine.exists() and not stale.exists() and "completions: 4" in (tmp_path / "50-sim.yaml").read_text()


def test_missing_out_is_named() -> None:
    from vlnav.services.cli import app

    assert "missing --out" in user_error(app, ["k8s", "manifests"])
