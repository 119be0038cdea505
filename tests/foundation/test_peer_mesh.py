"""A peer's first query after open reaches the other peers of its router, not only the router: a peer's
liveliness get is answered by the peers it is linked to, so open_session waits for gossip's links to settle.
The duplicate-id refusal (test_identity.py) rests on this."""

from __future__ import annotations

import subprocess
import sys

from common import bus

HOLDER = """
import sys
from common import bus
cfg = bus.BusConfig(connect=(sys.argv[1],))
with bus.open_session(cfg) as s:
    token = s.liveliness().declare_token("vlnav/mesh/alive/holder")
    print("ready", flush=True)
    sys.stdin.read()
"""


def test_a_fresh_peer_sees_another_peers_token_at_once(endpoint: str) -> None:
    with bus.open_session(bus.BusConfig(mode="router", listen=(endpoint,))):
        holder = subprocess.Popen(
            [sys.executable, "-c", HOLDER, endpoint], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        try:
            assert holder.stdout is not None and holder.stdout.readline().strip() == "ready"
            misses = 0
            for _ in range(10):
                with bus.open_session(bus.BusConfig(connect=(endpoint,))) as s:
                    replies = [r for r in s.liveliness().get("vlnav/mesh/alive/*", timeout=2.0) if r.ok is not None]
                    misses += not replies
            assert misses == 0, f"{misses} of 10 fresh peers saw no token of the other peer"
        finally:
            holder.communicate("", timeout=30)
