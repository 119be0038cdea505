"""`vlnav swarm stack`: a Docker Swarm stack file of the cluster, from the stack description (services/deploy/swarm.py)."""

from __future__ import annotations

import typer

from vlnav.common.cli import Command, Invocation
from vlnav.services.deploy.swarm import SwarmConfig


def stack(cfg: SwarmConfig, inv: Invocation) -> None:
    """Write the stack file (and its configs beside it), then say how to deploy it."""
    from vlnav.services.deploy.swarm import config_dir, write

    path = write(cfg)
    typer.echo(f"wrote {path} and {config_dir(path)}/: docker stack deploy -c {path} vlnav")


COMMANDS = (Command("stack", SwarmConfig, stack, group="swarm", bus=False, log_level="warning", service="swarm"),)
