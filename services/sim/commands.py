"""`vlnav sim` (a sim worker), `vlnav scripted-actor`, `vlnav sim-render` and `vlnav bench sim`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from common.cli import (Connect, Listen, LogLevel, Mode, Multicast, Run, ZenohConfig, bus_config, fail,
                        setup_logging)

JsonOut = Annotated[Optional[Path], typer.Option("--json", help="Also write the result as JSON to this file.")]


def register(app: typer.Typer, bench: typer.Typer) -> None:
    @app.command("sim")
    def sim(
        run: Run = "default",
        envs: Annotated[int, typer.Option("--envs", help="Envs stepped together by this worker.")] = 8,
        driver: Annotated[str, typer.Option("--driver", help="Actor whose actions are applied: expert | student | ...")] = "expert",
        driver_service: Annotated[str, typer.Option("--driver-service", help="Liveliness kind of the driver (default: the driver name).")] = "",
        profile: Annotated[str, typer.Option("--profile", help="Task profile: paper | reference.")] = "paper",
        task_set: Annotated[Optional[list[str]], typer.Option("--task", help="Override a task field, e.g. --task prompt_style=color-only (repeatable).")] = None,
        evaluation: Annotated[bool, typer.Option("--eval", help="Use the profile's evaluation spawn ranges.")] = False,
        episodes: Annotated[int, typer.Option("--episodes", help="Total episodes of the run (all workers); 0 = until stopped.")] = 0,
        seed: Annotated[int, typer.Option("--seed", help="Run seed: with the episode index it fixes start pose and target.")] = 0,
        worker_index: Annotated[int, typer.Option("--worker-index", help="This worker's index i: it runs episodes i, i+W, ...")] = 0,
        num_workers: Annotated[int, typer.Option("--num-workers", help="W, the number of workers sharing the episodes.")] = 1,
        worker_id: Annotated[str, typer.Option("--id", help="Worker id on the bus (default sim<index>).")] = "",
        obs_mode: Annotated[str, typer.Option("--obs-mode", help="pixels (render, route to an encoder) | state.")] = "pixels",
        wait_emb: Annotated[bool, typer.Option("--wait-emb/--no-wait-emb", help="In pixels mode, also wait for each batch's embeddings.")] = True,
        splits: Annotated[int, typer.Option("--splits", help="Env groups stepped alternately (2 = double buffering).")] = 1,
        resend_after_s: Annotated[float, typer.Option("--resend-after-s", help="Re-publish a batch unanswered for this long.")] = 5.0,
        max_steps: Annotated[int, typer.Option("--max-steps", help="Stop after this many batches (0 = no limit).")] = 0,
        stats_every_s: Annotated[float, typer.Option("--stats-every-s", help="How often the worker logs its counters.")] = 10.0,
        wait_for: Annotated[Optional[list[str]], typer.Option("--wait-for", help="Wait until this service (kind or kind/id, e.g. evaluator/expert) is on the bus before the first episode (repeatable).")] = None,
        show_profile: Annotated[bool, typer.Option("--show-profile", help="Print the task (profile + overrides) as JSON and exit.")] = False,
        mode: Mode = None, listen: Listen = None, connect: Connect = None, zenoh_config: ZenohConfig = None,
        multicast: Multicast = None, log_level: LogLevel = "info",
    ) -> None:
        """Run a sim worker: step N envs, publish one observation batch per step, apply the driver's actions."""
        from common import bus
        from services.sim.config import SimConfig, parse_overrides

        setup_logging("sim", log_level)
        try:
            cfg = SimConfig(run=run, worker_index=worker_index, num_workers=num_workers, worker_id=worker_id,
                            num_envs=envs, driver=driver, driver_service=driver_service, profile=profile,
                            task_overrides=parse_overrides(task_set or []), evaluation=evaluation,
                            episodes=episodes, seed=seed, obs_mode=obs_mode, wait_emb=wait_emb, splits=splits,
                            resend_after_s=resend_after_s, max_steps=max_steps, stats_every_s=stats_every_s,
                            wait_for=tuple(wait_for or ()))
        except ValueError as exc:
            raise fail(str(exc)) from None
        if show_profile:
            typer.echo(json.dumps(cfg.task().to_dict(), indent=2))
            return
        from services.sim import service

        bus_cfg = bus_config(mode, listen, connect, zenoh_config, multicast)
        stop = bus.install_signal_handlers()
        try:
            service.run(cfg, bus_cfg, stop)
        except ConnectionError as exc:
            raise fail(str(exc)) from None

    @app.command("scripted-actor")
    def scripted_actor(
        run: Run = "default",
        actor: Annotated[str, typer.Option("--actor", help="Actor name (answers on act/<actor>/<worker>).")] = "expert",
        policy: Annotated[str, typer.Option("--policy", help="constant | pursuit (on privileged state).")] = "pursuit",
        constant: Annotated[str, typer.Option("--constant", help="Left,right wheel command of the constant policy.")] = "1,1",
        source: Annotated[str, typer.Option("--source", help="obs (answer observation batches) | emb (answer embeddings).")] = "obs",
        ident: Annotated[str, typer.Option("--id", help="Id of the liveliness token.")] = "scripted",
        latency_ms: Annotated[float, typer.Option("--latency-ms", help="Answer each batch this late (emulated remote latency).")] = 0.0,
        mode: Mode = None, listen: Listen = None, connect: Connect = None, zenoh_config: ZenohConfig = None,
        multicast: Multicast = None, log_level: LogLevel = "info",
    ) -> None:
        """A scripted actor that drives sim workers without the expert or student (tests, benchmarks)."""
        from common import bus
        from services.sim.scripted_actor import ActorConfig, run_actor

        setup_logging("scripted-actor", log_level)
        try:
            left, right = (float(v) for v in constant.split(","))
            cfg = ActorConfig(run=run, actor=actor, policy=policy, constant_action=(left, right), source=source,
                              ident=ident, latency_ms=latency_ms)
        except ValueError as exc:
            raise fail(f"bad scripted actor settings: {exc}") from None
        bus_cfg = bus_config(mode, listen, connect, zenoh_config, multicast)
        stop = bus.install_signal_handlers()
        try:
            run_actor(cfg, bus_cfg, stop)
        except ConnectionError as exc:
            raise fail(str(exc)) from None

    @app.command("sim-render")
    def sim_render(
        out: Annotated[Path, typer.Option("--out", help="Folder for ego.png and top.png.")] = Path("docs/img"),
        profile: Annotated[str, typer.Option("--profile", help="Task profile.")] = "paper",
        seed: Annotated[int, typer.Option("--seed", help="Run seed.")] = 0,
        episode: Annotated[int, typer.Option("--episode", help="Episode index.")] = 0,
        steps: Annotated[int, typer.Option("--steps", help="Pursuit steps to drive before the snapshot.")] = 20,
        top_px: Annotated[int, typer.Option("--top-px", help="Side of the top-down image.")] = 512,
    ) -> None:
        """Render an ego frame and a top-down frame of one episode to PNG (the README's pictures)."""
        from services.sim import snapshot

        try:
            paths = snapshot.write(out, profile, seed, episode, steps, top_px)
        except ValueError as exc:
            raise fail(str(exc)) from None
        for path in paths:
            typer.echo(str(path))

    @bench.command("sim")
    def bench_sim(
        envs: Annotated[int, typer.Option("--envs", help="Envs per worker.")] = 8,
        seconds: Annotated[float, typer.Option("--seconds", help="Timed seconds per measurement.")] = 5.0,
        image_px: Annotated[int, typer.Option("--image-px", help="Ego image side for the rendering figures.")] = 256,
        rounds: Annotated[int, typer.Option("--rounds", min=1, help="Alternating baseline/service rounds (median).")] = 2,
        latency_ms: Annotated[float, typer.Option("--latency-ms", help="Actor latency of the double-buffering rows.")] = 30.0,
        state_envs: Annotated[int, typer.Option("--state-envs", help="Envs of the extra state-only pair (amortised round trip).")] = 64,
        json_out: JsonOut = None,
    ) -> None:
        """Env steps/s (rendering and state-only, one core) and a zenoh sim worker vs the same loop in-process."""
        from services.bench import suite
        from services.bench import sim as bench_mod

        setup_logging("bench", "warning")
        result = bench_mod.run(envs=envs, seconds=seconds, image_px=image_px, rounds=rounds, latency_ms=latency_ms,
                                 state_envs=state_envs)
        typer.echo(suite.table(result["rows"]))
        ratio = result["ratio"]
        typer.echo(f"ratio: {ratio['value']:.3f} = {ratio['of']} / {ratio['against']}")
        for line in result.get("notes", []):
            typer.echo(line)
        suite.write_json(result, json_out)

    from services.bench import suite as _suite

    def _quick() -> dict:
        from services.bench import sim as bench_mod

        return bench_mod.run(envs=8, seconds=1.5, image_px=256, rounds=2)

    _suite.register("sim", _quick)
