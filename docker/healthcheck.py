"""Container health check: healthy when `vlnav status` lists a live service running in this container.

Every vlnav service declares a liveliness token and answers an info query with its host name
(common/bus.py Presence), so "a row whose host is this container's host name" means the process is up,
reached the router and is visible to the rest of the cluster, which is what "healthy" should mean here.

    python3 healthcheck.py [SERVICE]     # SERVICE (or $VLNAV_SERVICE) narrows it to one service kind

Bus settings come from the environment (VLNAV_MODE, VLNAV_CONNECT, VLNAV_ZENOH_CONFIG), as for the service.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys


def main() -> int:
    service = sys.argv[1] if len(sys.argv) > 1 else os.environ.get("VLNAV_SERVICE", "")
    run = os.environ.get("VLNAV_RUN", "*")
    cmd = ["vlnav", "status", "--json", "--run", "*" if service == "router" else run, "--timeout-s", "2"]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=20)
    except subprocess.TimeoutExpired:
        print("vlnav status did not answer within 20 s")
        return 1
    if done.returncode != 0:
        print(f"vlnav status failed ({done.returncode}): {done.stderr.strip()[-300:]}")
        return 1
    rows = json.loads(done.stdout or "[]")
    host = socket.gethostname()
    mine = [r for r in rows if r.get("host") == host and (not service or r.get("service") == service)]
    if not mine:
        seen = sorted({f"{r.get('service')}@{r.get('host')}" for r in rows})
        print(f"no live {service or 'vlnav'} service on host {host}; the bus shows {seen[:20]}")
        return 1
    print(", ".join(f"{r['service']}/{r['id']}" for r in mine))
    return 0


if __name__ == "__main__":
    sys.exit(main())
