"""The processes a benchmark starts beside itself: `vlnav` services on its loopback peer mesh, and Python
functions in spawned interpreters (stand-in actors, streams, echo sides). Zenoh does not survive fork, so
every child is a fresh interpreter.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from multiprocessing.process import BaseProcess
from typing import IO, Any

from vlnav.common import bus
from vlnav.services.stack.launcher import peer_args, vlnav_argv


def spawn_vlnav(
    hub: str,
    *args: str,
    stdout: int | IO[bytes] | None = None,
    stderr: int | IO[bytes] | None = None,
    env: dict[str, str] | None = None,
) -> subprocess.Popen[bytes]:
    """`vlnav <args>` as a child on the peer mesh of ``hub`` (this interpreter, so the venv matches)."""
    return subprocess.Popen([*vlnav_argv(*args), *peer_args(hub)], stdout=stdout, stderr=stderr, env=env)


def stop_child(proc: subprocess.Popen[bytes], timeout_s: float = 30.0) -> str:
    """SIGTERM, wait; SIGKILL if it hangs. Returns its stdout (empty unless piped) and closes the log file a
    spawner attached as ``proc.log_file``."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    log_file = getattr(proc, "log_file", None)
    if log_file is not None:
        log_file.close()
    return out.decode(errors="replace") if out else ""


def wait_alive(session: Any, run: str, service: str, timeout_s: float = 30.0, count: int = 1) -> bool:
    """Whether ``count`` services of kind ``service`` are live in ``run`` within ``timeout_s``."""
    with bus.LivenessWatch(session, run, service) as watch:
        return watch.wait_for(lambda ids: len(ids) >= count, timeout_s)


def wait_matched(publishers: Any, timeout_s: float) -> bool:
    """Whether every publisher has a matching subscriber within ``timeout_s`` (discovery reached the peer)."""
    deadline = time.monotonic() + timeout_s
    while not all(p.matching_status.matching for p in publishers):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def start(target: Callable[..., Any], *args: Any, name: str | None = None) -> BaseProcess:
    """``target(*args)`` in a spawned daemon process."""
    proc = mp.get_context("spawn").Process(target=target, args=args, name=name, daemon=True)
    proc.start()
    return proc


def end(proc: BaseProcess, join_s: float = 10.0, terminate: bool = True) -> None:
    """Stop a spawned process: SIGTERM first (or let it finish, ``terminate=False``), SIGKILL after ``join_s``."""
    if terminate and proc.is_alive():
        proc.terminate()
    proc.join(join_s)
    if proc.is_alive():
        proc.kill()
        proc.join(5)


@contextlib.contextmanager
def spawned(
    target: Callable[..., Any], *args: Any, join_s: float = 10.0, terminate: bool = True
) -> Iterator[BaseProcess]:
    """:func:`start` for the length of a ``with`` block; :func:`end` after it."""
    proc = start(target, *args)
    try:
        yield proc
    finally:
        end(proc, join_s, terminate)
