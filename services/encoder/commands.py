"""`vlnav encoder` (one encoder replica): its options derive from EncoderConfig."""

from __future__ import annotations

from vlnav.common.cli import Command, Invocation
from vlnav.services.encoder.config import EncoderConfig


def encoder(cfg: EncoderConfig, inv: Invocation) -> None:
    """Run an encoder replica: batch the observation batches routed to it, publish their embeddings."""
    from vlnav.services.encoder import service

    cfg = cfg.resolved()
    model = service.open_encoder(cfg)  # before the bus: a missing model fails at once (exit 2, one line)
    assert inv.bus is not None
    service.run(cfg, inv.bus, inv.stop, encoder=model)


COMMANDS = (Command("encoder", EncoderConfig, encoder, help=encoder.__doc__),)
