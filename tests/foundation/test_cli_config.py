"""The config is the CLI (common/cli.py, reading the fields with common/config.py): options derive from config fields, every command documents every
field, files and options combine, and every user error is one line with exit 2."""

from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner
from vlnav_testing import bad_options, user_error, vlnav

from vlnav.common import cli, config
from vlnav.common.errors import RuntimeFailure, UserError


@dataclasses.dataclass(frozen=True)
class Demo:
    """A demo command."""

    files: tuple[str, ...] = dataclasses.field(default=(), metadata=config.opt(positional=True))
    """Inputs."""
    num_envs: int = dataclasses.field(default=8, metadata=config.opt(aliases=("--envs",)))
    """Envs stepped together."""
    rate_hz: float = 30.0
    """Control rate."""
    mode: str = dataclasses.field(default="fast", metadata=config.opt(choices=("fast", "slow")))
    """How to run."""
    verbose: bool = False
    """Say more."""
    tags: tuple[str, ...] = ()
    """A tag (repeatable)."""
    pair: tuple[float, float] = dataclasses.field(
        default=(1.0, 1.0), metadata=config.opt(parse=lambda s: tuple(float(v) for v in s.split(",")), cli_type=str)
    )
    """Two numbers as a,b."""

    def __post_init__(self) -> None:
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs!r}")


def _flat(help_text: str) -> str:
    """--help text with the table borders out and wrapped cells joined again."""
    return " ".join(help_text.replace("│", " ").split())


def _app(body, config_class: type = Demo, name: str = "demo") -> typer.Typer:
    app = typer.Typer()
    cli.register(app, cli.Command(name, config_class, body, bus=False))
    app.command("other")(lambda: None)  # a second command keeps typer's subcommand form
    return app


def test_options_come_from_fields_and_help_documents_each(tmp_path: Path) -> None:
    seen = []
    app = _app(lambda cfg, inv: seen.append(cfg))
    out = _flat(CliRunner().invoke(app, ["demo", "--help"]).output)
    for flag in (
        "--num-envs",
        "--envs",
        "--rate-hz",
        "--mode",
        "--verbose",
        "--no-verbose",
        "--tags",
        "--pair",
        "Envs stepped together",
        "Control rate",
        "One of: fast | slow",
        "--config",
        "--print-config",
    ):
        assert flag in out, flag
    res = CliRunner().invoke(
        app, ["demo", "a", "b", "--envs", "3", "--tags", "x", "--tags", "y", "--pair", "0.5,2", "--verbose"]
    )
    assert res.exit_code == 0, res.output
    assert seen[-1] == Demo(files=("a", "b"), num_envs=3, tags=("x", "y"), pair=(0.5, 2.0), verbose=True)


def test_a_file_gives_values_and_options_override_it(tmp_path: Path) -> None:
    seen = []
    app = _app(lambda cfg, inv: seen.append(cfg))
    saved = config.save_config(Demo(num_envs=5, rate_hz=10.0, tags=("t",)), tmp_path / "demo.json")
    assert CliRunner().invoke(app, ["demo", "--config", str(saved), "--rate-hz", "20"]).exit_code == 0
    assert seen[-1] == Demo(num_envs=5, rate_hz=20.0, tags=("t",))
    toml = tmp_path / "demo.toml"
    toml.write_text('num_envs = 2\nmode = "slow"\n')
    assert CliRunner().invoke(app, ["demo", "--config", str(toml)]).exit_code == 0
    assert seen[-1] == Demo(num_envs=2, mode="slow")
    assert config.load_config(Demo, saved) == Demo(num_envs=5, rate_hz=10.0, tags=("t",))
    res = CliRunner().invoke(app, ["demo", "--envs", "4", "--print-config"])
    assert json.loads(res.output)["num_envs"] == 4


@bad_options(
    (["--envs", "0"], "num_envs must be >= 1, got 0"),
    (["--mode", "medium"], "--mode must be one of fast | slow, got 'medium'"),
    (["--pair", "1,x"], "--pair"),
    (["--config", "/nonexistent/demo.json"], "config file not found"),
)
def test_bad_values_are_one_line_and_exit_2(args: list[str], message: str) -> None:
    assert message in user_error(_app(lambda cfg, inv: None), ["demo", *args])


def test_unknown_fields_in_a_file_are_named(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"num_envs": 2, "bogus": 1}')
    res = CliRunner().invoke(_app(lambda cfg, inv: None), ["demo", "--config", str(bad)])
    assert res.exit_code == 2 and "unknown Demo field(s) bogus" in res.output


def test_a_runtime_failure_exits_1_in_one_line() -> None:
    def body(cfg, inv):
        raise RuntimeFailure("the encoder died\nsecond line")

    res = CliRunner().invoke(_app(body), ["demo"])
    assert res.exit_code == 1 and res.output == "error: the encoder died\n"


def test_to_argv_round_trips_through_the_options() -> None:
    seen = []
    app = _app(lambda cfg, inv: seen.append(cfg))
    cfg = Demo(files=("f",), num_envs=2, mode="slow", verbose=True, tags=("a", "b"))
    assert CliRunner().invoke(app, ["demo", *config.to_argv(cfg)]).exit_code == 0
    assert seen[-1] == cfg


def test_user_error_is_a_value_error() -> None:
    assert issubclass(UserError, ValueError)  # config checks that raise ValueError read the same


def _all_commands() -> list[tuple[str, cli.Command]]:
    import importlib

    from vlnav.services import cli as vcli

    out = []
    for name in vcli.COMMAND_MODULES:
        module = importlib.import_module(name)
        for cmd in getattr(module, "COMMANDS", ()):
            out.append((" ".join(filter(None, (cmd.group, cmd.name))), cmd))
    return out


@pytest.mark.parametrize("path, cmd", _all_commands(), ids=lambda v: v if isinstance(v, str) else "")
def test_every_command_documents_every_field(path: str, cmd: cli.Command) -> None:
    from vlnav.services.cli import app

    flat = _flat(CliRunner().invoke(app, [*path.split(), "--help"]).output)
    for o in config.cli_options(cmd.config):  # a section's fields stand for the section
        assert (o.field.name.upper() if o.meta.positional else o.flag) in flat, f"{path}: {o.name}"
        doc = (o.meta.help or config.field_docs(o.owner).get(o.field.name, "")).replace("``", "")
        assert doc, f"{path}: field {o.name} has no help"
        assert " ".join(doc.split())[:30] in flat, f"{path}: help of {o.name}"


def test_tls_tooling_is_a_vlnav_command(tmp_path: Path) -> None:
    out = vlnav("tls", "credentials", str(tmp_path / "c.txt"), "alice=pw").stdout.strip()
    assert Path(out).read_text() == "alice:pw\n" and (Path(out).stat().st_mode & 0o777) == 0o600
    bad = vlnav("tls", "config", str(tmp_path / "x.json5"), "--ca", "/nonexistent.pem", check=False)
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0 and "not found" in bad.stderr


@dataclasses.dataclass(frozen=True)
class Needs:
    """A command with a required field."""

    out: str
    """Where to write."""
    n: int = 1
    """How many."""


def test_a_required_field_may_come_from_the_file_and_is_named_when_missing(tmp_path: Path) -> None:
    seen = []
    app = _app(lambda cfg, inv: seen.append(cfg), Needs, "needs")
    res = CliRunner().invoke(app, ["needs"])
    assert res.exit_code == 2 and "missing --out" in res.output
    saved = config.save_config(Needs(out="x", n=3), tmp_path / "needs.json")
    assert CliRunner().invoke(app, ["needs", "--config", str(saved)]).exit_code == 0
    assert seen[-1] == Needs(out="x", n=3)
    assert "(required)" in _flat(CliRunner().invoke(app, ["needs", "--help"]).output)


@dataclasses.dataclass(frozen=True)
class Inner:
    """A service's config."""

    model: str = "small"
    """Which model."""
    batch: int = 4
    """Rows per call."""
    fast: bool = False
    """Go fast."""
    run: str = "default"
    """Set by the orchestrator."""

    def __post_init__(self) -> None:
        if self.batch < 1:
            raise ValueError(f"batch must be >= 1, got {self.batch!r}")


@dataclasses.dataclass(frozen=True)
class Outer:
    """An orchestrator holding the service's config as a section."""

    MOVED: typing.ClassVar[dict[str, str]] = {"model": "inner.model"}
    inner: Inner = dataclasses.field(
        default_factory=lambda: Inner(model="big", fast=True),
        metadata=config.opt(fields=("model", "batch", "fast"), old_flags={"model": ("--model",), "fast": ("--fast",)}),
    )
    """The service's settings."""
    epochs: int = 3
    """Epochs."""


def test_a_section_is_options_of_its_fields_over_the_orchestrators_default(tmp_path: Path) -> None:
    seen = []
    app = _app(lambda cfg, inv: seen.append(cfg), Outer, "outer")
    run = CliRunner()
    out = _flat(run.invoke(app, ["outer", "--help"]).output)
    for text in ("--inner.model", "--model", "--inner.batch", "--inner.fast", "--no-inner.fast", "Which model", "big"):
        assert text in out, text
    assert "--inner.run" not in out  # not among the section's options
    assert run.invoke(app, ["outer"]).exit_code == 0 and seen[-1] == Outer()
    assert seen[-1].inner == Inner(model="big", fast=True)  # the orchestrator's default, not the service's
    assert run.invoke(app, ["outer", "--inner.batch", "8", "--model", "m", "--no-fast"]).exit_code == 0
    assert seen[-1].inner == Inner(model="m", batch=8, fast=False)
    # A file names the section as an object; what it gives goes over the default field by field, options over it.
    saved = tmp_path / "outer.json"
    saved.write_text(json.dumps({"inner": {"batch": 2}, "epochs": 5}))
    assert run.invoke(app, ["outer", "--config", str(saved), "--inner.model", "x"]).exit_code == 0
    assert seen[-1] == Outer(inner=Inner(model="x", batch=2, fast=True), epochs=5)
    printed = json.loads(run.invoke(app, ["outer", "--inner.batch", "6", "--print-config"]).output)
    assert printed["inner"] == {"model": "big", "batch": 6, "fast": True, "run": "default"}
    assert config.load_config(Outer, config.save_config(seen[-1], tmp_path / "back.json")) == seen[-1]
    # A file written before the field moved into the section still loads; to_argv gives the section's options.
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"model": "legacy", "epochs": 1}))
    assert config.load_config(Outer, old) == Outer(inner=Inner(model="legacy", fast=True), epochs=1)
    cfg = Outer(inner=Inner(model="y", batch=9, fast=True))
    assert config.to_argv(cfg) == ["--inner.model", "y", "--inner.batch", "9"]
    assert run.invoke(app, ["outer", *config.to_argv(cfg)]).exit_code == 0 and seen[-1] == cfg
    # A section's checks are the service's, as one line.
    assert "batch must be >= 1, got 0" in user_error(app, ["outer", "--inner.batch", "0"])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"inner": {"bogus": 1}}))
    assert "unknown Inner field(s) bogus" in user_error(app, ["outer", "--config", str(bad)])
