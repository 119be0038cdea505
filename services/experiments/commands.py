"""`vlnav pipeline` (and `vlnav dagger`, the pipeline with DAgger), `vlnav compare`, `vlnav probe spatial` and
`vlnav reencode`: options from their configs (services/experiments/config.py)."""

from __future__ import annotations

import json
from typing import Any

import typer

from vlnav.common.cli import Command, Invocation
from vlnav.common.progress import ProgressBoard
from vlnav.services.experiments.config import CompareConfig, DaggerConfig, PipelineConfig, ProbeConfig, ReencodeConfig
from vlnav.services.stack.config import resolve_model


def pipeline(cfg: PipelineConfig, inv: Invocation) -> None:
    from vlnav.services.experiments import tracking
    from vlnav.services.experiments.pipeline import Pipeline, StageUI

    resolve_model(cfg.encoder.model)
    if cfg.tensorboard:
        tracking.require()  # a missing package is one line now, not after an hour of stages
    with ProgressBoard() as board:
        paths = Pipeline(cfg, inv.stop, StageUI(board)).execute()
    board_dir = tracking.write_run(cfg.out) if cfg.tensorboard else None
    doc = json.loads(paths["report_json"].read_text())
    for name, setting in doc["settings"].items():
        typer.echo(setting_line(name, setting["seeds"]))
    for cmp in doc["comparisons"].values():
        if "error" not in cmp:
            typer.echo(
                f"{cmp['a']} vs {cmp['b']}: {100 * cmp['difference']:+.1f} points, McNemar p {cmp['mcnemar_p']:.3g}"
            )
    extras = doc["extras"]
    # With every stage reused the report keeps the run's wall time: say that this command's was another.
    resumed = f" (the run's; this resume {extras['resumed']['wall_time_s']:.0f} s)" if "resumed" in extras else ""
    typer.echo(f"wall time {extras['wall_time_s']:.0f} s{resumed}; report: {paths['report_md']}")
    if board_dir is not None:
        typer.echo(f"tensorboard: {board_dir} (tensorboard --logdir {board_dir})")


def setting_line(name: str, sd: dict[str, Any]) -> str:
    """One setting of a pipeline: each seed's success, their mean and spread, the pooled rate."""
    per = ", ".join(f"{100 * r:.0f}" for r in sd["rates"])
    spread = "" if sd["std"] is None else f" ± {100 * sd['std']:.1f}"
    lo, hi = sd["pooled_ci95"]
    return (
        f"{name}: success % by seed [{per}], mean {100 * sd['mean']:.1f}{spread}; pooled "
        f"{100 * sd['pooled_rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] ({sd['successes']}/{sd['n']})"
    )


def compare(cfg: CompareConfig, inv: Invocation) -> None:
    from vlnav.services.experiments.compare import compare as run_compare
    from vlnav.services.experiments.pipeline import StageUI

    for model in cfg.models:
        resolve_model(model)
    with ProgressBoard() as board:
        paths = run_compare(cfg, inv.stop, StageUI(board))
    typer.echo(paths["comparison_md"].read_text())


def probe_spatial(cfg: ProbeConfig, inv: Invocation) -> None:
    from vlnav.services.experiments.probe import run_probe

    paths = run_probe(cfg.model, cfg.configs, cfg.seed, cfg.out, cfg.profile)
    typer.echo(paths["spatial_probe_md"].read_text())


def reencode(cfg: ReencodeConfig, inv: Invocation) -> None:
    from vlnav.services.experiments import reencode as reencode_mod

    resolve_model(cfg.model)
    typer.echo(json.dumps(reencode_mod.run(cfg), indent=1))


COMMANDS = (
    Command("pipeline", PipelineConfig, pipeline, bus=False, log_level="warning"),
    Command("dagger", DaggerConfig, pipeline, bus=False, log_level="warning"),
    Command("compare", CompareConfig, compare, bus=False, log_level="warning"),
    Command("spatial", ProbeConfig, probe_spatial, group="probe", bus=False, log_level="warning", service="probe"),
    Command("reencode", ReencodeConfig, reencode, bus=False),
)
