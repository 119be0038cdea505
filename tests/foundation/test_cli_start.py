"""A `vlnav` start is cheap (issue 32): the CLI lists its commands from the index (services/cli_index.py) and
builds only the one that runs, so `vlnav --help` and `vlnav status` import none of the heavy libraries, and what
a start shows is what registering every command shows."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner
from vlnav_testing import vlnav

from vlnav.services import cli, cli_index

HEAVY = ("torch", "transformers", "mujoco", "numpy", "pydantic")
"""What a start must not import before its command needs it (pydantic: typer's coercion of option values)."""


def _imported_after(code: str) -> list[str]:
    """The HEAVY modules a fresh interpreter holds after running ``code``."""
    # A first start writes the index if the sources changed since the last one (the build imports everything).
    subprocess.run([sys.executable, "-m", "vlnav.services", "--help"], capture_output=True, timeout=120, check=True)
    probe = f"{code}\nimport sys\nprint(__import__('json').dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)))"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


RUN_APP = """
import contextlib, io
from vlnav.services.cli import app
with contextlib.redirect_stdout(io.StringIO()):
    try:
        app({argv!r})
    except SystemExit:
        pass
"""


def test_importing_the_cli_imports_no_heavy_library() -> None:
    assert _imported_after("import vlnav.services.cli") == []


@pytest.mark.parametrize(
    "argv, allowed",
    [
        (["--help"], ()),
        (["status", "--help"], ()),
        (["expert", "--help"], ()),
        (["sim", "--help"], ("numpy",)),  # the sim's config (the task's numpy), not the env or mujoco behind it
    ],
)
def test_help_imports_no_heavy_library(argv: list[str], allowed: tuple[str, ...]) -> None:
    heavy = set(_imported_after(RUN_APP.format(argv=argv))) - set(allowed)
    assert not heavy, heavy


def _paths(index: cli_index.Index) -> list[list[str]]:
    out: list[list[str]] = [[]]
    for entry in index[cli_index.ROOT]:
        out.append([entry["name"]])
        if entry["kind"] == "group":
            out += [[entry["name"], sub["name"]] for sub in index.get(entry["name"], [])]
    return out


def test_a_start_shows_what_registering_every_command_shows() -> None:
    """Every --help (the root, each group, each command) of the lazy app is the full registration's, word for
    word: the index and the command built on demand lose nothing."""
    full, _modules = cli.full_app()
    paths = _paths(cli.index())
    assert len(paths) > 40 and ["status"] in paths and ["expert", "serve"] in paths and ["bench", "start"] in paths
    for path in paths:
        lazy = CliRunner().invoke(cli.app, [*path, "--help"])
        eager = CliRunner().invoke(full, [*path, "--help"])
        assert lazy.exit_code == eager.exit_code == 0, (path, lazy.output)
        assert lazy.output == eager.output, path


def test_help_keeps_the_option_help_and_the_bus_section() -> None:
    out = vlnav("status", "--help").stdout
    assert "Run to list; * for every run." in out and "How long to wait for answers." in out
    assert "\nBus:\n" in out and "--zenoh-config" in out.split("\nBus:\n")[1]
    top = vlnav("--help").stdout
    # A command's whole first paragraph, not cut at the terminal's width.
    assert "Every service runs as its own process on a peer mesh" in " ".join(top.split())


def test_a_mistyped_command_gets_a_suggestion() -> None:
    res = CliRunner().invoke(cli.app, ["stauts"])
    assert res.exit_code == 2 and "Did you mean 'status'" in res.output


def test_status_with_no_bus_answers_at_once(endpoint: str) -> None:
    t0 = time.monotonic()
    out = vlnav("status", "--connect", endpoint).stdout
    assert time.monotonic() - t0 < 3.0  # it waited 6.7 s (a peer's wait for a link, then the query)
    assert f"nothing listens at {endpoint}" in out
    assert json.loads(vlnav("status", "--connect", endpoint, "--json").stdout) == []


def test_the_index_is_built_once_and_again_when_the_sources_change(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("VLNAV_CACHE_DIR", str(tmp_path))
    built = []

    def build():
        built.append(1)
        return cli._full_click()

    first = cli_index.load(build)
    assert cli_index.load(build) == first and len(built) == 1  # the second start read the file
    (cached,) = tmp_path.glob("cli-index-*.json")
    data = json.loads(cached.read_text())
    data["key"]["files"][0][1] += 1  # as if a source file had grown
    cached.write_text(json.dumps(data))
    assert cli_index.load(build) == first and len(built) == 2
    cached.write_text("{not json")
    assert cli_index.load(build) == first and len(built) == 3


def test_field_docs_reads_each_module_once() -> None:
    from vlnav.common import config
    from vlnav.services.sim import SimConfig

    config._module_docs.cache_clear()
    docs = config.field_docs(SimConfig)
    assert docs["num_envs"] and config._module_docs.cache_info().misses >= 1
    misses = config._module_docs.cache_info().misses
    config.field_docs(SimConfig)
    assert config._module_docs.cache_info().misses == misses


def test_logging_set_up_by_an_in_process_command_outlives_its_closed_stderr(capfd) -> None:
    """CliRunner swaps sys.stderr for a buffer and closes it after the command: the records that follow must
    reach the stderr of the moment, not raise "I/O operation on closed file" (seen in CI beside xdist)."""
    import logging

    from vlnav.common.cli import setup_logging

    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    try:
        done = CliRunner().invoke(_logging_app(setup_logging), [])
        assert done.exit_code == 0 and "inside the command" in done.output
        logging.getLogger("vlnav.test").warning("after the command")
    finally:
        root.handlers[:] = handlers
        root.setLevel(level)
    err = capfd.readouterr().err
    assert "after the command" in err and "Logging error" not in err


def _logging_app(setup_logging):
    import logging

    import typer

    app = typer.Typer()

    @app.command()
    def go() -> None:
        setup_logging("test")
        logging.getLogger("vlnav.test").warning("inside the command")

    return app


def test_every_module_that_declares_commands_is_in_the_registry() -> None:
    """A `COMMANDS = (...)` anywhere under services/ that services/registry.py does not name would be a command
    no `vlnav` start can find."""
    import ast

    from vlnav.services import registry

    root = Path(__file__).resolve().parents[2]
    declaring = set()
    for path in sorted((root / "services").rglob("*.py")):
        tree = ast.parse(path.read_text())
        if any(
            isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "COMMANDS" for t in node.targets)
            for node in tree.body
        ):
            declaring.add("vlnav." + ".".join(path.relative_to(root).with_suffix("").parts))
    assert declaring == set(registry.COMMAND_MODULES)
    assert len(registry.COMMAND_MODULES) == len(set(registry.COMMAND_MODULES))
