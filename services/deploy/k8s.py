"""`vlnav k8s manifests`: the cluster on Kubernetes, generated from the stack description.

Every `vlnav` workload is a service of ``description.cluster()`` (what compose.yaml runs): its config, as
``common.config.save_config`` writes it, goes into one ConfigMap, and its container runs
``vlnav <command> --config /etc/vlnav/<name>.json`` through the image's entry point (docker/entrypoint.sh).
Only the fields that differ between replicas (a sim's ``--worker-index`` and ``--id``, an encoder's ``--id``)
are given on the command line, as placeholders the entry point fills in: ``{replica}`` (the Job's completion
index), ``{boot}`` (new at every container start) and ``{hostname}`` (the pod's name). Which fields those
are is read from the description too, by comparing two replicas' configs, so no option is written here.

How each service runs is the Kubernetes part, stated once in :data:`WORKLOADS`:

* Deployments for what runs until it is deleted: the router (with a Service), the CPU and GPU encoders, the
  expert, the student. A Deployment's pods are interchangeable, so a replica's id is its pod's name.
* Indexed Jobs for the sim workers: each runs its share of the episodes (worker i: i, i+N, ...) and exits,
  which a Deployment would start again; the completion index is the worker index.
* Jobs for the stages that end: the recorder (it closes its files when collection ends), collect, train,
  the evaluations and the report.

Compose orders the stages with ``depends_on``; here an init container waits instead, for the services a
stage needs to be live on the bus (``vlnav status``) or for the marker file an earlier Job leaves on the
shared volume when it succeeds (VLNAV_DONE_FILE of the entry point). tests/cluster/test_k8s_manifests.py
checks these waits against compose.yaml's ``depends_on``, the configs against ``cluster()``, and every object
against the Kubernetes schemas (kubernetes-validate, offline).
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vlnav.common.config import config_json, flag_of, opt
from vlnav.services.stack.description import NOT_DESCRIBED, ClusterSettings, Service, cluster

PULL_POLICIES = ("IfNotPresent", "Always", "Never")
ACCESS_MODES = ("ReadWriteMany", "ReadWriteOnce")
_DNS_LABEL = re.compile(r"^[a-z0-9]([-a-z0-9]{0,61}[a-z0-9])?$")
_SET_ONLY_BY_OPTION = ("sims", "eval_sims")


def parse_settings(items: list[str] | tuple[str, ...]) -> tuple[tuple[str, str], ...]:
    """``["name=value", ...]`` -> (name, value) pairs of ClusterSettings fields (checked by the config)."""
    out = []
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"a setting must look like name=value, got {item!r}")
        out.append((name.strip().replace("-", "_"), value))
    return tuple(out)


@dataclass(frozen=True)
class ClusterTarget:
    """What the cluster generators (Kubernetes here, Docker Swarm in swarm.py) share: where to write, the sim
    shares, the images and compose's settings."""

    out: Path
    """Where to write: for Kubernetes a folder of manifests (created; files an earlier run wrote there are
    replaced), for swarm the stack file (its configs go to <out stem>-configs/ beside it; both replaced)."""
    sims: int = ClusterSettings.sims
    """Sim workers of the demonstrations: the episodes are shared out in this many parts (worker i: i, i+N, ...),
    one per pod of the `sim` Job on Kubernetes, one per task slot of the `sim` service on swarm."""
    eval_sims: int = ClusterSettings.eval_sims
    """Sim workers of the student's evaluation (`eval-sim`)."""
    image: str = "vlnav:latest"
    """Image of every service (the Dockerfile's; docs/deployment.md), on every node or in a registry they reach."""
    gpu_image: str = "vlnav-gpu:latest"
    """Image of the GPU encoders (a CUDA torch)."""
    settings: tuple[tuple[str, str], ...] = field(
        default=(), metadata=opt(flag="--set", parse=parse_settings, cli_type=list[str])
    )
    """Another setting of the experiment as name=value (repeatable): a field of compose's settings, the
    VLNAV_<NAME> variables (run, model, envs, train_episodes, eval_episodes, epochs, profile, sim_task, ...),
    e.g. --set model=tiny-clip."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        for name in ("sims", "eval_sims"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")

    def cluster_settings(self) -> ClusterSettings:
        """compose's settings: ``--set`` pairs over the defaults, and the sim counts of their options."""
        return settings_from_options(self.settings, self.sims, self.eval_sims)


@dataclass(frozen=True)
class K8sConfig(ClusterTarget):
    """Write Kubernetes manifests of the cluster (the services compose.yaml runs, from the stack description)
    into a folder, one object a file, for `kubectl apply -f OUT`."""

    namespace: str = "vlnav"
    """Namespace of every object (the manifests create it)."""
    encoders: int = 1
    """Replicas of the CPU encoder Deployment (later: kubectl scale deployment/encoder --replicas=N)."""
    gpu_encoders: int = 0
    """Replicas of the GPU encoder Deployment, each requesting one nvidia.com/gpu (runs --gpu-image)."""
    pull_policy: str = field(default="IfNotPresent", metadata=opt(choices=PULL_POLICIES))
    """imagePullPolicy of every container (IfNotPresent suits images loaded into the cluster's nodes)."""
    tls_secret: str = ""
    """Secret holding the zenoh TLS files and passwords (as docker/make-secrets.sh writes them), mounted at
    /run/vlnav in every pod; the bus then runs over tls/. Empty: plain TCP inside the cluster."""
    tls_zenoh_config: str = "cluster.json5"
    """File of --tls-secret that every service reads as its zenoh config."""
    storage_class: str = ""
    """storageClassName of the two volumes (runs: recordings, checkpoints, reports; models); empty: the
    cluster's default class."""
    access_mode: str = field(default="ReadWriteMany", metadata=opt(choices=ACCESS_MODES))
    """Access mode of the volumes: every pod mounts them, so ReadWriteMany, or ReadWriteOnce on one node."""
    runs_size: str = "20Gi"
    """Size of the runs volume (/data/runs)."""
    models_size: str = "10Gi"
    """Size of the models volume (/data/models)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("encoders", "gpu_encoders"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.encoders + self.gpu_encoders < 1:
            raise ValueError("encoders + gpu_encoders must be >= 1: the sims' frames need an encoder")
        if not _DNS_LABEL.match(self.namespace):
            raise ValueError(f"namespace must be a DNS label (a-z, 0-9, -), got {self.namespace!r}")
        if self.tls_secret and not _DNS_LABEL.match(self.tls_secret.replace(".", "-")):
            raise ValueError(f"tls_secret must be a Kubernetes object name, got {self.tls_secret!r}")
        self.cluster_settings()  # a bad --set fails here, before anything is written


def bus_env(proto: str, run: str, zenoh_config: str, service_kind: str | None) -> dict[str, str]:
    """compose's x-vlnav bus environment (client mode, the router by name), with the zenoh config file of the
    mounted TLS material when ``zenoh_config`` names one, and the service kind when there is one."""
    env = {
        "VLNAV_MODE": "client",
        "VLNAV_CONNECT": f"{proto}/{ROUTER}:{PORT}",
        "VLNAV_RUN": run,
        "VLNAV_LOG_LEVEL": "info",
        "HF_HUB_OFFLINE": "0",
    }
    if zenoh_config:
        env["VLNAV_ZENOH_CONFIG"] = f"{SECRETS_DIR}/{zenoh_config}"
    if service_kind:
        env["VLNAV_SERVICE"] = service_kind
    return env


def liveliness_kind(services: dict[str, Service], service: str) -> str:
    """The kind whose liveliness token says ``service`` is up (a wait on the bus); ValueError if it has none."""
    if service == ROUTER:
        return ROUTER
    kind = services[service].kind
    if kind is None:
        raise ValueError(f"{service} declares no liveliness: wait for done:{service} instead")
    return kind


def settings_from_options(pairs: Any, sims: int, eval_sims: int) -> ClusterSettings:
    """compose's settings from a generator's ``--set`` (name, value) pairs over the defaults and its sim counts
    (set only by their own options); ValueError names a bad pair."""
    known = {f.name for f in dataclasses.fields(ClusterSettings)}
    for name, _ in pairs:
        if name in _SET_ONLY_BY_OPTION:
            raise ValueError(f"--set {name}: give it as --{name.replace('_', '-')}")
        if name not in known:
            raise ValueError(f"--set {name}: unknown setting; known: {', '.join(sorted(known))}")
    env = {f"VLNAV_{name.upper()}": value for name, value in pairs}
    env |= {"VLNAV_SIMS": str(sims), "VLNAV_EVAL_SIMS": str(eval_sims)}
    try:
        return ClusterSettings.from_env(env)
    except ValueError as exc:
        raise ValueError(f"--set: {exc}") from None


# --- how each service runs --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Workload:
    """How one service of the cluster runs on Kubernetes."""

    kind: str
    """Deployment (runs until deleted), Job (runs to its end) or IndexedJob (N workers, index = worker)."""
    after: tuple[str, ...] = ()
    """What the pod waits for before it starts: ``live:<service>`` (that service's kind is on the bus) or
    ``done:<service>`` (that Job succeeded). compose.yaml's depends_on, service_healthy and
    service_completed_successfully."""
    stops_with: str | None = None
    """A Job that ends when another one is done (the recorder closes its files when `collect` is)."""


WORKLOADS: dict[str, Workload] = {
    "router": Workload("Deployment"),
    "encoder": Workload("Deployment", after=("live:router",)),
    "encoder-gpu": Workload("Deployment", after=("live:router",)),
    "expert": Workload("Deployment", after=("live:router",)),
    "recorder": Workload("Job", after=("live:router",), stops_with="collect"),
    "sim": Workload("IndexedJob", after=("live:encoder", "live:expert", "live:recorder")),
    "collect": Workload("Job", after=("live:router",)),
    "train": Workload("Job", after=("done:recorder",)),
    "student": Workload("Deployment", after=("live:router", "done:train")),
    "eval-sim": Workload("IndexedJob", after=("live:student", "live:encoder")),
    "expert-sim": Workload("Job", after=("live:expert", "done:train")),
    "evaluate-student": Workload("Job", after=("done:train",)),
    "evaluate-expert": Workload("Job", after=("done:train",)),
    "report": Workload("Job", after=("done:evaluate-student", "done:evaluate-expert")),
}
"""Every workload of the manifests: the services of ``cluster()``, the router (NOT_DESCRIBED) and the report
(compose's own script); a service added to ``cluster()`` without a line here is refused by :func:`manifests`."""

PORT = 7447
ROUTER = "router"
REPORT = "report"
CONFIG_DIR = "/etc/vlnav"
RUNS_DIR = "/data/runs"
MODELS_DIR = "/data/models"
SECRETS_DIR = "/run/vlnav"
CONFIGMAP = "vlnav-configs"
RUNS_CLAIM = "vlnav-runs"
MODELS_CLAIM = "vlnav-models"
GPU = "nvidia.com/gpu"
HEALTHCHECK = ["python3", "/usr/local/bin/healthcheck.py"]
"""The probe of every service that declares liveliness: `vlnav status`'s code, as compose's health check."""
REPORT_SCRIPT = ["python3", "/usr/local/bin/cluster_report.py"]
HEADER = "# Generated by `vlnav k8s manifests` from the stack description (services/deploy/k8s.py): regenerate, do not edit.\n"

# --- replicas ---------------------------------------------------------------------------------------------

_SENTINELS = ((4711, "b00t1"), (5813, "b00t2"))


def per_replica_fields(settings: ClusterSettings) -> dict[str, dict[str, str]]:
    """{service: {field: template}} of the fields whose value differs between replicas (``{replica}``,
    ``{boot}`` where the replica number and boot token stand), read from ``cluster()`` itself."""
    wide = dataclasses.replace(settings, sims=max(_SENTINELS)[0] + 1, eval_sims=max(_SENTINELS)[0] + 1)
    base = cluster(wide, replica=0, boot="0")
    (r1, b1), (r2, b2) = _SENTINELS
    one, two = cluster(wide, replica=r1, boot=b1), cluster(wide, replica=r2, boot=b2)
    out: dict[str, dict[str, str]] = {}
    for name, svc in base.items():
        for f in dataclasses.fields(svc.config):
            v0, v1 = getattr(svc.config, f.name), getattr(one[name].config, f.name)
            if v0 == v1:
                continue
            template = "{replica}" if v1 == r1 else str(v1).replace(str(r1), "{replica}").replace(b1, "{boot}")
            again = template.replace("{replica}", str(r2)).replace("{boot}", b2)
            if again != str(getattr(two[name].config, f.name)):
                raise ValueError(f"{name}.{f.name}: cannot tell how it varies between replicas ({v0!r}, {v1!r})")
            out.setdefault(name, {})[f.name] = template
    return out


def replica_argv(svc: Service, templates: dict[str, str], workload: Workload) -> list[str]:
    """The per-replica options of one container: a Deployment's pods have no index, so there a field that
    names the replica is the pod's name (unique, and it names the service)."""
    argv: list[str] = []
    fields = {f.name: f for f in dataclasses.fields(svc.config)}
    for name, template in templates.items():
        if workload.kind == "Deployment" and "{replica}" in template:
            if template == "{replica}":
                raise ValueError(f"{svc.name}.{name}: a Deployment's pods have no index; run it as an IndexedJob")
            template = "{hostname}"
        argv += [flag_of(fields[name]), template]
    return argv


# --- objects ----------------------------------------------------------------------------------------------


def manifests(cfg: K8sConfig) -> list[tuple[str, dict[str, Any]]]:
    """(file name, object) of every object, in the order `kubectl apply -f` should create them."""
    s = cfg.cluster_settings()
    services = cluster(s)
    missing = sorted(set(services) - set(WORKLOADS))
    stale = sorted(set(WORKLOADS) - set(services) - {*NOT_DESCRIBED, REPORT})
    if missing or stale:
        raise LookupError(
            f"services/deploy/k8s.py WORKLOADS must name every service of cluster(): missing {missing}, unknown {stale}"
        )
    bad = sorted(n for n in WORKLOADS if not _DNS_LABEL.match(n))
    if bad:
        raise ValueError(f"service names {bad} are not Kubernetes object names")
    ctx = _Context(cfg, s, services)
    templates = per_replica_fields(s)

    objects: list[tuple[str, dict[str, Any]]] = [
        ("00-namespace.yaml", {"apiVersion": "v1", "kind": "Namespace", "metadata": {"name": cfg.namespace}}),
        ("10-volume-runs.yaml", ctx.claim(RUNS_CLAIM, cfg.runs_size)),
        ("10-volume-models.yaml", ctx.claim(MODELS_CLAIM, cfg.models_size)),
        ("20-configs.yaml", ctx.configmap()),
        ("30-router.yaml", ctx.router()),
        ("30-router-service.yaml", ctx.router_service()),
    ]
    for name, svc in services.items():
        workload = WORKLOADS[name]
        argv = [*svc.argv(f"{CONFIG_DIR}/{name}.json"), *replica_argv(svc, templates.get(name, {}), workload)]
        container = ctx.container(name, cfg.gpu_image if _on_gpu(svc) else cfg.image, argv, svc.kind)
        if _on_gpu(svc):
            container["resources"] = {"limits": {GPU: 1}}
        prefix = "40" if workload.kind == "Deployment" else "50"
        objects.append((f"{prefix}-{name}.yaml", ctx.workload(name, workload, container, svc)))
    objects.append((f"50-{REPORT}.yaml", ctx.report()))
    return objects


def write(cfg: K8sConfig) -> list[Path]:
    """Write :func:`manifests` into ``cfg.out`` (files an earlier run wrote there, and only those, replaced)."""
    import yaml

    objects = manifests(cfg)
    cfg.out.mkdir(parents=True, exist_ok=True)
    for old in cfg.out.glob("*.yaml"):
        with old.open() as f:
            if f.readline() == HEADER:
                old.unlink()
    paths = []
    for name, obj in objects:
        path = cfg.out / name
        path.write_text(HEADER + yaml.dump(obj, Dumper=yaml_dumper(), sort_keys=False, width=4096))
        paths.append(path)
    return paths


def _labels(name: str, run: str, component: str) -> dict[str, str]:
    return {
        "app.kubernetes.io/name": name,
        "app.kubernetes.io/instance": run,
        "app.kubernetes.io/component": component,
        "app.kubernetes.io/part-of": "vlnav",
    }


class _Context:
    """What every object of one generation shares: names, volumes, the bus environment."""

    def __init__(self, cfg: K8sConfig, settings: ClusterSettings, services: dict[str, Service]) -> None:
        self.cfg, self.s, self.services = cfg, settings, services
        self.proto = "tls" if cfg.tls_secret else "tcp"
        self.run_dir = f"{RUNS_DIR}/{settings.run}"
        self.config_json = {f"{name}.json": config_json(svc.config) for name, svc in services.items()}

    def meta(self, name: str, component: str, **extra: Any) -> dict[str, Any]:
        return {"name": name, "namespace": self.cfg.namespace, "labels": _labels(name, self.s.run, component), **extra}

    def marker(self, service: str) -> str:
        """The file a Job leaves on the runs volume when it succeeded (the entry point's VLNAV_DONE_FILE)."""
        return f"{self.run_dir}/.k8s-done-{service}"

    def kind_of(self, service: str) -> str:
        return liveliness_kind(self.services, service)

    # --- storage and configs

    def claim(self, name: str, size: str) -> dict[str, Any]:
        spec: dict[str, Any] = {"accessModes": [self.cfg.access_mode], "resources": {"requests": {"storage": size}}}
        if self.cfg.storage_class:
            spec["storageClassName"] = self.cfg.storage_class
        return {
            "apiVersion": "v1",
            "kind": "PersistentVolumeClaim",
            "metadata": self.meta(name, "storage"),
            "spec": spec,
        }

    def configmap(self) -> dict[str, Any]:
        return {
            "apiVersion": "v1",
            "kind": "ConfigMap",
            "metadata": self.meta(CONFIGMAP, "config"),
            "data": self.config_json,
        }

    # --- containers

    def env(self, service_kind: str | None) -> list[dict[str, Any]]:
        """The bus environment of compose's x-vlnav (client mode, the router by name, no multicast)."""
        env = bus_env(self.proto, self.s.run, self.cfg.tls_zenoh_config if self.cfg.tls_secret else "", service_kind)
        return [{"name": k, "value": v} for k, v in env.items()]

    def mounts(self) -> list[dict[str, Any]]:
        mounts: list[dict[str, Any]] = [
            {"name": "runs", "mountPath": RUNS_DIR},
            {"name": "models", "mountPath": MODELS_DIR},
            {"name": "configs", "mountPath": CONFIG_DIR, "readOnly": True},
            {"name": "shm", "mountPath": "/dev/shm"},
        ]
        if self.cfg.tls_secret:
            mounts.append({"name": "secrets", "mountPath": SECRETS_DIR, "readOnly": True})
        return mounts

    def volumes(self) -> list[dict[str, Any]]:
        volumes: list[dict[str, Any]] = [
            {"name": "runs", "persistentVolumeClaim": {"claimName": RUNS_CLAIM}},
            {"name": "models", "persistentVolumeClaim": {"claimName": MODELS_CLAIM}},
            {"name": "configs", "configMap": {"name": CONFIGMAP}},
            # zenoh's shared-memory pools want more than the runtime's 64 MB /dev/shm (compose: shm_size 1gb).
            {"name": "shm", "emptyDir": {"medium": "Memory", "sizeLimit": "1Gi"}},
        ]
        if self.cfg.tls_secret:
            # Referenced, never written here: the Secret is made from docker/make-secrets.sh's files.
            volumes.append({"name": "secrets", "secret": {"secretName": self.cfg.tls_secret, "defaultMode": 0o440}})
        return volumes

    def container(self, name: str, image: str, args: list[str], service_kind: str | None) -> dict[str, Any]:
        """A `vlnav` container: the image's entry point runs ``vlnav ARGS`` (placeholders filled in)."""
        container: dict[str, Any] = {
            "name": name,
            "image": image,
            "imagePullPolicy": self.cfg.pull_policy,
            "args": args,
            "env": self.env(service_kind),
            "volumeMounts": self.mounts(),
        }
        if service_kind:
            container |= _probes()
        if name == ROUTER:
            container["ports"] = [{"name": "zenoh", "containerPort": PORT, "protocol": "TCP"}]
        return container

    def waits(self, after: tuple[str, ...]) -> list[dict[str, Any]]:
        """Init containers that hold a pod until what it comes ``after`` is done or live."""
        done = [self.marker(a.removeprefix("done:")) for a in after if a.startswith("done:")]
        live = sorted({self.kind_of(a.removeprefix("live:")) for a in after if a.startswith("live:")})
        out = []
        if done:
            test = " && ".join(f"[ -e {shlex.quote(m)} ]" for m in done)
            out.append(self._wait("wait-stages", test, f"waiting for {' '.join(done)}"))
        if live:
            need = "{" + ", ".join(f'"{k}"' for k in live) + "}"
            check = f'import json, sys; live = {{r.get("service") for r in json.load(sys.stdin)}}; sys.exit(not {need} <= live)'
            test = f"vlnav status --json 2>/dev/null | python3 -c {shlex.quote(check)} 2>/dev/null"
            out.append(self._wait("wait-services", test, f"waiting for live {', '.join(live)} on the bus"))
        return out

    def _wait(self, name: str, test: str, message: str) -> dict[str, Any]:
        return {
            "name": name,
            "image": self.cfg.image,
            "imagePullPolicy": self.cfg.pull_policy,
            "command": ["sh", "-c", f"until {test}; do echo {shlex.quote(message)}; sleep 5; done"],
            "env": self.env(None),
            "volumeMounts": self.mounts(),
        }

    # --- workloads

    def pod(self, containers: list[dict[str, Any]], after: tuple[str, ...], restart: str) -> dict[str, Any]:
        spec: dict[str, Any] = {
            "restartPolicy": restart,
            # the image's user (Dockerfile: vlnav, uid 1000) owns what it writes on the volumes
            "securityContext": {"runAsNonRoot": True, "runAsUser": 1000, "runAsGroup": 1000, "fsGroup": 1000},
            "containers": containers,
            "volumes": self.volumes(),
        }
        waits = self.waits(after)
        if waits:
            spec["initContainers"] = waits
        if any(GPU in c.get("resources", {}).get("limits", {}) for c in containers):
            spec["tolerations"] = [{"key": GPU, "operator": "Exists", "effect": "NoSchedule"}]
        return spec

    def workload(self, name: str, w: Workload, container: dict[str, Any], svc: Service | None) -> dict[str, Any]:
        env = container["env"]
        if w.stops_with:
            env.append({"name": "VLNAV_STOP_FILE", "value": self.marker(w.stops_with)})
        if w.kind != "Deployment" and "command" not in container:  # the entry point's marker
            env.append({"name": "VLNAV_DONE_FILE", "value": self.marker(name)})
        if w.kind == "IndexedJob":
            index = "metadata.annotations['batch.kubernetes.io/job-completion-index']"
            env.append({"name": "VLNAV_REPLICA", "valueFrom": {"fieldRef": {"fieldPath": index}}})
        labels = _labels(name, self.s.run, "service" if w.kind == "Deployment" else "stage")
        annotations = {}
        if svc is not None:  # a changed config rolls the pods of a Deployment
            digest = hashlib.sha256(self.config_json[f"{name}.json"].encode()).hexdigest()[:16]
            annotations = {"vlnav/config-sha256": digest}
        template: dict[str, Any] = {
            "metadata": {"labels": labels, **({"annotations": annotations} if annotations else {})},
            "spec": self.pod([container], w.after, "Always" if w.kind == "Deployment" else "OnFailure"),
        }
        if w.kind == "Deployment":
            selector = {k: labels[k] for k in ("app.kubernetes.io/name", "app.kubernetes.io/instance")}
            spec = {"replicas": self.replicas(name), "selector": {"matchLabels": selector}, "template": template}
            return {"apiVersion": "apps/v1", "kind": "Deployment", "metadata": self.meta(name, "service"), "spec": spec}
        spec = {"backoffLimit": 6, "template": template}
        if w.kind == "IndexedJob":
            n = self.replicas(name)
            spec = {"completionMode": "Indexed", "completions": n, "parallelism": n, **spec}
        return {"apiVersion": "batch/v1", "kind": "Job", "metadata": self.meta(name, "stage"), "spec": spec}

    def replicas(self, name: str) -> int:
        """Pods of a service: the sim Jobs' from the description (each worker's num_workers), the CPU and GPU
        encoders' from the options, one of everything else."""
        if WORKLOADS[name].kind == "IndexedJob":
            return int(self.services[name].config.num_workers)
        if name in self.services and self.services[name].kind == "encoder":
            return self.cfg.gpu_encoders if _on_gpu(self.services[name]) else self.cfg.encoders
        return 1

    def router(self) -> dict[str, Any]:
        """`vlnav router`, listening on every interface of its pod; its health check asks itself."""
        args = [ROUTER, "--listen", f"{self.proto}/0.0.0.0:{PORT}"]
        container = self.container(ROUTER, self.cfg.image, args, ROUTER)
        for var in container["env"]:
            if var["name"] == "VLNAV_CONNECT":
                var["value"] = f"{self.proto}/localhost:{PORT}"
        return self.workload(ROUTER, WORKLOADS[ROUTER], container, None)

    def router_service(self) -> dict[str, Any]:
        """The name every client dials (tcp/router:7447), and the name the TLS certificate must cover."""
        selector = {"app.kubernetes.io/name": ROUTER, "app.kubernetes.io/instance": self.s.run}
        port = {"name": "zenoh", "port": PORT, "targetPort": PORT, "protocol": "TCP"}
        return {
            "apiVersion": "v1",
            "kind": "Service",
            "metadata": self.meta(ROUTER, "service"),
            "spec": {"selector": selector, "ports": [port]},
        }

    def report(self) -> dict[str, Any]:
        """compose's last stage: docker/cluster_report.py writes runs/<run>/report from the stages' JSON."""
        container = self.container(REPORT, self.cfg.image, [self.run_dir], None)
        container["command"] = REPORT_SCRIPT
        container["env"] += [
            {"name": "VLNAV_MODEL", "value": self.s.model},
            {"name": "VLNAV_PROFILE", "value": self.s.profile},
            {"name": "VLNAV_EXPERT_POLICY", "value": self.s.expert_policy},
        ]
        return self.workload(REPORT, WORKLOADS[REPORT], container, None)


def _on_gpu(svc: Service) -> bool:
    """Whether a service's config runs it on a CUDA device (the GPU encoder): its pod requests a GPU."""
    return getattr(svc.config, "device", None) == "cuda"


def _probes() -> dict[str, Any]:
    """Probes of a service that declares liveliness: healthy while `vlnav status` lists it from this pod.
    Startup allows 10 minutes (model loads); liveness restarts a pod off the bus for 5 minutes."""
    probe = {"exec": {"command": HEALTHCHECK}, "timeoutSeconds": 20}
    return {
        "startupProbe": {**probe, "periodSeconds": 10, "failureThreshold": 60},
        "readinessProbe": {**probe, "periodSeconds": 15, "failureThreshold": 3},
        "livenessProbe": {**probe, "periodSeconds": 30, "failureThreshold": 10},
    }


def yaml_dumper() -> type:
    import yaml

    class Dumper(yaml.SafeDumper):  # type: ignore[misc]
        """Multi-line text (configs, swarm's preludes) as YAML blocks, so the files read like what they hold;
        no anchors for the objects that repeat (probes)."""

        def ignore_aliases(self, data: Any) -> bool:
            return True

    def text(dumper: yaml.SafeDumper, value: str) -> yaml.Node:
        return dumper.represent_scalar("tag:yaml.org,2002:str", value, style="|" if "\n" in value else None)

    Dumper.add_representer(str, text)
    return Dumper
