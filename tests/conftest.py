"""Fixtures every test area shares: loopback endpoints and running `vlnav` commands as real processes."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from vlnav_testing import Service  # noqa: E402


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
