"""`vlnav encoder pretrain` (a SigLIP pretrained on the arena) and `vlnav probe retrieval` (its zero-shot
retrieval on fresh held-out frames, for any SigLIP or CLIP model): options derive from their configs."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import typer

from vlnav.common.cli import Command, Invocation
from vlnav.common.config import opt
from vlnav.common.errors import UserError
from vlnav.services.encoder.captions import CAPTION_MODES
from vlnav.services.encoder.pretrain import PretrainConfig


def encoder_pretrain(cfg: PretrainConfig, inv: Invocation) -> None:
    """Pretrain a SigLIP on frames of the MuJoCo arena (CPU, seeded, deterministic) into a save_pretrained
    directory with a model card; use it as --model DIR."""
    from vlnav.services.encoder.pretrain import format_metrics, pretrain
    from vlnav.services.encoder.side_metrics import gates_line

    result = pretrain(cfg, echo=lambda line: typer.echo(line, err=True), stop=inv.stop)
    typer.echo(
        f"wrote {result.out} ({result.params:,} parameters, {result.seconds / 60:.1f} min, model.safetensors sha256 "
        f"{result.sha256}); held-out: {format_metrics(result.metrics)}"
    )
    typer.echo(gates_line(result.gates))


@dataclass(frozen=True)
class RetrievalConfig:
    """Zero-shot image-to-text retrieval on fresh frames of the arena: which colour is the nearest sphere in view,
    on which side it is (the metrics of a pretrained model's card, for any SigLIP or CLIP model)."""

    model: str = "sim-siglip"
    """Encoder: sim-siglip, a tiny name, a checkpoint directory or a cached hub id (SigLIP or CLIP)."""
    frames: int = 1000
    """Frames rendered (poses as in pretraining, from another random stream than any pretraining's)."""
    seed: int = 1000
    """Seed of the frames."""
    captions: str = field(default="auto", metadata=opt(choices=("auto", *CAPTION_MODES)))
    """Query wording: spatial ('the nearest ball is red.') or color ('a red ball.'); auto: the model's own
    pretraining captions, spatial for any other model."""
    out: Path | None = None
    """Also write retrieval.json here (a folder)."""

    def __post_init__(self) -> None:
        if isinstance(self.frames, bool) or not isinstance(self.frames, int) or self.frames < 1:
            raise UserError(f"--frames must be an int >= 1, got {self.frames!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise UserError(f"--seed must be an int >= 0, got {self.seed!r}")
        if not self.model:
            raise UserError("--model must be named, got ''")
        if self.out is not None:
            object.__setattr__(self, "out", Path(self.out))


def probe_retrieval(cfg: RetrievalConfig, inv: Invocation) -> None:
    from vlnav.services.encoder.retrieval import run

    typer.echo(run(cfg.model, cfg.frames, cfg.seed, cfg.captions, cfg.out))


COMMANDS = (
    Command(
        "pretrain",
        PretrainConfig,
        encoder_pretrain,
        help=encoder_pretrain.__doc__,
        group="encoder",
        bus=False,
        service="pretrain",
    ),
    Command(
        "retrieval",
        RetrievalConfig,
        probe_retrieval,
        group="probe",
        bus=False,
        log_level="warning",
        service="probe",
    ),
)
