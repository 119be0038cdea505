"""`vlnav sim` (a sim worker), `vlnav scripted-actor` and `vlnav sim-render`: options from their configs."""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer

from vlnav.common.cli import Command, Invocation
from vlnav.services.sim.config import SimConfig, SnapshotConfig
from vlnav.services.sim.scripted_actor import ActorConfig

ShowProfile = Annotated[
    bool, typer.Option("--show-profile", help="Print the task (profile + overrides) as JSON and exit.")
]


def sim(cfg: SimConfig, inv: Invocation) -> int:
    """Run a sim worker: step N envs, publish one observation batch per step, apply the driver's actions."""
    if inv.extra["show_profile"]:
        typer.echo(json.dumps(cfg.task().to_dict(), indent=2))
        return 0
    from vlnav.services.sim import service

    assert inv.bus is not None
    stats = service.run(cfg, inv.bus, inv.stop)
    return service.STOPPED_EARLY_STATUS if stats["stopped_early"] else 0


def scripted_actor(cfg: ActorConfig, inv: Invocation) -> Any:
    from vlnav.services.sim.scripted_actor import run_actor

    assert inv.bus is not None
    return run_actor(cfg, inv.bus, inv.stop)


def sim_render(cfg: SnapshotConfig, inv: Invocation) -> None:
    from vlnav.services.sim import snapshot

    for path in snapshot.write(cfg.out, cfg.profile, cfg.seed, cfg.episode, cfg.steps, cfg.top_px):
        typer.echo(str(path))


COMMANDS = (
    Command("sim", SimConfig, sim, help=sim.__doc__, extra=(("show_profile", ShowProfile),)),
    Command("scripted-actor", ActorConfig, scripted_actor),
    Command("sim-render", SnapshotConfig, sim_render, bus=False),
)
