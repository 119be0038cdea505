"""`vlnav router`: a zenoh session in router mode (no zenohd binary exists on PyPI), for clusters.

Clients connect to it by name; it forwards between them and declares its own liveliness so that
`vlnav status` shows it.
"""

from __future__ import annotations

import logging
import threading

from common import bus

log = logging.getLogger(__name__)


def run(cfg: bus.BusConfig, stop: threading.Event, run_name: str = "cluster", ident: str = "0") -> None:
    with bus.open_session(cfg) as session, bus.Presence(session, run_name, "router", ident):
        log.info("router up: listening on %s", ", ".join(cfg.listen) or "(zenoh defaults)")
        stop.wait()
        log.info("router stopping")
