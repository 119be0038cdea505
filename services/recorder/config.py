"""Settings of the recorder's commands, each one the command's options: `vlnav record` (RecorderConfig),
`vlnav foxglove` (LiveConfig), `vlnav replay` (ReplayConfig).

A recording and the live view show the same channels, so both configs extend ViewConfig: its fields are
their options too (``--images``, ``--raw-bus``, ``--path-every-steps``, ``--max-envs-viewed``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from vlnav.common import keys
from vlnav.common.config import opt

IMAGE_MODES = ("raw", "png", "none")
COMPRESSIONS = ("zstd", "lz4", "none")
PRIORITIES = ("idle", "low", "normal")
WHAT = ("obs", "all")


def _int_in(name: str, value: Any, low: int, high: int | None = None) -> None:
    """ValueError naming the field and the value unless ``value`` is an int in [low, high]."""
    if not isinstance(value, int) or isinstance(value, bool) or value < low or (high is not None and value > high):
        bounds = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be an int {bounds}, got {value!r}")


def _non_negative(name: str, value: Any) -> None:
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and value >= 0):
        raise ValueError(f"{name} must be >= 0, got {value!r}")


@dataclass(frozen=True)
class ViewConfig:
    """What the Foxglove-facing channels show (shared by recordings and the live WebSocket view)."""

    images: str = field(default="raw", metadata=opt(choices=IMAGE_MODES))
    """Camera channels: raw (foxglove.RawImage rgb8, lossless, zstd shrinks it well), png
    (foxglove.CompressedImage, ~1 ms per frame to encode) or none."""
    raw_bus: bool = True
    """Write every bus payload, byte for byte, on the compact /bus/... protobuf channels. The dataset reader,
    `vlnav replay` and `vlnav reencode` read these; turn off only for a view-only file."""
    path_every_steps: int = 10
    """Re-send each robot's path line in the 3-D scene every this many policy steps (0 = never)."""
    max_envs_viewed: int = 64
    """Per-env view channels (camera, transforms, actions) for at most this many envs per worker; the raw
    bus channels always keep every env."""

    def __post_init__(self) -> None:
        if self.images not in IMAGE_MODES:
            raise ValueError(f"images must be one of {IMAGE_MODES}, got {self.images!r}")
        _int_in("path_every_steps", self.path_every_steps, 0)
        _int_in("max_envs_viewed", self.max_envs_viewed, 0)


@dataclass(frozen=True)
class RecorderConfig(ViewConfig):
    """Record every topic of a run into MCAP files that Foxglove opens and the dataset reader trains from."""

    run: str = "default"
    """Run to record: subscribes vlnav/<run>/**."""
    out_dir: str = field(kw_only=True, metadata=opt(flag="--out"))
    """Directory of the MCAP files (<run>_<NNN>.mcap); created if missing; existing files are never
    overwritten."""
    resume: bool = False
    """Continue this run's recording in out_dir after a restart: the files already there (a killed
    recorder's too, read up to its cut) count as written for the drain barrier and the sims' checks, and new
    files take the next indexes (still never overwriting). Sim workers publish again what no recorder
    confirmed on disk, so a recorder restarted with --resume leaves the recording whole."""
    compression: str = field(default="zstd", metadata=opt(choices=COMPRESSIONS))
    """Chunk compression: zstd (about 19x smaller on MuJoCo frames at ~800 MB/s), lz4 or none."""
    compression_level: int = 1
    """zstd/lz4 level; 0 = the library default (zstd 3). Level 1 writes ~40 % faster than 3 for ~30 % larger
    files (measured on MuJoCo frames, docs/recording.md)."""
    compression_threads: int | None = 0
    """Extra zstd threads; 0 compresses on the writer thread (best on a small shared host), None (config
    file only) = one per physical core."""
    chunk_size_bytes: int = 4 * 1024 * 1024
    """Target uncompressed chunk size. Larger chunks compress better; a SIGKILL loses the open chunk."""
    flush_interval_s: float = 2.0
    """Close the open chunk at least this often, bounding what a SIGKILL can lose (0 = only when full)."""
    max_file_bytes: int = 2 * 1024**3
    """Start a new file once the current one reaches this size on disk (0 = no size limit)."""
    max_file_episodes: int = 0
    """Start a new file after this many episode ends (0 = no episode limit)."""
    inbox_size: int = 256
    """Samples buffered between zenoh's delivery thread and the writer. When full, delivery blocks and
    must-arrive publishers slow down: backpressure, never loss."""
    stats_interval_s: float = 10.0
    """Log per-topic counts this often (0 = only at the end)."""
    drain_idle_s: float = 0.5
    """On stop, keep writing until nothing has arrived for this long (samples still in flight on the bus)."""
    drain_max_s: float = 1.5
    """On stop, give up draining after this long (a run that is still publishing never goes idle): a service
    exits within 5 s of SIGTERM. A run that must be recorded whole asks the drain barrier first
    (docs/protocol.md), so nothing it needs is left to this."""
    ident: str = field(default="recorder", metadata=opt(flag="--id"))
    """Recorder id on the bus: its liveliness token is vlnav/<run>/alive/recorder/<id>."""
    priority: str = field(default="idle", metadata=opt(choices=PRIORITIES))
    """CPU priority of the recorder where it shares cores with the sim and the encoder: idle (Linux
    SCHED_IDLE: it runs when a core would otherwise idle, and a waking sim or encoder thread takes the core
    back at once), low (niceness 10) or normal. Whatever it falls behind is bounded by its inbox, and then
    backpressure, not loss, slows the run."""

    def __post_init__(self) -> None:
        super().__post_init__()
        keys.chunk(self.run, "run name")
        keys.chunk(self.ident, "recorder id")
        if self.priority not in PRIORITIES:
            raise ValueError(f"priority must be one of {PRIORITIES}, got {self.priority!r}")
        if not self.out_dir:
            raise ValueError(f"out_dir must be a directory path, got {self.out_dir!r}")
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {self.compression!r}")
        _int_in("compression_level", self.compression_level, 0, 19)
        if self.compression_threads is not None:
            _int_in("compression_threads", self.compression_threads, 0)
        _int_in("chunk_size_bytes", self.chunk_size_bytes, 4096, 1024**3)
        _int_in("max_file_bytes", self.max_file_bytes, 0)
        if 0 < self.max_file_bytes < self.chunk_size_bytes:
            raise ValueError(
                f"max_file_bytes ({self.max_file_bytes}) must be 0 or at least chunk_size_bytes "
                f"({self.chunk_size_bytes})"
            )
        _int_in("max_file_episodes", self.max_file_episodes, 0)
        _int_in("inbox_size", self.inbox_size, 1)
        for name in ("flush_interval_s", "stats_interval_s", "drain_idle_s", "drain_max_s"):
            _non_negative(name, getattr(self, name))


@dataclass(frozen=True)
class LiveConfig(ViewConfig):
    """Serve a live run to the Foxglove app (Open connection -> Foxglove WebSocket -> ws://HOST:PORT)."""

    raw_bus: bool = False
    """Also send the raw /bus/... channels (off: nobody plots msgpack bytes)."""
    run: str = "default"
    """Run to show: subscribes vlnav/<run>/**."""
    host: str = "127.0.0.1"
    """Address the WebSocket server binds to (0.0.0.0 to reach it from another machine)."""
    port: int = 8765
    """WebSocket port."""
    inbox_size: int = 64
    """Samples buffered; when full the oldest are dropped, so a slow viewer never slows the run."""

    def __post_init__(self) -> None:
        super().__post_init__()
        keys.chunk(self.run, "run name")
        _int_in("port", self.port, 0, 65535)
        _int_in("inbox_size", self.inbox_size, 1)


def parse_rate(text: str) -> float | None:
    """'max' -> None (no pacing); otherwise a positive speed factor."""
    if text.strip().lower() == "max":
        return None
    try:
        rate = float(text)
    except ValueError:
        raise ValueError(f"must be a positive number or max, got {text!r}") from None
    if not rate > 0:
        raise ValueError(f"must be a positive number or max, got {text!r}")
    return rate


@dataclass(frozen=True)
class ReplayConfig:
    """Publish recorded observation batches back onto the bus, byte for byte."""

    files: tuple[str, ...] = field(metadata=opt(positional=True))
    """Recorded MCAP files (or directories of them), played in the order given."""
    rate: float | None = field(default=1.0, metadata=opt(parse=parse_rate, cli_type=str))
    """Speed against the recording (1.0 = as recorded, 4 = four times faster) or max (as fast as the bus
    takes them)."""
    what: str = field(default="obs", metadata=opt(choices=WHAT))
    """obs: observation batches only; all: every recorded bus topic (embeddings, actions, episodes too)."""
    run: str | None = None
    """Publish under this run's keys instead of the recorded one (payloads are unchanged); unset keeps the
    recorded keys."""
    route: str | None = None
    """Re-route observation batches to this encoder id (the recorded route names a replica that may be gone);
    unset keeps the recorded route."""
    wait_subscribers_s: float = 5.0
    """Before the first sample, wait up to this long for a subscriber on its key."""
    ident: str = field(default="replay", metadata=opt(flag="--id"))
    """Id of this process's liveliness token."""

    def __post_init__(self) -> None:
        if isinstance(self.files, (str, bytes)) or not self.files:
            raise ValueError("replay needs at least one file")
        if isinstance(self.rate, str):  # "max" or a number, as a config file may spell it
            try:
                object.__setattr__(self, "rate", parse_rate(self.rate))
            except ValueError as exc:
                raise ValueError(f"rate {exc}") from None
        if self.rate is not None and not (isinstance(self.rate, (int, float)) and self.rate > 0):
            raise ValueError(f"rate must be > 0 or None (max), got {self.rate!r}")
        if self.what not in WHAT:
            raise ValueError(f"what must be one of {WHAT}, got {self.what!r}")
        if self.run is not None:
            keys.chunk(self.run, "run name")
        if self.route is not None:
            keys.chunk(self.route, "route")
        keys.chunk(self.ident, "replay id")
        _non_negative("wait_subscribers_s", self.wait_subscribers_s)
