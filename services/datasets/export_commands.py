"""`vlnav export npz` (and `vlnav export lerobot`): recordings written as data sets other tools read
(services/datasets/export.py)."""

from __future__ import annotations

import json

import typer

from vlnav.common.cli import Command, Invocation
from vlnav.services.datasets.export import ExportLerobotConfig, ExportNpzConfig


def npz(cfg: ExportNpzConfig, inv: Invocation) -> None:
    """Write the joined (embedding, action) rows of recordings as an .npz that `vlnav learner train` reads."""
    from vlnav.services.datasets.export import export_npz

    typer.echo(json.dumps(export_npz(cfg), indent=1))


def lerobot(cfg: ExportLerobotConfig, inv: Invocation) -> None:
    """Write recordings as a LeRobotDataset v3.0 (camera video, state, action, reward, done, task, embeddings)."""
    from vlnav.services.datasets.lerobot_export import export_lerobot

    typer.echo(json.dumps(export_lerobot(cfg), indent=1))


COMMANDS = (
    Command("npz", ExportNpzConfig, npz, group="export", bus=False, service="export"),
    Command("lerobot", ExportLerobotConfig, lerobot, group="export", bus=False, service="export"),
)
