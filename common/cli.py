"""The config is the CLI: a frozen dataclass states a command's parameters once (vlnav.common.config reads its
fields and values), and this module derives the typer options (names, help, defaults, repeatable lists,
choices), builds and validates the config, and runs the command with one error policy (``common.errors``).

A field's help is its attribute docstring; ``opt(...)`` in a field's metadata adds what a name alone cannot
say (another flag spelling, an alias, a parser from CLI text). Every command also takes ``--config FILE``
(JSON or TOML of field values, below the options given) and ``--print-config`` (the resolved config as JSON),
and a service command the bus options. ``save_config``/``load_config`` (vlnav.common.config) write and read
the same JSON, which is how the launcher starts a child: ``vlnav sim --config RUN_DIR/configs/sim0.json``.
"""

from __future__ import annotations

import dataclasses
import enum
import inspect
import json
import logging
import os
import sys
import threading
import typing
from collections.abc import Callable
from typing import TYPE_CHECKING, Annotated, Any

import typer
from typer.core import TyperCommand, TyperGroup

from vlnav.common.config import (
    CliOption,
    _moved_into_sections,
    _strip_optional,
    build,
    cli_options,
    field_docs,
    field_opt,
    read_values,
    to_dict,
)
from vlnav.common.errors import UserError, VlnavError

if TYPE_CHECKING:  # imported where used: `vlnav --help` needs neither zenoh nor the bus (services/cli_index.py)
    from vlnav.common.bus import BusConfig

log = logging.getLogger(__name__)

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
"""Where services look for the bus when nothing is configured: a `vlnav router` on this host."""

# --- typer parameters from fields -------------------------------------------------------------------------


def _cli_type(f: dataclasses.Field[Any], tp: Any) -> tuple[Any, bool]:
    """(type typer sees, whether the CLI list must become a tuple)."""
    meta = field_opt(f)
    tp, _ = _strip_optional(tp)
    if meta.parse is not None:
        return meta.cli_type or (list[str] if typing.get_origin(tp) is tuple else str), False
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return list.__class_getitem__(args[0]), True
        return tp, False
    return tp, False


def _cli_default(o: CliOption) -> Any:
    """The option's default as typer shows and parses it (MISSING for a required field)."""
    default = o.default
    if default is dataclasses.MISSING:
        return dataclasses.MISSING
    if o.meta.parse is not None or default is None:
        return None
    if isinstance(default, tuple):
        args = typing.get_args(_strip_optional(o.hint)[0])
        if len(args) == 2 and args[1] is Ellipsis:
            return list(default) or None
        return default
    if isinstance(default, enum.Enum):
        return default.value
    return default


def _parameter(o: CliOption, panel: str | None) -> inspect.Parameter:
    meta, hint = o.meta, o.hint
    help_text = (meta.help or field_docs(o.owner).get(o.field.name, "")).replace("``", "")
    if meta.choices:  # checked in config_from_options: this typer has no choice type for plain text
        help_text = f"{help_text} One of: {' | '.join(meta.choices)}."
    default = _cli_default(o)
    # A field without a default is required by the config, not by typer: a --config file may give it, and
    # config_from_options names what is still missing.
    required = default is dataclasses.MISSING
    if required:
        help_text, default = f"{help_text} (required)", None
    cli_tp, _ = _cli_type(o.field, hint)
    if meta.positional:
        info: Any = typer.Argument(help=help_text, metavar=o.field.name.upper(), show_default=False)
    else:
        base, _ = _strip_optional(hint)
        names = [o.flag, *o.aliases]
        if base is bool and meta.parse is None:
            # A section's old spellings keep their --no- form; a plain field's aliases are as declared.
            old = [f"{a}/--no-{a[2:]}" for a in o.aliases] if o.section else list(o.aliases)
            names = [f"{o.flag}/--no-{o.flag[2:]}", *old]
        envvar = meta.envvar or ("VLNAV_RUN" if o.name == "run" else None)
        section_panel = f"{o.section.capitalize()} (--{o.section}.*)" if o.section else None
        info = typer.Option(
            *names,
            envvar=envvar,
            rich_help_panel=panel or section_panel,
            help=help_text,
            show_default=default not in (None, "", [], ()),
        )
    annotation = Annotated[cli_tp if default is not None else cli_tp | None, info]  # type: ignore[valid-type]
    return inspect.Parameter(o.name, inspect.Parameter.KEYWORD_ONLY, annotation=annotation, default=default)


def config_parameters(cls: type, panel: str | None = None) -> list[inspect.Parameter]:
    return [_parameter(o, panel) for o in cli_options(cls)]


def config_from_options(cls: type, options: dict[str, Any], config_file: str | None = None) -> Any:
    """The config from a file's values, then the options the user gave (absent or None = not given); a
    section's options go over the file's values of that section, field by field."""
    values = _moved_into_sections(cls, read_values(config_file) if config_file else {})
    known = {o.name: o for o in cli_options(cls)}
    for name, value in options.items():
        o = known.get(name)
        if value is None or o is None:
            continue
        meta = o.meta
        if meta.choices and value not in meta.choices:
            raise UserError(f"{o.flag} must be one of {' | '.join(meta.choices)}, got {value!r}")
        if meta.parse is not None:
            try:
                value = meta.parse(value)
            except ValueError as exc:
                raise UserError(f"{o.flag}: {exc}") from None
        if o.section is None:
            values[name] = value
        else:
            part = values.get(o.section)
            values[o.section] = {**(part if isinstance(part, dict) else {}), o.field.name: value}
    missing = [
        o for o in known.values() if o.section is None and o.name not in values and o.default is dataclasses.MISSING
    ]
    if missing:
        names = ", ".join(o.name.upper() if o.meta.positional else o.flag for o in missing)
        raise UserError(f"missing {names} (give it on the command line or in --config)")
    return build(cls, values)


# --- the shared options -----------------------------------------------------------------------------------

BUS_PANEL = "Bus"
Mode = Annotated[
    str | None,
    typer.Option("--mode", help="Zenoh mode: peer | client | router. Env VLNAV_MODE.", rich_help_panel=BUS_PANEL),
]
Listen = Annotated[
    list[str] | None,
    typer.Option(
        "--listen",
        help="Endpoint to listen on (repeatable), e.g. tcp/127.0.0.1:7447. Env VLNAV_LISTEN.",
        rich_help_panel=BUS_PANEL,
    ),
]
Connect = Annotated[
    list[str] | None,
    typer.Option(
        "--connect",
        help=f"Endpoint to connect to (repeatable). Env VLNAV_CONNECT. Default {DEFAULT_CONNECT} when neither listen nor connect is set.",
        rich_help_panel=BUS_PANEL,
    ),
]
ZenohConfig = Annotated[
    str | None,
    typer.Option(
        "--zenoh-config",
        help="JSON5 zenoh config file applied first (TLS, auth). Env VLNAV_ZENOH_CONFIG.",
        rich_help_panel=BUS_PANEL,
    ),
]
Multicast = Annotated[
    bool | None,
    typer.Option(
        "--multicast/--no-multicast",
        help="Multicast scouting (off by default). Env VLNAV_MULTICAST.",
        rich_help_panel=BUS_PANEL,
    ),
]
Run = Annotated[
    str,
    typer.Option(
        "--run", help="Run name: every key of a run starts with vlnav/<run>/. Env VLNAV_RUN.", envvar="VLNAV_RUN"
    ),
]
LogLevel = Annotated[str, typer.Option("--log-level", help="debug | info | warning | error", envvar="VLNAV_LOG_LEVEL")]
ConfigFile = Annotated[
    str | None,
    typer.Option("--config", help="JSON or TOML file of this command's settings; options given here override it."),
]
PrintConfig = Annotated[bool, typer.Option("--print-config", help="Print the resolved settings as JSON and exit.")]
Verbose = Annotated[
    bool, typer.Option("--verbose", help="Debug logging, and the libraries' warnings (hidden otherwise).")
]

_BUS_NAMES = ("mode", "listen", "connect", "zenoh_config", "multicast")
_COMMON_NAMES = ("log_level", "config", "print_config", "verbose")


def bus_config(
    mode: str | None,
    listen: list[str] | None,
    connect: list[str] | None,
    zenoh_config: str | None,
    multicast: bool | None,
) -> BusConfig:
    """BusConfig from CLI options over the environment; a UserError on bad settings."""
    from vlnav.common.bus import BusConfig

    try:
        cfg = BusConfig.from_env(
            mode=mode,
            listen=tuple(listen or ()),
            connect=tuple(connect or ()),
            config_file=zenoh_config,
            multicast=multicast,
        )
        if not cfg.listen and not cfg.connect and not cfg.multicast and not cfg.config_file and cfg.mode != "router":
            cfg = BusConfig.from_env(
                mode=mode, connect=(DEFAULT_CONNECT,), config_file=zenoh_config, multicast=multicast
            )
    except ValueError as exc:
        raise UserError(str(exc)) from None
    return cfg


QUIET_LOGGERS = ("zenoh", "foxglove", "transformers", "urllib3", "matplotlib", "PIL", "httpx", "filelock")
LOG_LEVELS = ("debug", "info", "warning", "error")


class CurrentStderr(logging.StreamHandler):  # type: ignore[type-arg]
    """A handler that writes to sys.stderr as it is at each record, not as it was at set-up: a command run
    in-process (CliRunner, an API call) swaps sys.stderr for a buffer it closes afterwards, and a handler bound
    to that buffer turned every later record of the process into a "Logging error" trace."""

    def __init__(self) -> None:
        logging.Handler.__init__(self)

    @property
    def stream(self) -> Any:
        return sys.stderr


def setup_logging(service: str, level: str = "info") -> None:
    """One format for every process: time, service, pid, level, logger. Quiet noisy libraries by name."""
    numeric = getattr(logging, level.upper(), None)
    if level.lower() not in LOG_LEVELS or not isinstance(numeric, int):
        raise UserError(f"--log-level must be one of {'|'.join(LOG_LEVELS)}, got {level!r}")
    logging.basicConfig(
        level=numeric,
        handlers=[CurrentStderr()],
        force=True,
        format=f"%(asctime)s {service}[{os.getpid()}] %(levelname)s %(name)s: %(message)s",
    )
    for name in QUIET_LOGGERS:
        logging.getLogger(name).setLevel(max(numeric, logging.WARNING))
    from vlnav.common.progress import quiet_library_warnings

    quiet_library_warnings(verbose=numeric <= logging.DEBUG)


def report(exc: BaseException) -> typer.Exit:
    """Print one line for the user and return the Exit to raise (2 for the user's errors, else 1)."""
    code = exc.exit_code if isinstance(exc, VlnavError) else 1
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    typer.secho(f"error: {text}", fg=typer.colors.RED, err=True)
    return typer.Exit(code)


def fail(message: str, code: int = 2) -> typer.Exit:
    """Print a clear error for the user and return the Exit to raise."""
    return report(UserError(message) if code == 2 else VlnavError(message))


# --- help as plain text ---------------------------------------------------------------------------------
# typer draws --help with rich when rich is installed; importing rich and laying out its panels cost about
# 50 ms of every `vlnav --help` (measured: a typer app of 30 commands answers --help in 104 ms with rich, 49 ms
# without, against 52 ms for `python -c "import typer, zenoh"`). These classes give the same content as plain
# text: every option's help, the rich panels (the bus options) as sections of their own, and each command's
# whole first paragraph where click would cut it at the terminal's width.


def command_summary(command: Any) -> str:
    """The line a group's --help lists for ``command``: its short help, else its help's first paragraph."""
    text = inspect.cleandoc(command.short_help or command.help or "").split("\n\n")[0]
    summary = " ".join(text.split())
    return f"(deprecated) {summary}" if command.deprecated else summary


def _format_params(command: Any, ctx: Any, formatter: Any) -> None:
    sections: dict[str, list[tuple[str, str]]] = {"Arguments": [], "Options": []}
    for param in command.get_params(ctx):
        record = param.get_help_record(ctx)
        if record is not None:
            default = "Arguments" if param.param_type_name == "argument" else "Options"
            sections.setdefault(getattr(param, "rich_help_panel", None) or default, []).append(record)
    for title, rows in sections.items():
        if rows:
            with formatter.section(title):
                formatter.write_dl(rows)


def _format_commands(group: Any, ctx: Any, formatter: Any) -> None:
    sections: dict[str, list[tuple[str, str]]] = {"Commands": []}
    for name in group.list_commands(ctx):
        command = group.get_command(ctx, name)
        if command is not None and not command.hidden:
            title = getattr(command, "rich_help_panel", None) or "Commands"
            sections.setdefault(title, []).append((name, command_summary(command)))
    for title, rows in sections.items():
        if rows:
            with formatter.section(title):
                formatter.write_dl(rows)


def _false_by_default(option: Any) -> Any:
    """typer's --help flag defaults to None, which is not a bool, so typer coerces it through pydantic at every
    parse: a group's absent --help imported pydantic (60 ms) in each `vlnav <command> --help`. False is what
    absent means."""
    if option is not None and option.default is None:
        option.default = False
    return option


class _PlainHelp:
    """Plain-text --help and usage errors (typer's rich layout cost 50 ms of every start), the option panels
    kept as sections; --help's default is False, so no command pays for typer's value coercion of it."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs["rich_markup_mode"] = None
        super().__init__(*args, **kwargs)

    def format_options(self, ctx: Any, formatter: Any) -> None:
        _format_params(self, ctx, formatter)

    def get_help_option(self, ctx: Any) -> Any:
        return _false_by_default(super().get_help_option(ctx))  # type: ignore[misc]


class HelpCommand(_PlainHelp, TyperCommand):
    """A typer command with plain-text help."""


class HelpGroup(_PlainHelp, TyperGroup):
    """A typer group with plain-text help: options by panel, then its commands."""

    def format_options(self, ctx: Any, formatter: Any) -> None:
        super().format_options(ctx, formatter)
        _format_commands(self, ctx, formatter)


# --- commands ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Invocation:
    """What a command's body gets beside its config."""

    name: str
    bus: BusConfig | None
    stop: threading.Event
    extra: dict[str, Any]
    """Values of the command's extra options (those not in the config)."""


Body = Callable[[Any, Invocation], Any]


def _given(ctx: typer.Context, name: str) -> bool:
    """Whether the user set an option (on the command line or through its environment variable)."""
    source = ctx.get_parameter_source(name)
    return source is not None and source.name in ("COMMANDLINE", "ENVIRONMENT", "PROMPT")


@dataclasses.dataclass(frozen=True)
class Command:
    """One `vlnav` command, declared beside its service: its config class states the options."""

    name: str
    config: type
    body: Body
    """``body(cfg, invocation)``; an int it returns is the exit status."""
    help: str | None = None
    """First line of --help; default the config class's docstring."""
    group: str | None = None
    """Parent command (``expert`` for `vlnav expert serve`), None for a top-level one."""
    bus: bool = True
    """Whether the command joins the bus (adds the bus options)."""
    log_level: str = "info"
    extra: tuple[tuple[str, Any], ...] = ()
    """(name, Annotated typer option) of options that are not config fields (e.g. --show-profile)."""
    service: str | None = None
    """Name in log lines; default the command's name."""


def register(app: typer.Typer, cmd: Command, groups: dict[str, typer.Typer] | None = None) -> None:
    """Add ``cmd`` to ``app`` (or to its group's sub-app, taken from ``groups``)."""
    target = app if cmd.group is None else (groups or {})[cmd.group]
    build_command(target, cmd)


def build_command(app: typer.Typer, cmd: Command) -> Callable[..., None]:
    """Register ``cmd``: options from its config's fields (+ extra, + the bus options when it joins the
    bus); the body runs as ``body(cfg, invocation)`` under the error policy."""
    cls, extra = cmd.config, dict(cmd.extra)
    params = config_parameters(cls)
    for pname, annotation in extra.items():
        default = False if typing.get_args(annotation)[0] is bool else None
        params.append(inspect.Parameter(pname, inspect.Parameter.KEYWORD_ONLY, annotation=annotation, default=default))
    common_params: dict[str, tuple[Any, Any]] = {
        "config": (ConfigFile, None),
        "print_config": (PrintConfig, False),
        "log_level": (LogLevel, cmd.log_level),
    }
    own_verbose = any(p.name == "verbose" for p in params)  # a config's own --verbose keeps its meaning
    if not own_verbose:
        common_params["verbose"] = (Verbose, False)
    if cmd.bus:
        common_params.update(
            {
                "mode": (Mode, None),
                "listen": (Listen, None),
                "connect": (Connect, None),
                "zenoh_config": (ZenohConfig, None),
                "multicast": (Multicast, None),
            }
        )
    clash = set(common_params) & {p.name for p in params}
    if clash:
        raise TypeError(f"{cls.__name__}: field(s) {sorted(clash)} clash with the shared options")
    params += [
        inspect.Parameter(n, inspect.Parameter.KEYWORD_ONLY, annotation=a, default=d)
        for n, (a, d) in common_params.items()
    ]

    def callback(ctx: typer.Context, **kwargs: Any) -> None:
        try:
            verbose = not own_verbose and kwargs["verbose"]
            setup_logging(cmd.service or cmd.name, "debug" if verbose else kwargs["log_level"])
            given = {o.name: kwargs.get(o.name) for o in cli_options(cls) if _given(ctx, o.name)}
            cfg = config_from_options(cls, given, kwargs["config"])
            if kwargs["print_config"]:
                typer.echo(json.dumps(to_dict(cfg), indent=2))
                return
            bus_cfg = bus_config(*(kwargs[n] for n in _BUS_NAMES)) if cmd.bus else None
            from vlnav.common import bus as bus_mod  # here, not at registration: --help needs no bus

            stop = bus_mod.install_signal_handlers()
            result = cmd.body(cfg, Invocation(cmd.name, bus_cfg, stop, {k: kwargs[k] for k in extra}))
        except (VlnavError, ConnectionError, FileNotFoundError) as exc:
            raise report(exc) from None
        except ValueError as exc:  # a library's check of what the user passed in (a file, a value)
            raise report(UserError(str(exc))) from None
        if isinstance(result, int) and not isinstance(result, bool) and result:
            raise typer.Exit(result)

    doc = cmd.help or inspect.cleandoc(cls.__doc__ or "")
    ctx_param = inspect.Parameter("ctx", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=typer.Context)
    params = [ctx_param, *params]
    callback.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    callback.__annotations__ = {p.name: p.annotation for p in params}
    callback.__name__ = cmd.name.replace("-", "_")
    callback.__doc__ = doc
    app.command(cmd.name, help=doc, cls=HelpCommand)(callback)
    return callback


# --- serial mode: the same command bodies in threads of one process ---------------------------------------


class InProcess:
    """A command body running in a thread of this process, with its own stop event: the serial mode of the
    launcher, for tests that would rather not pay a process start per service."""

    def __init__(
        self,
        cmd: Command,
        cfg: Any,
        bus_cfg: BusConfig | None,
        name: str | None = None,
        extra: dict[str, Any] | None = None,
    ) -> None:
        self.name = name or cmd.name
        self.stop_event = threading.Event()
        self.error: BaseException | None = None
        self.result: Any = None
        extras = {n: False if typing.get_args(a)[0] is bool else None for n, a in cmd.extra}
        inv = Invocation(cmd.name, bus_cfg, self.stop_event, {**extras, **(extra or {})})

        def target() -> None:
            try:
                self.result = cmd.body(cfg, inv)
            except BaseException as exc:  # kept for the launcher to report; the thread must not die silently
                self.error = exc
                log.error("%s (in-process) failed: %s", self.name, exc)

        self.thread = threading.Thread(target=target, name=f"vlnav-{self.name}", daemon=True)
        self.thread.start()

    def alive(self) -> bool:
        return self.thread.is_alive()

    def stop(self, timeout_s: float = 10.0) -> bool:
        """Set its stop event and wait; returns whether it ended in time."""
        self.stop_event.set()
        self.thread.join(timeout_s)
        return not self.thread.is_alive()
