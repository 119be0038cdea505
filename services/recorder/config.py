"""Settings of the recorder (`vlnav record`) and of the live Foxglove view (`vlnav foxglove`)."""

from __future__ import annotations

from dataclasses import dataclass

IMAGE_MODES = ("raw", "png", "none")
COMPRESSIONS = ("zstd", "lz4", "none")
PRIORITIES = ("idle", "low", "normal")


@dataclass(frozen=True)
class ViewConfig:
    """What the Foxglove-facing channels show (shared by recordings and the live WebSocket view)."""

    images: str = "raw"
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
        if not isinstance(self.path_every_steps, int) or self.path_every_steps < 0:
            raise ValueError(f"path_every_steps must be an int >= 0, got {self.path_every_steps!r}")
        if not isinstance(self.max_envs_viewed, int) or self.max_envs_viewed < 0:
            raise ValueError(f"max_envs_viewed must be an int >= 0, got {self.max_envs_viewed!r}")


@dataclass(frozen=True)
class RecorderConfig:
    """One `vlnav record` process: which run, where the files go, how they are cut and compressed."""

    run: str
    """Run to record: subscribes vlnav/<run>/**."""
    out_dir: str
    """Directory of the MCAP files (<run>_<NNN>.mcap); created if missing; existing files are never
    overwritten."""
    view: ViewConfig = ViewConfig()
    """What the Foxglove channels show."""
    compression: str = "zstd"
    """Chunk compression: zstd (about 19x smaller on MuJoCo frames at ~800 MB/s), lz4 or none."""
    compression_level: int = 1
    """zstd/lz4 level; 0 = the library default (zstd 3). Level 1 writes ~40 % faster than 3 for ~30 % larger
    files (measured on MuJoCo frames, docs/recording.md)."""
    compression_threads: int | None = 0
    """Extra zstd threads; 0 compresses on the writer thread (best on a small shared host), None = one per
    physical core."""
    chunk_size_bytes: int = 4 * 1024 * 1024
    """Target uncompressed chunk size. Larger chunks compress better; a SIGKILL loses the open chunk."""
    flush_interval_s: float = 2.0
    """Close the open chunk at least this often, bounding what a SIGKILL can lose (0 = only when full)."""
    max_file_bytes: int = 2 * 1024 ** 3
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
    drain_max_s: float = 10.0
    """On stop, give up draining after this long (a run that is still publishing never goes idle)."""
    ident: str = "recorder"
    """Service id of the liveliness token vlnav/<run>/alive/recorder/<ident>."""
    priority: str = "idle"
    """CPU priority of the recorder where it shares cores with the sim and the encoder: idle (Linux
    SCHED_IDLE: it runs when a core would otherwise idle, and a waking sim or encoder thread takes the core
    back at once), low (niceness 10) or normal. Whatever it falls behind is bounded by its inbox, and then
    backpressure, not loss, slows the run."""

    def __post_init__(self) -> None:
        from common import keys

        keys.chunk(self.run, "run name")
        keys.chunk(self.ident, "recorder id")
        if self.priority not in PRIORITIES:
            raise ValueError(f"priority must be one of {PRIORITIES}, got {self.priority!r}")
        if not self.out_dir:
            raise ValueError(f"out_dir must be a directory path, got {self.out_dir!r}")
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {self.compression!r}")
        if not isinstance(self.compression_level, int) or not 0 <= self.compression_level <= 19:
            raise ValueError(f"compression_level must be an int in [0, 19], got {self.compression_level!r}")
        if self.compression_threads is not None and (not isinstance(self.compression_threads, int)
                                                     or self.compression_threads < 0):
            raise ValueError(f"compression_threads must be None or an int >= 0, got {self.compression_threads!r}")
        if not isinstance(self.chunk_size_bytes, int) or not 4096 <= self.chunk_size_bytes <= 1024 ** 3:
            raise ValueError(f"chunk_size_bytes must be an int in [4096, 1 GiB], got {self.chunk_size_bytes!r}")
        if not self.flush_interval_s >= 0:
            raise ValueError(f"flush_interval_s must be >= 0, got {self.flush_interval_s!r}")
        if not isinstance(self.max_file_bytes, int) or self.max_file_bytes < 0:
            raise ValueError(f"max_file_bytes must be an int >= 0, got {self.max_file_bytes!r}")
        if 0 < self.max_file_bytes < self.chunk_size_bytes:
            raise ValueError(f"max_file_bytes ({self.max_file_bytes}) must be 0 or at least chunk_size_bytes "
                             f"({self.chunk_size_bytes})")
        if not isinstance(self.max_file_episodes, int) or self.max_file_episodes < 0:
            raise ValueError(f"max_file_episodes must be an int >= 0, got {self.max_file_episodes!r}")
        if not isinstance(self.inbox_size, int) or self.inbox_size < 1:
            raise ValueError(f"inbox_size must be an int >= 1, got {self.inbox_size!r}")
        if not self.stats_interval_s >= 0:
            raise ValueError(f"stats_interval_s must be >= 0, got {self.stats_interval_s!r}")
        if not (self.drain_idle_s >= 0 and self.drain_max_s >= 0):
            raise ValueError(f"drain_idle_s and drain_max_s must be >= 0, got {self.drain_idle_s!r}, "
                             f"{self.drain_max_s!r}")


@dataclass(frozen=True)
class LiveConfig:
    """One `vlnav foxglove` process: a live run served to the Foxglove app over WebSocket."""

    run: str
    """Run to show: subscribes vlnav/<run>/**."""
    host: str = "127.0.0.1"
    """Address the WebSocket server binds to (0.0.0.0 to reach it from another machine)."""
    port: int = 8765
    """WebSocket port (Foxglove app: Open connection -> Foxglove WebSocket -> ws://HOST:PORT)."""
    view: ViewConfig = ViewConfig(raw_bus=False)
    """What the channels show; the raw bus channels are off by default (nobody plots msgpack bytes)."""
    inbox_size: int = 64
    """Samples buffered; when full the oldest are dropped, so a slow viewer never slows the run."""

    def __post_init__(self) -> None:
        from common import keys

        keys.chunk(self.run, "run name")
        if not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ValueError(f"port must be an int in [0, 65535], got {self.port!r}")
        if not isinstance(self.inbox_size, int) or self.inbox_size < 1:
            raise ValueError(f"inbox_size must be an int >= 1, got {self.inbox_size!r}")
