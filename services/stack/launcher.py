"""Start vlnav services as OS processes on an embedded peer mesh, wait for their liveliness, stop them.

The orchestrator (``vlnav evaluate``, ``vlnav pipeline``, ``vlnav compare``) opens the hub session: a
peer listening on a free loopback endpoint. Every child gets ``--mode peer --connect <hub> --listen
tcp/127.0.0.1:0`` and finds the others by gossip (common/bus.py ``embedded_config``), so no router runs.
A child is a service of the stack description (services/stack/description.py): its config is written to
``<config_dir>/<name>.json`` and it runs ``vlnav <command> --config <file>``. Children are separate
interpreters started with subprocess (never fork: zenoh hangs after fork); their stdout and stderr go to one
log file each in the run directory, which is where to look when one dies.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING

from vlnav.common import bus, progress
from vlnav.common.cli import InProcess
from vlnav.common.config import save_config
from vlnav.common.errors import RuntimeFailure

if TYPE_CHECKING:
    import zenoh

    from vlnav.services.stack.description import Service

log = logging.getLogger(__name__)

CLI_ENTRY = ("-c", "from vlnav.services.cli import main; main()")
CHILD_PROGRESS_INTERVAL_S = 2.0
"""Seconds between the plain progress lines of a child (its log), unless VLNAV_PROGRESS_INTERVAL_S says."""
"""How a child runs `vlnav`: the same interpreter as ours, so the venv and editable install always match."""


class LaunchError(RuntimeFailure):
    """A child service died or did not come up in time; the message names it, the line of its log that says
    why, and the log's path."""


_EXCEPTION_LINE = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Exit|Interrupt|Failure)\b.*")
"""A traceback's last line (``ValueError: ...``, ``zenoh.ZError: ...``)."""


EXIT_WHEN_DONE = frozenset({"sim"})
"""Service kinds that exit by themselves, with status 0, once their work is done."""


@dataclass
class Child:
    """One started service process."""

    name: str
    """Unique label in this launcher, also the log file's stem."""
    argv: list[str]
    proc: subprocess.Popen[bytes] | InThread
    log_path: Path
    log_file: IO[bytes]
    service: str | None = None
    """Service kind whose liveliness token says it is up (sim, encoder, expert, ...), if it declares one."""
    started_s: float = field(default_factory=time.monotonic)

    @property
    def runs_until_stopped(self) -> bool:
        """Whether only the launcher ends it: a service (encoder, recorder, actor, ...) rather than a job or
        a sim worker, which exit by themselves when their work is done (a sim stopped first exits non-zero)."""
        return self.service is not None and self.service not in EXIT_WHEN_DONE

    def alive(self) -> bool:
        return self.proc.poll() is None

    def last_progress(self) -> str | None:
        """The child's latest plain progress line (common.progress), without its prefix; None if none yet."""
        try:
            with open(self.log_path, "rb") as f:
                f.seek(max(0, f.seek(0, os.SEEK_END) - 8192))
                tail = f.read().decode(errors="replace").splitlines()
        except OSError:
            return None
        marker = f"{progress.PREFIX} "
        return next((line[len(marker) :] for line in reversed(tail) if line.startswith(marker)), None)

    def log_tail(self, lines: int = 15) -> str:
        with contextlib.suppress(OSError):
            text = self.log_path.read_text(errors="replace").splitlines()
            return "\n".join(text[-lines:])
        return "(no log)"

    def failure_line(self) -> str:
        """The line of its log that says why it failed: its `error:` line (what vlnav prints), else a
        traceback's last line, else its last ERROR log line, else its last line."""
        try:
            with open(self.log_path, "rb") as f:
                f.seek(max(0, f.seek(0, os.SEEK_END) - 16384))
                lines = [ln.strip() for ln in f.read().decode(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return f"(no log at {self.log_path})"
        for pick in (
            lambda ln: ln.startswith("error:"),
            lambda ln: _EXCEPTION_LINE.match(ln) is not None,
            lambda ln: " ERROR " in ln or " CRITICAL " in ln,
            lambda ln: "received: stopping" in ln,  # someone else's SIGTERM (common.bus)
        ):
            found = next((ln for ln in reversed(lines) if pick(ln)), None)
            if found is not None:
                return found
        return lines[-1] if lines else "(its log is empty)"

    def failed(self, what: str) -> LaunchError:
        """A LaunchError for this child: ``what`` happened, with the line of its log that says why, in one
        line (the CLI prints one); the log's last lines go to our log beside it."""
        log.error("%s %s; last lines of %s:\n%s", self.name, what, self.log_path, self.log_tail())
        return LaunchError(f"{self.name} {what}: {self.failure_line()} (log: {self.log_path})")


class InThread:
    """What the launcher uses of a ``subprocess.Popen``, for a service running as a thread of this process
    (serial mode, ``common.cli.InProcess``): SIGTERM and SIGKILL both set its stop event."""

    def __init__(self, runner: InProcess, log_path: Path) -> None:
        self.runner, self.log_path = runner, log_path
        self.pid = os.getpid()
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.runner.alive():
            return None
        if self.returncode is None:
            result = self.runner.result  # a command's int is its exit status (common.cli)
            code = result if isinstance(result, int) and not isinstance(result, bool) else 0
            self.returncode = code if self.runner.error is None else 1
            if self.runner.error is not None:
                with open(self.log_path, "a") as f:
                    f.write(f"error: {self.runner.error}\n")
        return self.returncode

    def send_signal(self, _signum: int) -> None:
        self.runner.stop_event.set()

    def kill(self) -> None:
        self.runner.stop_event.set()

    def wait(self, timeout: float | None = None) -> int:
        self.runner.thread.join(timeout)
        code = self.poll()
        if code is None:
            raise subprocess.TimeoutExpired(self.runner.name, timeout or 0.0)
        return code


def child_threads() -> int:
    """Torch threads of each child: 1, unless the user's OMP_NUM_THREADS says otherwise."""
    value = os.environ.get("OMP_NUM_THREADS", "1")
    return int(value) if value.isdigit() and int(value) > 0 else 1


def vlnav_argv(*args: str) -> list[str]:
    """argv of a `vlnav <args>` child run by this interpreter."""
    return [sys.executable, *CLI_ENTRY, *args]


def peer_args(hub: str) -> list[str]:
    """Bus options of a child on the embedded mesh."""
    return ["--mode", "peer", "--connect", hub, "--listen", "tcp/127.0.0.1:0"]


class Launcher:
    """Owns the child processes of one orchestrated run; a context manager that always stops them.

    ``start`` launches, ``wait_alive`` waits on liveliness tokens (from the orchestrator's own session, which
    must be on the same mesh), ``stop`` / ``stop_all`` send SIGTERM and escalate to SIGKILL after
    ``term_timeout_s``.
    """

    def __init__(
        self,
        log_dir: Path,
        hub: str,
        term_timeout_s: float = 10.0,
        env: dict[str, str] | None = None,
        config_dir: Path | None = None,
        serial: bool = False,
    ) -> None:
        """``serial``: services of the stack description run as threads of this process (the same command
        bodies, each with its own stop event) instead of child processes: for tests, where a process start
        per service costs more than the work."""
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.config_dir = Path(config_dir) if config_dir is not None else self.log_dir / "configs"
        self.hub = hub
        self.term_timeout_s = term_timeout_s
        self.env = {**os.environ, **(env or {})}
        # Children render offscreen and must not grab a display; keep EGL unless the user chose otherwise.
        self.env["VLNAV_PARENT_PID"] = str(os.getpid())  # services.cli.die_with_parent: no orphans
        self.env.setdefault("MUJOCO_GL", "egl")
        # Several torch processes share a few cores here: with torch's default (one thread per core) each one
        # spin-waits on the others; measured on 2 loaded cores, tiny-SigLIP encoding cost 20 ms CPU per image
        # with 2 threads and 1.4 ms with 1. Users can still set their own.
        self.env.setdefault("OMP_NUM_THREADS", str(child_threads()))
        self.env.setdefault("MKL_NUM_THREADS", str(child_threads()))
        # Children log plain progress lines (their output is a file); often enough for run_job to relay them.
        self.env.setdefault(progress.INTERVAL_ENV, str(CHILD_PROGRESS_INTERVAL_S))
        self.serial = serial
        self.children: dict[str, Child] = {}
        self._lock = threading.Lock()

    # --- starting -----------------------------------------------------------------------------------

    def start(self, name: str, argv: list[str], service: str | None = None, bus_args: bool = True) -> Child:
        """Start ``argv`` (a full command line; see :func:`vlnav_argv`), with the peer bus options appended
        when ``bus_args``. Its output goes to ``<log_dir>/<name>.log``."""
        if name in self.children and self.children[name].alive():
            raise LaunchError(f"a child named {name!r} is already running (pid {self.children[name].proc.pid})")
        full = [*argv, *(peer_args(self.hub) if bus_args else [])]
        log_path = self.log_dir / f"{name}.log"
        log_file = open(log_path, "ab")  # noqa: SIM115 - closed in _reap
        log_file.write(f"$ {' '.join(full)}\n".encode())
        log_file.flush()
        proc = subprocess.Popen(
            full,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=self.env,
            start_new_session=True,
        )
        child = Child(name, full, proc, log_path, log_file, service)
        with self._lock:
            self.children[name] = child
        log.info("started %s (pid %d), log %s", name, proc.pid, log_path)
        return child

    def start_service(self, svc: Service) -> Child:
        """Start one service of the stack description: its config goes to ``<config_dir>/<name>.json`` and
        the child runs `vlnav <command> --config <that file>` (plus the peer bus options if it joins the bus)."""
        path = save_config(svc.config, self.config_dir / f"{svc.name}.json")
        if self.serial:
            return self._start_in_thread(svc, path)
        return self.start(svc.name, vlnav_argv(*svc.argv(path)), service=svc.kind, bus_args=svc.joins_bus)

    def _start_in_thread(self, svc: Service, config_path: Path) -> Child:
        if svc.name in self.children and self.children[svc.name].alive():
            raise LaunchError(f"a service named {svc.name!r} is already running")
        _, cmd = svc.command
        log_path = self.log_dir / f"{svc.name}.log"
        log_path.write_text(f"in-process (serial mode) from {config_path}; its log lines are this process's\n")
        runner = InProcess(cmd, svc.config, bus.embedded_config(self.hub) if svc.joins_bus else None, svc.name)
        child = Child(
            svc.name, svc.argv(config_path), InThread(runner, log_path), log_path, open(log_path, "ab"), svc.kind
        )  # noqa: SIM115 - closed in _reap
        with self._lock:
            self.children[svc.name] = child
        log.info("started %s in this process (serial mode)", svc.name)
        return child

    def run_job(
        self,
        svc: Service,
        timeout_s: float,
        stop: threading.Event | None = None,
        progress: Callable[[str], None] | None = None,
    ) -> Child:
        """Start a service that runs to its end (reencode, train) and wait for it; a LaunchError when it
        fails or does not finish in ``timeout_s``. ``progress`` gets each new progress line the child logs
        (without the 'progress ' prefix), e.g. 'bc training: 1200/3000 steps (40 %), 850 steps/s, 2.1 s left'."""
        child = self.start_service(svc)
        seen: list[str | None] = [None]

        def relay() -> None:
            line = child.last_progress()
            if progress is not None and line is not None and line != seen[0]:
                seen[0] = line
                progress(line)

        try:
            if not self.wait_exit([svc.name], timeout_s, stop, poll=relay if progress is not None else None):
                raise LaunchError(f"{svc.name} did not finish within {timeout_s:.0f} s; see {child.log_path}")
        finally:
            self.stop([svc.name])
        return child

    # --- waiting ------------------------------------------------------------------------------------

    def check(self, names: list[str] | None = None) -> None:
        """Raise LaunchError if one of the named children (default: all) has exited with an error, or, being
        a service that runs until the launcher stops it, has exited at all (someone else's SIGTERM)."""
        for child in self._select(names):
            rc = child.proc.poll()
            if rc is not None and rc != 0:
                raise child.failed(f"exited with status {rc}")
            if rc is not None and child.runs_until_stopped:
                raise child.failed("exited (status 0) before its work was done")

    def wait_alive(
        self,
        session: zenoh.Session,
        run: str,
        service: str,
        count: int,
        timeout_s: float = 120.0,
        stop: threading.Event | None = None,
        names: list[str] | None = None,
    ) -> list[str]:
        """Wait until ``count`` tokens of ``service`` are live in ``run``; return their ids.

        Fails early (LaunchError) when a child of ``names`` (default: those started for ``service``) exits.
        """
        watched = names if names is not None else [c.name for c in self.children.values() if c.service == service]
        deadline = time.monotonic() + timeout_s
        with bus.LivenessWatch(session, run, service) as watch:
            while True:
                ids = watch.ids()
                if len(ids) >= count:
                    return ids
                self.check(watched)
                for child in self._select(watched):
                    if not child.alive():
                        raise child.failed(
                            f"exited (status {child.proc.returncode}) before its {service} token appeared"
                        )
                if stop is not None and stop.is_set():
                    raise LaunchError(f"stopped while waiting for {service}")
                if time.monotonic() > deadline:
                    for c in self._select(watched):
                        log.error("last lines of %s:\n%s", c.log_path, c.log_tail(8))
                    lasts = "; ".join(f"{c.name}: {c.failure_line()}" for c in self._select(watched))
                    raise LaunchError(
                        f"only {len(ids)} of {count} {service} service(s) came up in run {run!r} "
                        f"within {timeout_s:.0f} s; last log lines: {lasts or 'none'}"
                    )
                watch.changed.wait(0.2)
                watch.changed.clear()

    def wait_exit(
        self,
        names: list[str],
        timeout_s: float,
        stop: threading.Event | None = None,
        poll: Callable[[], None] | None = None,
    ) -> bool:
        """Wait until the named children exit by themselves; True if all did in time. ``poll`` is called
        about every 0.2 s (progress display). A child that exits with an error raises LaunchError."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.check(names)
            if all(not c.alive() for c in self._select(names)):
                return True
            if time.monotonic() > deadline or (stop is not None and stop.is_set()):
                return False
            if poll is not None:
                poll()
            time.sleep(0.2)

    # --- stopping -----------------------------------------------------------------------------------

    def stop(self, names: list[str] | None = None, timeout_s: float | None = None) -> dict[str, int]:
        """SIGTERM the named children (default: all, newest first), SIGKILL those still running after
        ``timeout_s``; return their exit codes."""
        timeout = self.term_timeout_s if timeout_s is None else timeout_s
        chosen = list(reversed(self._select(names)))
        for child in chosen:
            if child.alive():
                with contextlib.suppress(ProcessLookupError):
                    child.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        codes: dict[str, int] = {}
        for child in chosen:
            try:
                codes[child.name] = child.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning(
                    "%s (pid %d) ignored SIGTERM for %.0f s: killing it; its threads: %s (Python stacks in %s)",
                    child.name,
                    child.proc.pid,
                    timeout,
                    threads_of(child.proc.pid),
                    child.log_path,
                )
                with contextlib.suppress(ProcessLookupError):
                    if child.argv[1 : 1 + len(CLI_ENTRY)] == list(CLI_ENTRY):  # vlnav's faulthandler (services/cli.py)
                        child.proc.send_signal(signal.SIGUSR1)  # dumps every thread's stack into its log
                        time.sleep(0.3)
                    child.proc.kill()
                codes[child.name] = child.proc.wait()
            self._reap(child)
        return codes

    def stop_all(self) -> dict[str, int]:
        return self.stop(None)

    def _reap(self, child: Child) -> None:
        with contextlib.suppress(OSError):
            child.log_file.close()
        with self._lock:
            if self.children.get(child.name) is child:
                del self.children[child.name]

    def _select(self, names: list[str] | None) -> list[Child]:
        with self._lock:
            if names is None:
                return list(self.children.values())
            return [self.children[n] for n in names if n in self.children]

    def __enter__(self) -> Launcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()


@contextlib.contextmanager
def hub_session() -> Iterator[tuple[zenoh.Session, str]]:
    """Open the orchestrator's hub session on a free loopback endpoint; yields (session, hub endpoint)."""
    hub = bus.free_tcp_endpoint()
    with bus.open_session(bus.embedded_config(hub, listen_hub=True)) as session:
        yield session, hub


def threads_of(pid: int) -> str:
    """``name:state`` of each thread of a process, from /proc (what a hung child is still running)."""
    out = []
    with contextlib.suppress(OSError):
        for tid in sorted(os.listdir(f"/proc/{pid}/task"), key=int):
            with contextlib.suppress(OSError):
                stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
                name, state = stat[stat.index("(") + 1 : stat.rindex(")")], stat[stat.rindex(")") + 2]
                out.append(f"{name}:{state}")
    return ", ".join(out) or "unknown"
