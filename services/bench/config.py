"""Settings of every benchmark (`vlnav bench <name>`) and of the suite (`vlnav bench`): one frozen dataclass per
command, whose fields are the command's options (common/cli.py derives them, help from the docstrings).

Defaults are the full measurements documented in docs/performance.md; the suite's short settings are
``SUITE`` (below). Field names follow the project's glossary (``num_envs`` is ``--num-envs``, also ``--envs``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vlnav.common.config import opt
from vlnav.common.task import PROFILES
from vlnav.services.encoder import GRAPHS, PREPROCESS
from vlnav.services.recorder import IMAGE_MODES, PRIORITIES


def _counts(text: str) -> tuple[int, ...]:
    """``"4,1,2"`` -> ``(1, 2, 4)``: the worker counts of a sweep, each once, smallest first."""
    try:
        return tuple(sorted({int(w) for w in text.split(",") if w.strip()}))
    except ValueError:
        raise ValueError(f"must be comma-separated integers, got {text!r}") from None


def _names(text: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in text.split(",") if n.strip())


def _check(
    cfg: Any,
    positive: tuple[str, ...] = (),
    non_negative: tuple[str, ...] = (),
    at_least: tuple[tuple[str, int], ...] = (),
) -> None:
    """Range checks shared by the configs; the message names the field and the bad value."""
    for name in positive:
        value = getattr(cfg, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be > 0, got {value!r}")
    for name in non_negative:
        value = getattr(cfg, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            raise ValueError(f"{name} must be >= 0, got {value!r}")
    for name, least in at_least:
        value = getattr(cfg, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value < least:
            raise ValueError(f"{name} must be >= {least}, got {value!r}")


@dataclass(frozen=True)
class BenchOutput:
    """What every single benchmark shares: where its result goes beside the terminal."""

    json_out: Path | None = field(default=None, metadata=opt(flag="--json"))
    """Also write the result (with the machine it ran on) as JSON to this file."""


@dataclass(frozen=True)
class SimBench(BenchOutput):
    """Env steps/s (rendering and state-only, one core) and a zenoh sim worker vs the same loop in-process."""

    num_envs: int = field(default=8, metadata=opt(aliases=("--envs",)))
    """Envs per worker."""
    seconds: float = 5.0
    """Timed seconds per measurement."""
    image_px: int = 256
    """Ego image side for the rendering figures."""
    rounds: int = 2
    """Alternating baseline/service rounds; each figure is their median."""
    latency_ms: float = 30.0
    """Actor latency of the double-buffering rows."""
    state_envs: int = 64
    """Envs of the extra state-only pair (how far a bigger batch amortises the round trip)."""

    def __post_init__(self) -> None:
        _check(self, positive=("num_envs", "seconds", "image_px", "rounds", "state_envs"), non_negative=("latency_ms",))


@dataclass(frozen=True)
class RoutingBench(BenchOutput):
    """A sim worker's batches/s with a silent encoder replica (a token, nothing behind it) beside a healthy
    one, against the healthy one alone (docs/protocol.md, encoder health)."""

    num_envs: int = field(default=4, metadata=opt(aliases=("--envs",)))
    """Envs of the worker."""
    image_px: int = 64
    """Ego image side."""
    seconds: float = 20.0
    """Wall seconds per round, from the worker's start (start-up waits count)."""
    rounds: int = 2
    """Alternating healthy-alone / silent-beside rounds; the ratio is the median of the rounds' ratios."""

    def __post_init__(self) -> None:
        _check(self, positive=("num_envs", "image_px", "seconds", "rounds"))


@dataclass(frozen=True)
class EncoderBench(BenchOutput):
    """Raw in-process images/s at batch sizes 1..B, service images/s under K producers, histogram, ratio."""

    model: str = "tiny-siglip"
    """tiny-siglip | tiny-clip | tiny-vilt | so400m-random | checkpoint dir | cached hub id."""
    max_batch: int = 32
    """A batch closes at this many images ..."""
    max_wait_ms: float = 5.0
    """... or this long after its first request."""
    device: str = "cpu"
    """auto | cpu | cuda | cuda:N."""
    dtype: str | None = None
    """float32 | float16 | bfloat16 (default: float32 on CPU, float16 on GPU)."""
    preprocess: str = field(default="auto", metadata=opt(choices=PREPROCESS))
    """Image preprocessing: the checkpoint's processor, or its steps as tensor ops (torch)."""
    graph: str = field(default="auto", metadata=opt(choices=GRAPHS))
    """The image tower traced with torch.jit (checked against eager at load; auto: on a CPU) or run op by op."""
    threads: int = -1
    """torch CPU threads for raw and service; -1: 1 on CPU (stable figures on a shared 2-core box), torch's
    default on a GPU; 0: torch's default."""
    producers: int = 2
    """K stand-in sim workers feeding the service."""
    num_envs: int = field(default=16, metadata=opt(aliases=("--envs",)))
    """Images per obs batch of each producer."""
    batches: int = 200
    """Obs batches each producer sends in a measured round: at about 2000 images/s a round of 200 lasts 3 s,
    long beside its start and drain, and longer than the VM's speed stays put."""
    window: int = 2
    """Unanswered obs batches per producer."""
    image_px: int = 256
    """Side of the square camera images."""
    raw_s: float = 1.5
    """Seconds of raw timing per batch size."""
    replicas: int = 1
    """Encoder replicas serving the producers."""
    rounds: int = 3
    """Service rounds, each between two raw measurements at batch B; the ratio is their median."""
    deterministic_rounds: int = 3
    """Pairs of neighbouring rounds, dynamic batching then the deterministic mode (every call padded to
    max_batch), each pair on its own replica: the ratio deterministic / dynamic is their median. 0 skips it."""
    run: str = field(default="bench-encoder", metadata=opt(cli=False))
    """Run name of the mesh the replicas and producers join."""

    def __post_init__(self) -> None:
        _check(
            self,
            positive=(
                "max_batch",
                "producers",
                "num_envs",
                "batches",
                "window",
                "image_px",
                "raw_s",
                "replicas",
                "rounds",
            ),
            non_negative=("max_wait_ms",),
            at_least=(("threads", -1),),
        )
        if not self.model:
            raise ValueError("model must not be empty")


@dataclass(frozen=True)
class ExpertBench(BenchOutput):
    """Time of one expert answer per batch: PPO (features + MLP) against the pursuit expert (baseline)."""

    rows: int = 8
    """Envs per observation batch."""
    batches: int = 2000
    """Timed batches per expert."""

    def __post_init__(self) -> None:
        _check(self, positive=("rows", "batches"))


@dataclass(frozen=True)
class LearnerBench(BenchOutput):
    """Training throughput offline (samples/s), the online learner's lag at a simulated pipeline rate, and the
    student's round trip against the policy's in-process time."""

    samples: int = 10000
    """Offline training samples."""
    dim: int = 768
    """Embedding size (768: SigLIP base; 1152: So400M)."""
    epochs: int = 2
    """Offline epochs."""
    online_s: float = 10.0
    """Seconds of simulated stream for the online lag (0: skip)."""
    num_workers: int = field(default=4, metadata=opt(aliases=("--workers",)))
    """Simulated sim workers."""
    num_envs: int = field(default=8, metadata=opt(aliases=("--envs",)))
    """Envs per simulated worker."""
    rate_hz: float = 10.0
    """Steps per second of each simulated worker."""
    student_steps: int = 200
    """Lock-step batches through a student process (0: skip)."""

    def __post_init__(self) -> None:
        _check(
            self,
            positive=("samples", "dim", "epochs", "num_workers", "num_envs", "rate_hz"),
            non_negative=("online_s", "student_steps"),
        )


@dataclass(frozen=True)
class RecordBench(BenchOutput):
    """Recording throughput (MB/s, frames/s) and env steps/s with a recorder on vs off, in the same run."""

    num_envs: int = field(default=8, metadata=opt(aliases=("--envs",)))
    """Envs per step (rendered 256x256 frames)."""
    steps: int = 150
    """Steps per phase."""
    rounds: int = 5
    """Recording phases, each between two phases without; the ratio is the median over them."""
    images: str = field(default="raw", metadata=opt(choices=IMAGE_MODES))
    """Camera channels: raw (RawImage rgb8) | png | none."""
    priority: str = field(default="idle", metadata=opt(choices=PRIORITIES))
    """The recorder's CPU priority (as `vlnav record --priority`)."""

    def __post_init__(self) -> None:
        _check(self, positive=("num_envs", "rounds"), at_least=(("steps", 10),))
        if self.images not in IMAGE_MODES:
            raise ValueError(f"images must be one of {IMAGE_MODES}, got {self.images!r}")
        if self.priority not in PRIORITIES:
            raise ValueError(f"priority must be one of {PRIORITIES}, got {self.priority!r}")


@dataclass(frozen=True)
class TransportBench(BenchOutput):
    """Zenoh round trip (p50, p99) between two processes vs a multiprocessing Pipe, 64 B and 8 frames."""

    n: int = field(default=1000, metadata=opt(flag="--n"))
    """Timed round trips per payload (a tenth as many more warm up first)."""
    shared_memory: bool = field(default=True, metadata=opt(flag="--shm"))
    """Zenoh shared memory."""

    def __post_init__(self) -> None:
        _check(self, at_least=(("n", 10),))

    @property
    def warmup(self) -> int:
        return max(10, self.n // 10)


@dataclass(frozen=True)
class PipelineBench(BenchOutput):
    """End-to-end env steps/s (sim -> encoder -> student -> sim) against the parts alone; stage latency."""

    workers: tuple[int, ...] = field(default=(1, 2, 4), metadata=opt(parse=_counts, cli_type=str))
    """Sim worker counts to run, comma separated (default 1,2,4)."""
    num_envs: int = field(default=32, metadata=opt(aliases=("--envs",)))
    """Envs per sim worker (32: per-batch costs spread over more frames)."""
    model: str = "tiny-siglip"
    """Encoder model (tiny-siglip offline)."""
    profile: str = field(default="paper", metadata=opt(aliases=("--task-profile",), choices=tuple(sorted(PROFILES))))
    """Task profile."""
    seconds: float = 10.0
    """Timed seconds per measurement."""
    warmup_s: float = 4.0
    """Untimed seconds first."""
    max_wait_ms: float = 5.0
    """Encoder batching deadline."""
    threads: int = 1
    """Encoder torch threads (alone and served)."""
    log_dir: Path | None = None
    """Service logs (default: a temp dir)."""

    def __post_init__(self) -> None:
        if not self.workers or any(isinstance(w, bool) or not isinstance(w, int) or w < 1 for w in self.workers):
            raise ValueError(f"workers must be positive integers, got {','.join(map(str, self.workers)) or '(none)'}")
        _check(
            self, positive=("num_envs", "threads"), non_negative=("warmup_s", "max_wait_ms"), at_least=(("seconds", 1),)
        )
        if self.profile not in PROFILES:
            raise ValueError(f"profile must be one of {sorted(PROFILES)}, got {self.profile!r}")


@dataclass(frozen=True)
class DaggerBench(BenchOutput):
    """Env steps/s of a DAgger iteration's collection (the student driving, the expert labelling every batch and
    mixed in at --beta, the recorder writing) against plain expert-driven collection, phases alternated."""

    episodes: int = 16
    """Episodes per phase (the same seeds in every phase; 8 made expert phases of about 5 s, too short to
    time on a shared machine)."""
    num_workers: int = field(default=2, metadata=opt(aliases=("--workers",)))
    """Sim workers per phase."""
    model: str = "tiny-siglip"
    """Encoder model (tiny-siglip offline)."""
    profile: str = field(default="paper", metadata=opt(aliases=("--task-profile",), choices=tuple(sorted(PROFILES))))
    """Task profile."""
    expert_policy: str = field(default="pursuit", metadata=opt(choices=("ppo", "pursuit")))
    """The expert that drives (expert phases) and labels (DAgger phases)."""
    beta: float = 0.5
    """Probability that a DAgger step applies the expert's action (the student's is a random-weight BC policy:
    its cost does not depend on what it learned)."""
    rounds: int = 3
    """DAgger phases, each between two expert phases (its baseline is their mean)."""
    online: bool = False
    """Online DAgger's loop: the DAgger phases also run `vlnav learner serve` (started from the student, its
    buffer prefilled with the first expert phase's recording, learning from every labelled step as it streams
    at the pipeline's --epochs uses per sample) and the student follows its updates."""
    log_dir: Path | None = None
    """The stages' run directory (logs, configs, recordings; default: a temp dir)."""

    def __post_init__(self) -> None:
        _check(self, positive=("episodes", "num_workers", "rounds"))
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {self.beta!r}")
        if self.profile not in PROFILES:
            raise ValueError(f"profile must be one of {sorted(PROFILES)}, got {self.profile!r}")


@dataclass(frozen=True)
class StartBench(BenchOutput):
    """Seconds a whole `vlnav` process takes to answer (`vlnav --help`, `vlnav status --help`, `vlnav status`
    with no bus) against `python -c "import typer, zenoh"`, runs interleaved; median and min of each."""

    repeats: int = 15
    """Timed runs of each command, one of each in turn (after an untimed one of each)."""
    goal: float = 1.5
    """The ratio of `vlnav --help` to the baseline (medians) that the result is checked against (issue 32)."""

    def __post_init__(self) -> None:
        _check(self, positive=("repeats", "goal"))


@dataclass(frozen=True)
class SuiteBench:
    """Run every benchmark with short settings; one JSON and one Markdown table."""

    json_out: Path = field(default=Path("runs/bench/bench.json"), metadata=opt(flag="--json"))
    """Where to write every result as one JSON."""
    markdown: Path = Path("runs/bench/bench.md")
    """Where to write the Markdown table."""
    only: tuple[str, ...] = field(default=(), metadata=opt(parse=_names, cli_type=str))
    """Comma-separated subset, e.g. transport,sim (default: all)."""

    def __post_init__(self) -> None:
        unknown = [n for n in self.only if n not in SUITE]
        if unknown:
            raise ValueError(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(SUITE)}")


SUITE: dict[str, Any] = {
    "sim": SimBench(num_envs=8, seconds=1.5, image_px=256, rounds=2),
    "expert": ExpertBench(rows=8, batches=300),
    "encoder": EncoderBench(batches=100, raw_s=0.8, rounds=2),
    "record": RecordBench(num_envs=4, steps=60, rounds=1, images="raw"),
    "learner": LearnerBench(
        samples=4000, dim=768, epochs=1, online_s=4.0, num_workers=2, num_envs=8, rate_hz=10.0, student_steps=50
    ),
    "transport": TransportBench(n=200),
    "pipeline": PipelineBench(workers=(1, 2), num_envs=32, seconds=5.0, warmup_s=3.0),
    "routing": RoutingBench(num_envs=4, image_px=64, seconds=6.0, rounds=1),
    "dagger": DaggerBench(episodes=4, rounds=1),
    "start": StartBench(repeats=7),
}
"""`vlnav bench <name>` -> the short settings `vlnav bench` runs it with, in this order."""
