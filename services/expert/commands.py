"""`vlnav expert train | serve | evaluate` and `vlnav bench expert`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from common.cli import (Connect, Listen, LogLevel, Mode, Multicast, Run, ZenohConfig, bus_config, fail,
                        setup_logging)

Profile = Annotated[str, typer.Option("--profile", help="Task profile: paper | reference.")]
Policy = Annotated[str, typer.Option("--policy", help="ppo | pursuit.")]
Checkpoint = Annotated[Optional[Path], typer.Option(
    "--checkpoint", help="PPO checkpoint (.zip with its .json sidecar); default: the repository's one for "
                         "the profile (services/expert/checkpoints/ppo_<profile>.zip).")]
JsonOut = Annotated[Optional[Path], typer.Option("--json", help="Also write the result as JSON to this file.")]


def register(app: typer.Typer, bench: typer.Typer) -> None:
    expert = typer.Typer(help="The privileged expert: PPO on state, an analytic pursuit expert, the expert actor.",
                         no_args_is_help=True)
    app.add_typer(expert, name="expert")

    @expert.command("train")
    def train(
        profile: Profile = "paper",
        timesteps: Annotated[int, typer.Option("--timesteps", help="Environment steps in total.")] = 300_000,
        out: Annotated[Optional[Path], typer.Option(
            "--out", help="Checkpoint to write (.zip); default services/expert/checkpoints/ppo_<profile>.zip.")] = None,
        envs: Annotated[int, typer.Option("--envs", help="Robots stepped together (state mode).")] = 8,
        seed: Annotated[int, typer.Option("--seed", help="Seed of training episodes and network.")] = 1000,
        log_level: LogLevel = "info",
    ) -> None:
        """Train the PPO expert (stable-baselines3) on privileged state; writes checkpoint, sidecar and curve."""
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        from services.expert import ppo
        from services.expert.config import TrainConfig, default_checkpoint

        setup_logging("expert-train", log_level)
        try:
            cfg = TrainConfig(profile=profile, out=out or default_checkpoint(profile), timesteps=timesteps,
                              num_envs=envs, seed=seed)
        except ValueError as exc:
            raise fail(str(exc)) from None
        columns = (TextColumn("PPO {task.fields[profile]}"), BarColumn(), TextColumn("{task.completed:>8.0f}/"
                   "{task.total:.0f} steps"), TextColumn("{task.fields[info]}"), TimeElapsedColumn(),
                   TimeRemainingColumn())
        with Progress(*columns) as bar:
            task_id = bar.add_task("train", total=cfg.timesteps, profile=profile, info="")

            def progress(done: int, total: int, row: dict) -> None:
                bar.update(task_id, completed=min(done, total),
                           info=f"success {row['success_rate']:.0%} return {row['mean_return']:.1f}")

            meta = ppo.train(cfg, progress)
        final = meta["final"] or {}
        typer.echo(f"wrote {cfg.out} (+ .json, _curve.csv, _curve.png) in {meta['wall_s']:.0f} s; last "
                   f"{final.get('episodes', 0)} episodes: success {final.get('success_rate', 0):.1%}, "
                   f"mean return {final.get('mean_return', float('nan')):.2f}")

    @expert.command("serve")
    def serve(
        run: Run = "default",
        policy: Policy = "ppo",
        checkpoint: Checkpoint = None,
        sample: Annotated[bool, typer.Option("--sample", help="Sample PPO actions (what the authors recorded) "
                                                              "instead of the mean.")] = False,
        sample_seed: Annotated[int, typer.Option("--sample-seed", help="Seed of the sampling noise.")] = 0,
        ident: Annotated[str, typer.Option("--id", help="Id of this replica's liveliness token.")] = "expert-0",
        mode: Mode = None, listen: Listen = None, connect: Connect = None, zenoh_config: ZenohConfig = None,
        multicast: Multicast = None, log_level: LogLevel = "info",
    ) -> None:
        """Expert actor: answer every observation batch with privileged state by an expert action batch."""
        from common import bus
        from services.expert import service
        from services.expert.config import ServeConfig

        setup_logging("expert", log_level)
        try:
            cfg = ServeConfig(run=run, policy=policy, checkpoint=checkpoint, sample=sample,
                              sample_seed=sample_seed, ident=ident)
        except ValueError as exc:
            raise fail(str(exc)) from None
        bus_cfg = bus_config(mode, listen, connect, zenoh_config, multicast)
        stop = bus.install_signal_handlers()
        try:
            service.run(cfg, bus_cfg, stop)
        except (ConnectionError, FileNotFoundError, ValueError) as exc:
            raise fail(str(exc)) from None

    @expert.command("evaluate")
    def evaluate_cmd(
        profile: Profile = "paper",
        policy: Policy = "ppo",
        checkpoint: Checkpoint = None,
        episodes: Annotated[int, typer.Option("--episodes", help="Seeded episodes.")] = 200,
        seed: Annotated[int, typer.Option("--seed", help="Run seed (with the episode index: start and target).")] = 0,
        envs: Annotated[int, typer.Option("--envs", help="Envs stepped together.")] = 8,
        spawn: Annotated[str, typer.Option("--spawn", help="eval (the authors' evaluation spawn ranges) | train.")]
        = "eval",
        sample: Annotated[bool, typer.Option("--sample", help="Sampled PPO actions instead of the mean.")] = False,
        over_bus: Annotated[bool, typer.Option(
            "--bus/--in-process", help="Drive a real `vlnav sim` worker by a `vlnav expert serve` process over "
                                       "zenoh, or step the env in this process.")] = False,
        log_dir: Annotated[Path, typer.Option("--log-dir", help="Child process logs (--bus).")] = Path("runs/expert-eval"),
        json_out: JsonOut = None,
        log_level: LogLevel = "warning",
    ) -> None:
        """Success rate and mean/min/max steps of an expert on seeded episodes (beside the paper's expert)."""
        from services.stack.launcher import LaunchError
        from services.stack import expert_eval as evaluate
        from services.expert.config import EvalConfig

        setup_logging("expert-eval", log_level)
        try:
            cfg = EvalConfig(profile=profile, policy=policy, checkpoint=checkpoint, episodes=episodes, seed=seed,
                             num_envs=envs, spawn=spawn, sample=sample)
        except ValueError as exc:
            raise fail(str(exc)) from None
        try:
            if over_bus:
                results = evaluate.run_over_bus(cfg, log_dir)
            else:
                results = evaluate.run_in_process(cfg)
        except (LaunchError, TimeoutError, FileNotFoundError, ValueError) as exc:
            raise fail(str(exc)) from None
        summary = {"profile": profile, "policy": policy, "sample": sample, "spawn": spawn, "seed": seed,
                   "via": "bus" if over_bus else "in-process", **evaluate.summarise(results)}
        typer.echo(evaluate.render(summary))
        if json_out is not None:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(json.dumps({"summary": summary, "episodes": results}, indent=2) + "\n")

    @bench.command("expert")
    def bench_expert(
        rows: Annotated[int, typer.Option("--rows", help="Envs per observation batch.")] = 8,
        batches: Annotated[int, typer.Option("--batches", help="Timed batches per expert.")] = 2000,
        json_out: JsonOut = None,
    ) -> None:
        """Time of one expert answer per batch: PPO (features + MLP) against the pursuit expert (baseline)."""
        from services.bench import suite
        from services.bench import expert as bench_mod

        result = bench_mod.measure(rows, batches)
        typer.echo(suite.table(result["rows"]))
        typer.echo(f"ratio {result['ratio']['value']:.2f} = {result['ratio']['of']} / {result['ratio']['against']}")
        suite.write_json(result, json_out)

    from services.bench import suite as _suite
    from services.bench import expert as _bench

    _suite.register("expert", lambda: _bench.measure(8, 300))
