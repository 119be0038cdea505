"""`vlnav expert train` and `vlnav expert serve`: options from their configs (services/expert/config.py).

`vlnav expert evaluate` starts other services' processes, so it lives with the orchestration
(services/stack/expert_commands.py).
"""

from __future__ import annotations

import typer

from common.cli import Command, Invocation
from services.expert.config import ServeConfig, TrainConfig


def train(cfg: TrainConfig, inv: Invocation) -> None:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from services.expert import ppo

    columns = (
        TextColumn("PPO {task.fields[profile]}"),
        BarColumn(),
        TextColumn("{task.completed:>8.0f}/{task.total:.0f} steps"),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns) as bar:
        task_id = bar.add_task("train", total=cfg.timesteps, profile=cfg.profile, info="")

        def progress(done: int, total: int, row: dict) -> None:
            bar.update(
                task_id,
                completed=min(done, total),
                info=f"success {row['success_rate']:.0%} return {row['mean_return']:.1f}",
            )

        meta = ppo.train(cfg, progress)
    final = meta["final"] or {}
    typer.echo(
        f"wrote {cfg.out} (+ .json, _curve.csv, _curve.png) in {meta['wall_s']:.0f} s; last "
        f"{final.get('episodes', 0)} episodes: success {final.get('success_rate', 0):.1%}, "
        f"mean return {final.get('mean_return', float('nan')):.2f}"
    )


def serve(cfg: ServeConfig, inv: Invocation) -> None:
    from services.expert import service

    service.run(cfg, inv.bus, inv.stop)


COMMANDS = (
    Command("train", TrainConfig, train, group="expert", bus=False, service="expert-train"),
    Command("serve", ServeConfig, serve, group="expert", service="expert"),
)
