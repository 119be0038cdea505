"""`vlnav foxglove`: subscribes vlnav/<run>/** and serves the view channels live over foxglove-sdk's WebSocket.

The same :class:`vlnav.services.recorder.view.View` as recordings, so a live run and its recording look alike in
the Foxglove app (and one layout, foxglove/layout.json, serves both). A viewer must never slow the run: the
inbox keeps the newest samples and drops the oldest when the view falls behind (counted).
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from vlnav.common import bus, keys
from vlnav.common import node as node_mod
from vlnav.common.errors import UserError
from vlnav.services.recorder.config import LiveConfig
from vlnav.services.recorder.service import pump
from vlnav.services.recorder.view import View

log = logging.getLogger(__name__)


def run(
    cfg: LiveConfig, bus_cfg: bus.BusConfig, stop: threading.Event, ready: threading.Event | None = None
) -> dict[str, Any]:
    """Serve until ``stop``; returns the view's counts and the inbox's drops."""
    import foxglove

    ctx = foxglove.Context()
    try:
        server = foxglove.start_server(name=f"vlnav {cfg.run}", host=cfg.host, port=cfg.port, context=ctx)
    except RuntimeError as exc:  # foxglove raises FoxgloveError (a RuntimeError), e.g. port in use
        raise UserError(f"cannot serve Foxglove WebSocket on {cfg.host}:{cfg.port}: {exc}") from None
    log.info("Foxglove WebSocket server for run %s on ws://%s:%d", cfg.run, cfg.host, server.port)
    view = View(ctx, cfg.run, cfg)
    inbox: bus.Inbox  # bound in the block below, before the node is announced (the info callback reads it)
    try:
        with node_mod.open_node(
            bus_cfg,
            cfg.run,
            "foxglove",
            f"ws{server.port}",
            stop=stop,
            logger=log,
            info=lambda: {**view.counts(), "dropped": inbox.dropped, "port": server.port},
        ) as node:
            inbox = node.inbox(keys.everything(cfg.run), maxsize=cfg.inbox_size, overflow="drop_oldest")
            node.announce()
            if ready is not None:
                ready.set()
            pump(
                inbox,
                stop,
                view.handle,
                every_s=10.0,
                report=lambda: log.info(
                    "live view: %d samples shown, %d dropped", sum(view.received.values()), inbox.dropped
                ),
            )
    finally:
        server.stop()
    result = {**view.counts(), "dropped": inbox.dropped}
    log.info("live view stopped: %s", result)
    return result
