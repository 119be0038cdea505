"""`vlnav record`, `vlnav replay` and `vlnav foxglove`: options from their configs (services/recorder/config.py)."""

from __future__ import annotations

import json

import typer

from vlnav.common.cli import Command, Invocation
from vlnav.services.recorder.config import LiveConfig, RecorderConfig, ReplayConfig


def record(cfg: RecorderConfig, inv: Invocation) -> None:
    """Record every topic of a run into MCAP files that Foxglove opens and the dataset reader trains from."""
    from vlnav.services.recorder import service

    assert inv.bus is not None
    result = service.run(cfg, inv.bus, inv.stop)
    typer.echo(json.dumps({"files": result["files"], "received": result["received"]}, indent=1))


def replay(cfg: ReplayConfig, inv: Invocation) -> None:
    """Publish recorded observation batches back onto the bus, byte for byte."""
    from vlnav.services.recorder import replay as replay_mod

    assert inv.bus is not None
    typer.echo(json.dumps(replay_mod.run(cfg, inv.bus, inv.stop), indent=1))


def foxglove(cfg: LiveConfig, inv: Invocation) -> None:
    """Serve a live run to the Foxglove app (Open connection -> Foxglove WebSocket -> ws://HOST:PORT)."""
    from vlnav.services.recorder import foxglove_live

    assert inv.bus is not None
    foxglove_live.run(cfg, inv.bus, inv.stop)


COMMANDS = (
    Command("record", RecorderConfig, record, help=record.__doc__, service="recorder"),
    Command("replay", ReplayConfig, replay, help=replay.__doc__),
    Command("foxglove", LiveConfig, foxglove, help=foxglove.__doc__),
)
