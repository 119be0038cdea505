"""A recorded run shared by the recorder tests: a real `vlnav record` process on a peer mesh, fed by a
test-side publisher that steps the real VecEnv (pixels mode) and publishes what sim, encoder and expert do."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

VLNAV = [sys.executable, "-m", "services"]
RUN = "rectest"
ENVS = 4
STEPS = 40
IMAGE_PX = 64


@dataclass
class Recorded:
    files: list[Path]
    published: dict[str, Any]
    recorder_summary: dict[str, Any]
    log: str


@pytest.fixture(scope="session")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Recorded]:
    from common import bus
    from services.bench import recorder as bench
    from services.bench.procs import stop_child

    tmp = tmp_path_factory.mktemp("recorded")
    hub = bus.free_tcp_endpoint()
    with bus.open_session(bus.embedded_config(hub, listen_hub=True)) as session:
        proc = bench.start_recorder(
            hub, RUN, tmp / "out", "--log-level", "info", log_file=open(tmp / "recorder.log", "wb")
        )
        try:
            assert bench.wait_alive(session, RUN, "recorder", timeout_s=60), (tmp / "recorder.log").read_text()
            published = bench.drive(session, RUN, envs=ENVS, steps=STEPS, image_px=IMAGE_PX, wait_matching_s=20)
        finally:
            out = stop_child(proc)
    assert proc.returncode == 0, (tmp / "recorder.log").read_text()
    summary = json.loads(out)
    yield Recorded(
        files=[Path(f) for f in summary["files"]],
        published=published,
        recorder_summary=summary,
        log=(tmp / "recorder.log").read_text(),
    )
