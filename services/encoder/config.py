"""Settings of one encoder replica (`vlnav encoder`): which model, how it batches, where it runs. The command's
options derive from ``EncoderConfig`` (common/cli.py)."""

from __future__ import annotations

import dataclasses
import os
import socket
from dataclasses import dataclass, field

from vlnav.common import keys
from vlnav.common.config import opt
from vlnav.common.errors import UserError
from vlnav.common.vocab import EMBEDDING_KINDS

GRAPHS = ("auto", "trace", "eager")
"""How the image tower runs; what each means: Encoder.graph in services/encoder/backends.py."""
PREPROCESS = ("auto", "torch", "processor")
"""Image preprocessing: the checkpoint's own (PIL) processor, or the same steps as tensor ops on the device
(resize bicubic with antialias, centre crop, rescale, normalise). ``auto``: torch for SigLIP and CLIP (on a
CPU it resizes in uint8 like PIL, gives the same pixels and is 5-8x faster; on a GPU PIL would starve it);
ViLT always uses its processor (its size rules and pixel mask stay there)."""
DEVICES = ("auto", "cpu", "cuda")
"""Device names; ``cuda:N`` picks GPU N."""


def check_choice(what: str, value: object, choices: tuple[str, ...]) -> None:
    """A UserError naming the bad value unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise UserError(f"{what} must be {' | '.join(choices)}, got {value!r}")


def check_device(device: str) -> None:
    if not isinstance(device, str) or not (device in DEVICES or device.startswith("cuda:")):
        raise UserError(f"device must be {' | '.join(DEVICES)} | cuda:N, got {device!r}")


def default_ident() -> str:
    """enc-<host>-<pid>: unique per process, a valid key chunk."""
    host = "".join(c if c.isalnum() or c in "-_." else "-" for c in socket.gethostname())[:40] or "host"
    return f"enc-{host}-{os.getpid()}"


@dataclass(frozen=True)
class EncoderConfig:
    """One encoder replica: subscribes keys.obs_for_encoder(run, ident), publishes keys.emb(run, worker)."""

    run: str = "default"
    """Run name: every key starts with vlnav/<run>/."""

    ident: str = field(default="", metadata=opt(flag="--id"))
    """Replica id on the bus (key chunk); sim workers route batches to it by this id. Empty: enc-<host>-<pid>."""

    model: str = "tiny-siglip"
    """tiny-siglip | tiny-clip | tiny-vilt | sim-siglip (or sim-siglip-1, its first recipe) | so400m-random (or
    so400m-random-L<n>: its first n layers) | a checkpoint directory | a cached hub id."""

    embedding_kind: str = field(default="joint", metadata=opt(aliases=("--kind",), choices=EMBEDDING_KINDS))
    """What the embedding is made of: joint (image + text, the paper's), image or text alone."""

    device: str = "auto"
    """auto | cpu | cuda | cuda:N (auto: cuda when torch sees a GPU)."""

    dtype: str | None = None
    """float32 | float16 | bfloat16 (default: float32 on CPU, float16 on GPU)."""

    preprocess: str = "auto"
    """auto | torch | processor: image preprocessing (torch: the processor's steps as tensor ops)."""

    graph: str = "auto"
    """auto | trace | eager: the image tower traced with torch.jit (checked against eager at load; auto: on
    a CPU) or run op by op."""

    max_batch: int = 32
    """A batch closes once it holds this many images (an obs batch larger than this is encoded alone) ..."""

    max_wait_ms: float = 5.0
    """... or this long after its first request arrived, whichever comes first."""

    threads: int = 0
    """torch intra-op threads on CPU; 0 leaves torch's default (one per core)."""

    deterministic: bool = False
    """Deterministic mode: every model call has exactly max_batch rows (padded, in one memory layout; one row
    for an So400M-size model on a CPU and for ViLT), so a row's embedding does not depend on which rows shared
    its call. Checked at load: where it does not hold, the replica falls back to one row per call and says so.
    The default of `vlnav pipeline`, `evaluate`, `compare` and `reencode`; off (dynamic batching, the
    throughput mode) for a cluster's replicas."""

    one_row_calls: bool = False
    """In the deterministic mode, one row per model call from the start: the fallback mode, which holds on any
    CPU, chosen instead of waiting for the load-time check to pick it (slower: no batching)."""

    inbox_batches: int = 64
    """Obs batches queued before zenoh delivery blocks (backpressure on the workers, nothing dropped)."""

    def __post_init__(self) -> None:
        keys.chunk(self.run, "run name")
        if self.ident:
            keys.chunk(self.ident, "encoder id")
        check_choice("embedding_kind", self.embedding_kind, EMBEDDING_KINDS)
        check_device(self.device)
        check_choice("preprocess", self.preprocess, PREPROCESS)
        check_choice("graph", self.graph, GRAPHS)
        if self.max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {self.max_batch}")
        if not 0 <= self.max_wait_ms <= 60_000:
            raise ValueError(f"max_wait_ms must be in 0..60000, got {self.max_wait_ms}")
        if self.threads < 0:
            raise ValueError(f"threads must be >= 0, got {self.threads}")
        if self.inbox_batches < 1:
            raise ValueError(f"inbox_batches must be >= 1, got {self.inbox_batches}")
        if not self.model:
            raise ValueError("model must not be empty")

    def resolved(self) -> EncoderConfig:
        """This config with its id filled in (an empty one becomes enc-<host>-<pid>)."""
        return self if self.ident else dataclasses.replace(self, ident=default_ident())
