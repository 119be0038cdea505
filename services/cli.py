"""The `vlnav` command: one typer app, one subcommand per service plus whole-system commands.

Each service package owns its commands in ``services/<name>/commands.py`` (a ``register(app, bench)``
function), so this file only wires them together. Heavy imports (torch, transformers, mujoco) happen inside
the commands, which keeps `vlnav --help` and `vlnav status` fast.
"""

from __future__ import annotations

import importlib
import logging
from typing import Annotated, Optional

import typer

from common import __version__, bus
from common.cli import register
from common.cli import (Connect, Listen, LogLevel, Mode, Multicast, ZenohConfig, bus_config, fail,
                        setup_logging)

log = logging.getLogger(__name__)

COMMAND_MODULES = (
    "services.sim.commands",
    "services.expert.commands",
    "services.encoder.commands",
    "services.recorder.commands",
    "services.learner.commands",
    "services.evaluator.commands",
    "services.stack.commands",
    "services.bench.commands",
)

app = typer.Typer(
    name="vlnav",
    help="Frozen vision-language embeddings driving a MuJoCo robot: services on a zenoh bus, MCAP recording, "
         "behaviour cloning and evaluation. Start with `vlnav pipeline` (the whole experiment on this machine).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
bench_app = typer.Typer(
    help="Benchmarks, each against a baseline measured in the same run. `vlnav bench` alone runs them all.",
    invoke_without_command=True,
)
app.add_typer(bench_app, name="bench")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"vlnav {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[Optional[bool], typer.Option("--version", callback=_version, is_eager=True,
                                                    help="Print the version and exit.")] = None,
) -> None:
    """vlnav: how far can frozen vision-language embeddings drive a robot?"""


@app.command()
def status(
    run: Annotated[str, typer.Option("--run", help="Run to list; * for every run.", envvar="VLNAV_RUN")] = "*",
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
    timeout_s: Annotated[float, typer.Option("--timeout-s", help="How long to wait for answers.")] = 1.0,
    mode: Mode = None, listen: Listen = None, connect: Connect = None, zenoh_config: ZenohConfig = None,
    multicast: Multicast = None, log_level: LogLevel = "warning",
) -> None:
    """List the live services of a run (liveliness tokens, joined with each service's identity and counters)."""
    from services import status as status_mod

    setup_logging("status", log_level)
    cfg = bus_config(mode, listen, connect, zenoh_config, multicast)
    try:
        with bus.open_session(cfg) as session:
            rows = status_mod.collect(session, run, timeout_s)
    except ConnectionError as exc:
        raise fail(str(exc)) from None
    typer.echo(status_mod.render(rows, as_json))


@app.command()
def router(
    listen: Annotated[Optional[list[str]], typer.Option("--listen", help="Endpoint to listen on (repeatable).")] = None,
    run: Annotated[str, typer.Option("--run", help="Run name under which the router announces itself.",
                                     envvar="VLNAV_RUN")] = "cluster",
    zenoh_config: ZenohConfig = None, log_level: LogLevel = "info",
) -> None:
    """Run a zenoh router (a Python session in router mode) that clients of a cluster connect to."""
    from services import router as router_mod

    setup_logging("router", log_level)
    endpoints = tuple(listen or ("tcp/0.0.0.0:7447",))
    try:
        cfg = bus.BusConfig.from_env(mode="router", listen=endpoints, connect=(), config_file=zenoh_config)
        cfg = bus.BusConfig(**{**cfg.__dict__, "mode": "router", "connect": ()})
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    stop = bus.install_signal_handlers()
    try:
        router_mod.run(cfg, stop, run_name=run)
    except ConnectionError as exc:
        raise fail(str(exc)) from None


GROUPS: dict[str, typer.Typer] = {
    "bench": bench_app,
    "expert": typer.Typer(help="The privileged expert: PPO on state, an analytic pursuit expert, the expert actor.",
                          no_args_is_help=True),
    "learner": typer.Typer(help="Behaviour cloning: offline from recordings (train) or online from the bus (serve).",
                           no_args_is_help=True),
    "probe": typer.Typer(help="Probes of what an encoder's embeddings hold (the paper's Table 1).",
                         no_args_is_help=True),
}


def _register_all() -> None:
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # not written yet (during the move to COMMANDS)
                continue
            raise
        if hasattr(module, "COMMANDS"):
            for cmd in module.COMMANDS:
                register(app, cmd, GROUPS)
        else:
            module.register(app, bench_app)
    for name, group in GROUPS.items():
        if name != "bench" and group.registered_commands:  # bench was added above, before its commands
            app.add_typer(group, name=name)


_register_all()


def main() -> None:
    app()
