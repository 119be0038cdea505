"""`vlnav status`: the live services of one run (or all runs), from liveliness tokens and info queries."""

from __future__ import annotations

import json
from typing import Any

import zenoh

from common import bus


def collect(session: zenoh.Session, run: str = "*", timeout_s: float = 1.0) -> list[dict[str, Any]]:
    """One row per live token; identity and counters joined from the service's info reply when it answers."""
    infos = {(i.get("run"), i.get("service"), i.get("id")): i for i in bus.query_info(session, run, timeout_s)}
    rows = []
    for r, service, ident in bus.alive(session, run, "*", timeout_s):
        row = {"run": r, "service": service, "id": ident}
        row.update(infos.get((r, service, ident), {}))
        rows.append(row)
    return rows


def render(rows: list[dict[str, Any]], as_json: bool) -> str:
    if as_json:
        return json.dumps(rows, indent=2, default=str)
    if not rows:
        return "no live vlnav services found (is the bus reachable? see --connect)"
    headers = ("run", "service", "id", "host", "pid", "started", "version")
    table = [headers] + [tuple(str(row.get(h, "?")) for h in headers) for row in rows]
    widths = [max(len(line[i]) for line in table) for i in range(len(headers))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(line, widths, strict=False)) for line in table]
    for row in rows:
        stats = row.get("stats")
        if stats:
            lines.append(f"  {row['service']}/{row['id']}: " + json.dumps(stats, default=str)[:400])
    return "\n".join(lines)
