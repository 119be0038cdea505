"""What every test area shares, as a pytest plugin (tests/conftest.py loads it with ``pytest_plugins``): running
`vlnav` commands as real processes (``vlnav``, ``Service``) and the fixtures ``endpoint`` (a free loopback
endpoint) and ``start_service`` (a `vlnav` service stopped at teardown).

A module of its own (not conftest.py) because several test folders have a conftest.py, and a spawned child
importing "conftest" would find whichever comes first on its sys.path.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

VLNAV = [sys.executable, "-m", "services"]
"""The `vlnav` command, run by the interpreter running the tests."""


def vlnav(*args: str, timeout: float = 120, check: bool = True, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run one `vlnav` command to completion and return its output."""
    proc = subprocess.run(
        [*VLNAV, *args], capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})}
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"vlnav {' '.join(args)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


class Service:
    """A `vlnav` service started in the background; stopped with SIGTERM (then SIGKILL) at teardown."""

    def __init__(self, *args: str, log_dir: Path, env: dict | None = None) -> None:
        self.args = args
        self.log_path = log_dir / f"{args[0]}-{time.monotonic_ns()}.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            [*VLNAV, *args], stdout=self._log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})}
        )

    def stop(self, timeout: float = 5.0) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text()


@pytest.fixture
def endpoint() -> str:
    from common.bus import free_tcp_endpoint

    return free_tcp_endpoint()


@pytest.fixture
def start_service(tmp_path: Path) -> Iterator:
    """``start_service("router", "--listen", ep)`` runs a `vlnav` service; every one is stopped at teardown."""
    started: list[Service] = []

    def start(*args: str, env: dict | None = None) -> Service:
        svc = Service(*args, log_dir=tmp_path, env=env)
        started.append(svc)
        return svc

    yield start
    for svc in started:
        svc.stop()
