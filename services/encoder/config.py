"""Settings of one encoder replica (`vlnav encoder`): which model, how it batches, where it runs."""

from __future__ import annotations

from dataclasses import dataclass

from common import keys

KINDS = ("joint", "image", "text")
GRAPHS = ("auto", "trace", "eager")
"""How the image tower runs; what each means: Encoder.graph in services/encoder/backends.py."""
DEVICES_HELP = "auto | cpu | cuda | cuda:N"


@dataclass(frozen=True)
class EncoderConfig:
    """One encoder replica: subscribes keys.obs_for_encoder(run, ident), publishes keys.emb(run, worker)."""

    run: str = "default"
    """Run name: every key starts with vlnav/<run>/."""

    ident: str = "enc0"
    """Replica id on the bus (key chunk); sim workers route batches to it by this id."""

    model: str = "tiny-siglip"
    """tiny-siglip | tiny-clip | tiny-vilt | so400m-random | a checkpoint directory | a cached hub id."""

    kind: str = "joint"
    """joint (image + text, the paper's) | image | text: what the embedding is made of."""

    device: str = "auto"
    """auto | cpu | cuda | cuda:N (auto: cuda when torch sees a GPU)."""

    dtype: str | None = None
    """float32 | float16 | bfloat16; None: float32 on CPU, float16 on GPU."""

    preprocess: str = "auto"
    """auto | torch | processor: image preprocessing (backends.PREPROCESS)."""

    graph: str = "auto"
    """auto | trace | eager: how the image tower runs (GRAPHS; auto: traced on a CPU)."""

    max_batch: int = 32
    """A batch closes once it holds this many images (an obs batch larger than this is encoded alone)."""

    max_wait_ms: float = 5.0
    """... or this long after its first request arrived, whichever comes first."""

    threads: int = 0
    """torch intra-op threads on CPU; 0 leaves torch's default (one per core)."""

    inbox_batches: int = 64
    """Obs batches queued before zenoh delivery blocks (backpressure on the workers, nothing dropped)."""

    def __post_init__(self) -> None:
        keys.chunk(self.run, "run name")
        keys.chunk(self.ident, "encoder id")
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if not (self.device in ("auto", "cpu", "cuda") or self.device.startswith("cuda:")):
            raise ValueError(f"device must be {DEVICES_HELP}, got {self.device!r}")
        if self.graph not in GRAPHS:
            raise ValueError(f"graph must be {' | '.join(GRAPHS)}, got {self.graph!r}")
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
