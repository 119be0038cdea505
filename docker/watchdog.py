"""Restarts the sim and encoder containers of this compose project that died before their work was done.

Docker's restart policies restart a container whose process crashed, but never one that was killed or
stopped from outside (`docker kill`, `docker stop`, an operator's mistake): Docker counts those as manual
stops. A sim worker that vanished that way leaves its share of episodes unrun, so this watchdog restarts
every container of the watched services that exited with a non-zero status (the entry point exits 143 when
a service was stopped by a signal that was not its stop marker). A restarted sim worker reruns its
episodes under a new worker id (compose.yaml: ``--id sim{replica}-{boot}``), and every consumer keys
episodes by (seed, episode), so nothing is counted twice and nothing is missing.

It needs the Docker socket (compose profile ``self-heal``), finds its own project from its container's
labels, and stops when the run's VLNAV_STOP_FILE appears.

    VLNAV_WATCH_SERVICES=sim,encoder python3 watchdog.py
"""

from __future__ import annotations

import http.client
import json
import logging
import os
import signal
import socket
import sys
import threading
import urllib.parse

log = logging.getLogger("watchdog")


class DockerAPI:
    """The three Docker Engine API calls this needs, over the unix socket (no client library in the image)."""

    def __init__(self, socket_path: str) -> None:
        self.socket_path = socket_path

    def call(self, method: str, path: str) -> object:
        conn = http.client.HTTPConnection("docker")
        conn.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        conn.sock.settimeout(30)
        conn.sock.connect(self.socket_path)
        try:
            conn.request(method, path)
            resp = conn.getresponse()
            body = resp.read()
        finally:
            conn.close()
        if resp.status >= 400:
            raise OSError(f"docker API {method} {path}: {resp.status} {body[:200]!r}")
        return json.loads(body) if body else None

    def labels_of(self, container: str) -> dict[str, str]:
        return self.call("GET", f"/containers/{container}/json")["Config"]["Labels"] or {}

    def containers(self, project: str) -> list[dict]:
        filters = json.dumps({"label": [f"com.docker.compose.project={project}"]})
        return self.call("GET", "/containers/json?all=1&filters=" + urllib.parse.quote(filters))

    def start(self, container_id: str) -> None:
        self.call("POST", f"/containers/{container_id}/start")


def exit_code(container: dict) -> int | None:
    """Exit status from the list entry's Status text, e.g. 'Exited (137) 3 seconds ago'."""
    status = container.get("Status", "")
    if container.get("State") != "exited" or "(" not in status:
        return None
    try:
        return int(status.split("(", 1)[1].split(")", 1)[0])
    except ValueError:
        return None


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s watchdog %(levelname)s: %(message)s")
    api = DockerAPI(os.environ.get("VLNAV_DOCKER_SOCKET", "/var/run/docker.sock"))
    watched = {s.strip() for s in os.environ.get("VLNAV_WATCH_SERVICES", "sim,encoder").split(",") if s.strip()}
    stop_file = os.environ.get("VLNAV_STOP_FILE", "")
    period_s = float(os.environ.get("VLNAV_WATCH_PERIOD_S", "3"))
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        project = api.labels_of(socket.gethostname())["com.docker.compose.project"]
    except (OSError, KeyError) as exc:
        log.error("cannot find this container's compose project through the Docker socket: %s", exc)
        return 1
    log.info("watching %s of project %s", ", ".join(sorted(watched)), project)
    restarts: dict[str, int] = {}
    while not stop.wait(period_s):
        if stop_file and os.path.exists(stop_file):
            log.info("%s appeared: run over, %d restart(s): %s", stop_file, sum(restarts.values()), restarts)
            return 0
        try:
            for c in api.containers(project):
                service = c.get("Labels", {}).get("com.docker.compose.service")
                code = exit_code(c)
                # 64: a configuration error (docker/entrypoint.sh); restarting would fail the same way.
                if service in watched and code not in (None, 0, 64):
                    name = c["Names"][0].lstrip("/")
                    log.warning("%s exited with status %d before its work was done: restarting it", name, code)
                    api.start(c["Id"])
                    restarts[name] = restarts.get(name, 0) + 1
        except OSError as exc:
            log.warning("docker API: %s", exc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
