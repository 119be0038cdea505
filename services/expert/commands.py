"""`vlnav expert train` and `vlnav expert serve`: options from their configs (services/expert/config.py).

`vlnav expert evaluate` starts other services' processes, so it lives with the orchestration
(services/experiments/expert_commands.py).
"""

from __future__ import annotations

from typing import Any

import typer

from vlnav.common.cli import Command, Invocation
from vlnav.services.expert.config import ServeConfig, TrainConfig


def train(cfg: TrainConfig, inv: Invocation) -> None:
    """Train the PPO expert (stable-baselines3) on privileged state; writes checkpoint, sidecar and curve."""
    from vlnav.common.progress import track
    from vlnav.services.expert import ppo

    with track(f"PPO {cfg.profile}", total=cfg.timesteps, unit="steps") as stage:

        def progress(done: int, total: int, row: dict[str, Any]) -> None:
            stage.update(min(done, total), note=f"success {row['success_rate']:.0%}, return {row['mean_return']:.1f}")

        meta = ppo.train(cfg, progress)
    final = meta["final"] or {}
    typer.echo(
        f"wrote {cfg.out} (+ .json, _curve.csv, _curve.png) in {meta['wall_s']:.0f} s; last "
        f"{final.get('episodes', 0)} episodes: success {final.get('success_rate', 0):.1%}, "
        f"mean return {final.get('mean_return', float('nan')):.2f}"
    )


def serve(cfg: ServeConfig, inv: Invocation) -> None:
    from vlnav.services.expert import service

    assert inv.bus is not None
    service.run(cfg, inv.bus, inv.stop)


COMMANDS = (
    Command("train", TrainConfig, train, group="expert", bus=False, service="expert-train"),
    Command("serve", ServeConfig, serve, group="expert", service="expert"),
)
