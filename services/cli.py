"""The `vlnav` command: one typer app, one subcommand per service plus whole-system commands.

Each package declares its commands in a ``commands.py`` as a ``COMMANDS`` tuple of ``common.cli.Command``s (a
config class and a body each), so this file only wires them together. A start registers none of them: the
root group lists every command from the index (services/cli_index.py: names and help, built once per source
tree and cached) and builds only the one that runs, so that its module, and whatever torch, transformers or
mujoco that module needs, is all a start imports; `vlnav --help` and `vlnav status` import neither
(tests/foundation/test_cli_start.py, `vlnav bench start`).
"""

from __future__ import annotations

import faulthandler
import functools
import importlib
import logging
import os
import signal
import sys
from collections.abc import Iterator, MutableMapping
from typing import Annotated, Any

import typer

from vlnav.common import __version__
from vlnav.common.cli import Command, HelpGroup, build_command, register
from vlnav.services import cli_index
from vlnav.services.registry import BENCH_MODULE, COMMAND_MODULES

log = logging.getLogger(__name__)

APP_HELP = (
    "Frozen vision-language embeddings driving a MuJoCo robot: services on a zenoh bus, MCAP recording, "
    "behaviour cloning and evaluation. Start with `vlnav pipeline` (the whole experiment on this machine)."
)

GROUP_HELP: dict[str, str | None] = {
    "bench": "Benchmarks, each against a baseline measured in the same run. `vlnav bench` alone runs them all.",
    "expert": "The privileged expert: PPO on state, an analytic pursuit expert, the expert actor.",
    "learner": "Behaviour cloning: offline from recordings (train) or online from the bus (serve).",
    "tls": "TLS and passwords for a cluster: a throw-away CA, zenoh configs, credentials (docs/deployment.md).",
    "probe": "Probes of what an encoder's embeddings hold (the paper's Table 1).",
    "export": "Recordings as data sets other tools read (npz for learner train).",
    "k8s": "The cluster on Kubernetes: manifests from the stack description (docs/deployment.md).",
    "swarm": "The cluster on Docker Swarm: a stack file from the stack description (docs/deployment.md).",
    # `vlnav encoder` runs the service (the group's callback, with all its options); `vlnav encoder pretrain` is
    # a subcommand.
    "encoder": None,
}
"""The command groups and their help; `bench` and `encoder` run something when called alone (their callbacks),
the others show their help."""


def _version(value: bool) -> None:
    if value:
        typer.echo(f"vlnav {__version__}")
        raise typer.Exit()


def _root(
    # A plain bool flag: typer coerces every other value through pydantic, whose import (60 ms) every
    # `vlnav <command>` would pay here, at the root, before its command even parses.
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """vlnav: how far can frozen vision-language embeddings drive a robot?"""


def _root_app(cls: type[HelpGroup]) -> typer.Typer:
    root = typer.Typer(
        name="vlnav",
        help=APP_HELP,
        no_args_is_help=True,
        pretty_exceptions_enable=False,
        add_completion=False,
        cls=cls,
    )
    root.callback()(_root)
    return root


def _group_app(name: str, cls: type[HelpGroup]) -> typer.Typer:
    """A fresh Typer for group ``name``: bench runs its suite when called alone (its callback), encoder its
    service (added by :func:`_install`), the others show their help."""
    if name == "bench":
        from vlnav.services.bench.commands import install_suite

        group = typer.Typer(help=GROUP_HELP[name], invoke_without_command=True, cls=cls)
        install_suite(group)  # `vlnav bench` alone: the suite, options from its config
        return group
    if name == "encoder":
        return typer.Typer(cls=cls)
    return typer.Typer(help=GROUP_HELP[name], no_args_is_help=True, cls=cls)


def _as_group_callback(group: typer.Typer, cmd: Command) -> None:
    """Make ``cmd`` the callback of ``group``: `vlnav <group>` alone runs it, `vlnav <group> <sub>` the sub."""
    run = build_command(typer.Typer(), cmd)  # built on a scratch app, for its options

    @functools.wraps(run)  # the same options (typer reads the signature through __wrapped__)
    def callback(ctx: typer.Context, **kwargs: Any) -> None:
        if ctx.invoked_subcommand is None:
            run(ctx, **kwargs)

    group.callback(invoke_without_command=True, help=cmd.help)(callback)


def _install(app: typer.Typer, groups: dict[str, typer.Typer], cmd: Command) -> None:
    """Where a command goes (one rule for the full registration and for a start): a top-level command named
    like a group is that group's callback, any other command goes on the app or its group."""
    if cmd.group is None and cmd.name in groups and cmd.name != "bench":
        _as_group_callback(groups[cmd.name], cmd)
    else:
        register(app, cmd, groups)


def full_app() -> tuple[typer.Typer, dict[tuple[str, ...], str]]:
    """Every command registered at once, as a start did before the index; and the module declaring each
    command path (a group's path: the module of its callback). The index is read from it (and tests compare
    it with what a start builds)."""
    root = _root_app(HelpGroup)
    groups = {name: _group_app(name, HelpGroup) for name in GROUP_HELP}
    root.add_typer(groups["bench"], name="bench")  # first of the groups, as it always was
    modules: dict[tuple[str, ...], str] = {("bench",): BENCH_MODULE}
    for module_name in COMMAND_MODULES:
        for cmd in importlib.import_module(module_name).COMMANDS:
            _install(root, groups, cmd)
            modules[(cmd.group, cmd.name) if cmd.group else (cmd.name,)] = module_name
    for name, group in groups.items():
        if name != "bench" and (group.registered_commands or group.registered_callback):
            root.add_typer(group, name=name)
    return root, modules


def _full_click() -> tuple[Any, dict[tuple[str, ...], str]]:
    root, modules = full_app()
    return typer.main.get_command(root), modules


@functools.cache
def index() -> cli_index.Index:
    return cli_index.load(_full_click)


def _find(module_name: str, group: str | None, name: str) -> Command:
    for cmd in importlib.import_module(module_name).COMMANDS:
        if cmd.group == group and cmd.name == name:
            return cmd
    raise LookupError(f"{module_name} declares no command {' '.join(filter(None, (group, name)))}")


class _Listed(typer.core.TyperCommand):
    """A command as the index lists it: what a group's --help shows, built for real only when it runs."""

    def __init__(self, entry: dict[str, Any]) -> None:
        super().__init__(
            entry["name"],
            help=entry["help"],
            short_help=entry["short_help"],
            hidden=entry["hidden"],
            deprecated=entry["deprecated"],
            rich_help_panel=entry["panel"],
        )


class _Commands(MutableMapping[str, Any]):
    """A lazy group's ``commands``: every name of the index, each command built the first time it is looked up
    (by resolving it, or by code that reads ``group.commands[name]`` as of any typer group)."""

    def __init__(self, group: LazyGroup, built: MutableMapping[str, Any]) -> None:
        self.group, self.built = group, dict(built)

    def _entries(self) -> dict[str, dict[str, Any]]:
        return {e["name"]: e for e in index().get(self.group.path, [])}

    def listed(self, name: str) -> Any:
        """What a listing shows of ``name`` without building it: the built command, else its index entry."""
        if name in self.built:
            return self.built[name]
        entry = self._entries().get(name)
        return _Listed(entry) if entry is not None else None

    def __getitem__(self, name: str) -> Any:
        if name not in self.built:
            entry = self._entries().get(name)
            if entry is None:
                raise KeyError(name)
            self.built[name] = self.group.build(entry)
        return self.built[name]

    def __setitem__(self, name: str, command: Any) -> None:
        self.built[name] = command

    def __delitem__(self, name: str) -> None:
        del self.built[name]

    def __iter__(self) -> Iterator[str]:
        return iter([*self.built, *(n for n in self._entries() if n not in self.built)])

    def __len__(self) -> int:
        return len(list(iter(self)))

    def __contains__(self, name: object) -> bool:
        return name in self.built or name in self._entries()


class LazyGroup(HelpGroup):
    """A group whose subcommands come from the index and are built when used (one per start)."""

    path: str = cli_index.ROOT
    """Which group of the index this is ("" for the root)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.commands = _Commands(self, self.commands)

    def list_commands(self, ctx: Any) -> list[str]:
        return list(self.commands)  # the names alone: typer's own reads the items, which builds each command

    def get_command(self, ctx: Any, cmd_name: str) -> Any:
        # A listing (--help) reads what the index says; resolving the command to run builds it (below).
        return self.commands.listed(cmd_name)  # type: ignore[attr-defined]

    def resolve_command(self, ctx: Any, args: list[str]) -> tuple[str | None, Any, list[str]]:
        name, command, rest = super().resolve_command(ctx, args)
        if isinstance(command, _Listed) and name is not None:
            command = self.commands[name]
        return name, command, rest

    def build(self, entry: dict[str, Any]) -> Any:
        """The real click command of an index entry, built on a scratch app as the full registration would."""
        holder = typer.Typer()
        name, module_name = entry["name"], entry["module"]
        if entry["kind"] == "group":
            group = _group_app(name, lazy_group(name))
            if module_name is not None and name != "bench":
                _install(holder, {name: group}, _find(module_name, None, name))
            holder.add_typer(group, name=name)
        else:
            build_command(holder, _find(module_name, self.path or None, name))
        return typer.main.get_group(holder).commands[name]


@functools.cache
def lazy_group(path: str) -> type[LazyGroup]:
    """The LazyGroup class of one group of the index (typer makes the instance; the class says which)."""
    return type(f"LazyGroup_{path or 'root'}", (LazyGroup,), {"path": path})


app = _root_app(lazy_group(cli_index.ROOT))


PARENT_ENV = "VLNAV_PARENT_PID"
"""Set by a launcher for its children: a child started so ends when that process ends, however it ends."""


def die_with_parent() -> None:
    """If a launcher started this process, ask Linux for SIGTERM when the launcher dies (PR_SET_PDEATHSIG),
    so that a killed pipeline or test leaves no service running behind it."""
    parent = os.environ.get(PARENT_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    pr_set_pdeathsig = 1
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)
    except OSError:
        return
    if str(os.getppid()) != parent:  # the launcher died before the request took effect
        os.kill(os.getpid(), signal.SIGTERM)


def main() -> None:
    die_with_parent()
    # A launcher that is about to SIGKILL a child that ignored SIGTERM sends SIGUSR1 first: every thread's
    # Python stack goes to the child's log, which says what held it (services/stack/launcher.py).
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    app()
