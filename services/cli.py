"""The `vlnav` command: one typer app, one subcommand per service plus whole-system commands.

Each package declares its commands in a ``commands.py`` as a ``COMMANDS`` tuple of ``common.cli.Command``s (a
config class and a body each), so this file only wires them together. Heavy imports (torch, transformers, mujoco) happen inside
the commands, which keeps `vlnav --help` and `vlnav status` fast.
"""

from __future__ import annotations

import importlib
import logging
from typing import Annotated

import typer

from common import __version__
from common.cli import register
from services.bench.commands import install_suite as install_bench_suite
from services.stack.description import command_modules

log = logging.getLogger(__name__)

COMMAND_MODULES = ("services.commands", *command_modules(), "services.bench.commands")
"""Every module with a COMMANDS tuple: the top-level tools, each package's ``commands``/``*_commands`` (found
the same way the stack description finds them), the benchmarks."""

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
install_bench_suite(bench_app)  # `vlnav bench` alone: the suite, options from its config


def _version(value: bool) -> None:
    if value:
        typer.echo(f"vlnav {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool | None, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = None,
) -> None:
    """vlnav: how far can frozen vision-language embeddings drive a robot?"""


GROUPS: dict[str, typer.Typer] = {
    "bench": bench_app,
    "expert": typer.Typer(
        help="The privileged expert: PPO on state, an analytic pursuit expert, the expert actor.", no_args_is_help=True
    ),
    "learner": typer.Typer(
        help="Behaviour cloning: offline from recordings (train) or online from the bus (serve).", no_args_is_help=True
    ),
    "tls": typer.Typer(
        help="TLS and passwords for a cluster: a throw-away CA, zenoh configs, credentials (docs/deployment.md).",
        no_args_is_help=True,
    ),
    "probe": typer.Typer(
        help="Probes of what an encoder's embeddings hold (the paper's Table 1).", no_args_is_help=True
    ),
    "export": typer.Typer(
        help="Recordings as data sets other tools read (npz for learner train).", no_args_is_help=True
    ),
}


def _register_all() -> None:
    for name in COMMAND_MODULES:
        for cmd in importlib.import_module(name).COMMANDS:
            register(app, cmd, GROUPS)
    for name, group in GROUPS.items():
        if name != "bench" and group.registered_commands:  # bench was added above, before its commands
            app.add_typer(group, name=name)


_register_all()


def main() -> None:
    app()
