"""Many routers, for real: one `vlnav router` per "host" (a container each), router B connected to router A,
and every other process a client of its own host's router only, as docs/deployment.md section 8 lays out.

A publisher behind router A sends numbered messages (the project's bus: common.bus sessions, a reliable
publisher), a subscriber behind router B counts them: every number arrives exactly once (no loss, no
duplicate) and in order. A second subscriber behind A checks that A's own clients get everything as well.
Uses the image and engine of
tests/cluster/test_docker_cluster.py; skips where no engine can be started.
"""

from __future__ import annotations

import json
import os
import time

import pytest
from test_docker_cluster import engine, sh  # noqa: F401  (engine: the fixture)
from test_swarm import swarm_image  # noqa: F401  (the test's own image tag)
from vlnav_testing import IN_TREE_BUILDS

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900), pytest.mark.xdist_group(IN_TREE_BUILDS)]

COUNT = 2000
KEY = "vlnav/routers/seq"

PEER = r"""
import json, os, struct, sys, time
from vlnav.common import bus

role, count, key = sys.argv[1], int(sys.argv[2]), sys.argv[3]
with bus.open_session(bus.BusConfig.from_env()) as session:
    if role == "sub":
        seen = []
        sub = session.declare_subscriber(key, lambda s: seen.append(struct.unpack(">I", bytes(s.payload.to_bytes()))[0]))
        ready = session.liveliness().declare_token(key + "/ready/" + os.environ["HOSTNAME"])
        print("ready", flush=True)
        deadline = time.monotonic() + 300
        while len(seen) < count and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(2)  # anything late (a duplicate) still counts
        print(json.dumps({"received": len(seen), "unique": len(set(seen)), "in_order": seen == sorted(seen),
                          "first": seen[:3], "missing": sorted(set(range(count)) - set(seen))[:10]}), flush=True)
    else:
        subscribers = int(sys.argv[4])
        deadline = time.monotonic() + 120
        while True:  # zenoh keeps no history: publish once every subscriber is reachable through the routers
            replies = [r for r in session.liveliness().get(key + "/ready/*", timeout=2.0) if r.ok is not None]
            if len(replies) >= subscribers or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        pub = bus.declare_publisher(session, key)
        for i in range(count):
            pub.put(struct.pack(">I", i))
        time.sleep(3)
        print(json.dumps({"published": count, "subscribers_seen": len(replies)}), flush=True)
"""


def test_two_routers_in_two_containers_bridge_services_and_every_message_arrives_once(swarm_image, tmp_path):  # noqa: F811
    net = f"vlnavrouters{os.getpid()}"
    peer = tmp_path / "peer"  # mounted at /peer, read by the image's user (uid 1000)
    peer.mkdir()
    peer.chmod(0o755)
    (peer / "peer.py").write_text(PEER)
    names = {k: f"{net}-{k}" for k in ("router-a", "router-b", "sub-b", "sub-a", "pub-a")}
    base = ["docker", "run", "-d", "--network", net, "-v", f"{peer}:/peer:ro", "-e", "VLNAV_RUN=routers"]

    def client(name: str, router: str, *args: str) -> None:
        env = ["-e", "VLNAV_MODE=client", "-e", f"VLNAV_CONNECT=tcp/{names[router]}:7447"]
        sh(
            *base,
            "--name",
            names[name],
            "--hostname",
            names[name],
            *env,
            "--entrypoint",
            "python3",
            swarm_image,
            "/peer/peer.py",
            *args,
        )

    def logs(name: str) -> str:
        done = sh("docker", "logs", names[name], check=False)
        return done.stdout + done.stderr

    sh("docker", "network", "create", net)
    try:
        sh(
            *base,
            "--name",
            names["router-a"],
            "--hostname",
            names["router-a"],
            swarm_image,
            "router",
            "--listen",
            "tcp/0.0.0.0:7447",
            "--run",
            "routers",
        )
        # B dials A from its zenoh config (`connect`), as `vlnav tls config --role router --connect` writes it
        (peer / "router-b.json5").write_text(json.dumps({"connect": {"endpoints": [f"tcp/{names['router-a']}:7447"]}}))
        sh(
            *base,
            "--name",
            names["router-b"],
            "--hostname",
            names["router-b"],
            swarm_image,
            "router",
            "--listen",
            "tcp/0.0.0.0:7447",
            "--zenoh-config",
            "/peer/router-b.json5",
            "--run",
            "routers",
        )
        client("sub-b", "router-b", "sub", str(COUNT), KEY)
        client("sub-a", "router-a", "sub", str(COUNT), KEY)
        deadline = time.monotonic() + 180
        while not all("ready" in logs(n) for n in ("sub-a", "sub-b")):
            assert time.monotonic() < deadline, {n: logs(n)[-2000:] for n in names}
            time.sleep(1)
        client("pub-a", "router-a", "pub", str(COUNT), KEY, "2")
        results = {}
        for name in ("pub-a", "sub-a", "sub-b"):
            code = sh("docker", "wait", names[name], timeout=300).stdout.strip()
            assert code == "0", (name, logs(name)[-3000:])
            results[name] = json.loads([line for line in logs(name).splitlines() if line.startswith("{")][-1])
        assert results["pub-a"] == {"published": COUNT, "subscribers_seen": 2}, results
        for name in ("sub-a", "sub-b"):
            r = results[name]
            assert (r["received"], r["unique"], r["in_order"], r["missing"]) == (COUNT, COUNT, True, []), (name, r)

        print(json.dumps({"messages": COUNT, **{k: v["received"] for k, v in results.items() if k != "pub-a"}}))
    finally:
        for name in names.values():
            sh("docker", "rm", "-f", name, check=False)
        sh("docker", "network", "rm", net, check=False)
