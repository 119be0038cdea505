"""Pieces every `vlnav` command shares: the bus options, logging set-up, and running a service until stopped."""

from __future__ import annotations

import logging
import os
import sys
from typing import Annotated, Optional

import typer

from common.bus import BusConfig

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
"""Where services look for the bus when nothing is configured: a `vlnav router` on this host."""

# --- bus options, repeated in every service command (typer has no shared option groups) -----------------

Mode = Annotated[Optional[str], typer.Option("--mode", help="Zenoh mode: peer | client | router. Env VLNAV_MODE.", rich_help_panel="Bus")]
Listen = Annotated[Optional[list[str]], typer.Option("--listen", help="Endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447. Env VLNAV_LISTEN.", rich_help_panel="Bus")]
Connect = Annotated[Optional[list[str]], typer.Option("--connect", help=f"Endpoint to connect to (repeatable). Env VLNAV_CONNECT. Default {DEFAULT_CONNECT} when neither listen nor connect is set.", rich_help_panel="Bus")]
ZenohConfig = Annotated[Optional[str], typer.Option("--zenoh-config", help="JSON5 zenoh config file applied first (TLS, auth). Env VLNAV_ZENOH_CONFIG.", rich_help_panel="Bus")]
Multicast = Annotated[Optional[bool], typer.Option("--multicast/--no-multicast", help="Multicast scouting (off by default). Env VLNAV_MULTICAST.", rich_help_panel="Bus")]
Run = Annotated[str, typer.Option("--run", help="Run name: every key of a run starts with vlnav/<run>/. Env VLNAV_RUN.", envvar="VLNAV_RUN")]
LogLevel = Annotated[str, typer.Option("--log-level", help="debug | info | warning | error", envvar="VLNAV_LOG_LEVEL")]


def bus_config(mode: str | None, listen: list[str] | None, connect: list[str] | None,
               zenoh_config: str | None, multicast: bool | None) -> BusConfig:
    """BusConfig from CLI options over the environment; exits with a clear message on bad settings."""
    try:
        cfg = BusConfig.from_env(mode=mode, listen=tuple(listen or ()), connect=tuple(connect or ()),
                                 config_file=zenoh_config, multicast=multicast)
        if not cfg.listen and not cfg.connect and not cfg.multicast and not cfg.config_file and cfg.mode != "router":
            cfg = BusConfig.from_env(mode=mode, connect=(DEFAULT_CONNECT,), config_file=zenoh_config, multicast=multicast)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    return cfg


QUIET_LOGGERS = ("zenoh", "foxglove", "transformers", "urllib3", "matplotlib", "PIL", "httpx", "filelock")


def setup_logging(service: str, level: str = "info") -> None:
    """One format for every process: time, service, pid, level, logger. Quiet noisy libraries by name."""
    numeric = getattr(logging, level.upper(), None)
    if not isinstance(numeric, int):
        raise typer.BadParameter(f"--log-level must be debug|info|warning|error, got {level!r}")
    logging.basicConfig(
        level=numeric, stream=sys.stderr, force=True,
        format=f"%(asctime)s {service}[{os.getpid()}] %(levelname)s %(name)s: %(message)s",
    )
    for name in QUIET_LOGGERS:
        logging.getLogger(name).setLevel(max(numeric, logging.WARNING))


def fail(message: str, code: int = 2) -> "typer.Exit":
    """Print a clear error for the user and return the Exit to raise."""
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    return typer.Exit(code)
