"""Which replica of its compose service this container is (0-based), from Docker's embedded DNS.

`docker compose up --scale sim=4` starts four identical containers; each sim worker still needs its own
``--worker-index``. Compose names replicas ``<project>-<service>-<n>`` (v2) or ``<project>_<service>_<n>`` (v1)
and Docker's DNS server (127.0.0.11) answers a reverse lookup of a container's address with that name, so
the container can learn ``n`` without access to the Docker socket. /etc/hosts would answer with the
container id, which is why the query goes to the DNS server directly.

    python3 replica.py            # prints n-1, or exits 1 with the reason on stderr
"""

from __future__ import annotations

import re
import socket
import struct
import sys

DOCKER_DNS = ("127.0.0.11", 53)


def own_addresses() -> list[str]:
    """IPv4 addresses of this container (the interface that routes to the DNS server first)."""
    out = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect(("10.255.255.255", 1))  # no packet is sent: this only picks the outgoing interface
        out.append(s.getsockname()[0])
    try:
        for info in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET):
            if info[4][0] not in out:
                out.append(info[4][0])
    except socket.gaierror:
        pass
    return [a for a in out if not a.startswith("127.")]


def ptr_query(address: str, server: tuple[str, int] = DOCKER_DNS, timeout_s: float = 2.0) -> list[str]:
    """Names a DNS server returns for the PTR record of ``address`` (a minimal RFC 1035 query)."""
    qname = ".".join(reversed(address.split("."))) + ".in-addr.arpa"
    ident = 0x5EED
    header = struct.pack(">HHHHHH", ident, 0x0100, 1, 0, 0, 0)  # recursion desired, one question
    question = b"".join(bytes([len(p)]) + p.encode() for p in qname.split(".")) + b"\0" + struct.pack(">HH", 12, 1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout_s)
        s.sendto(header + question, server)
        reply, _ = s.recvfrom(4096)
    rid, _flags, qd, an, _ns, _ar = struct.unpack(">HHHHHH", reply[:12])
    if rid != ident:
        raise OSError("DNS reply id does not match the query")
    pos = 12
    for _ in range(qd):
        pos = _skip_name(reply, pos) + 4
    names = []
    for _ in range(an):
        pos = _skip_name(reply, pos)
        rtype, _cls, _ttl, rdlen = struct.unpack(">HHIH", reply[pos : pos + 10])
        pos += 10
        if rtype == 12:
            names.append(_read_name(reply, pos))
        pos += rdlen
    return names


def _skip_name(msg: bytes, pos: int) -> int:
    while True:
        n = msg[pos]
        if n == 0:
            return pos + 1
        if n & 0xC0 == 0xC0:
            return pos + 2
        pos += n + 1


def _read_name(msg: bytes, pos: int) -> str:
    parts = []
    for _ in range(128):  # bounded: a malformed reply must not loop forever
        n = msg[pos]
        if n == 0:
            break
        if n & 0xC0 == 0xC0:
            pos = ((n & 0x3F) << 8) | msg[pos + 1]
            continue
        parts.append(msg[pos + 1 : pos + 1 + n].decode("ascii", "replace"))
        pos += n + 1
    return ".".join(parts)


REPLICA = re.compile(r"[-_](\d+)$")


def replica_number(names: list[str]) -> int | None:
    """The ``n`` of ``<project>-<service>-<n>[.<network>]`` among ``names`` (1-based, as compose counts)."""
    for name in names:
        m = REPLICA.search(name.split(".", 1)[0])
        if m:
            return int(m.group(1))
    return None


def main() -> int:
    tried = []
    for address in own_addresses():
        try:
            names = ptr_query(address)
        except OSError as exc:
            tried.append(f"{address}: {exc}")
            continue
        n = replica_number(names)
        if n is not None:
            print(n - 1)
            return 0
        tried.append(f"{address}: {names or 'no PTR record'}")
    print("cannot tell the compose replica number (" + "; ".join(tried or ["no address"]) + ")", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
