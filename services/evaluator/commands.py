"""CLI of the evaluator: `vlnav evaluate`, `vlnav pipeline`, `vlnav probe spatial`, `vlnav compare`."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Annotated, Optional

import typer

from common.cli import (Connect, Listen, LogLevel, Mode, Multicast, ZenohConfig, bus_config, fail,
                        setup_logging)

log = logging.getLogger(__name__)

probe_app = typer.Typer(help="Probes of what an encoder's embeddings hold (the paper's Table 1).",
                        no_args_is_help=True)


def _progress():
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn,
                               TimeElapsedColumn)

    return Progress(SpinnerColumn(), TextColumn("[progress.description]{task.description}"), BarColumn(),
                    MofNCompleteColumn(), TimeElapsedColumn(), transient=False)


def register(app: typer.Typer, bench: typer.Typer) -> None:
    app.command("evaluate")(evaluate_cmd)
    app.command("pipeline")(pipeline_cmd)
    app.command("compare")(compare_cmd)
    probe_app.command("spatial")(probe_spatial_cmd)
    app.add_typer(probe_app, name="probe")


# --- vlnav evaluate ------------------------------------------------------------------------------


def evaluate_cmd(
    driver: Annotated[str, typer.Option("--driver", help="student | expert")] = "student",
    checkpoint: Annotated[str, typer.Option("--checkpoint", help="BC checkpoint for an embedded student.")] = "",
    episodes: Annotated[int, typer.Option("--episodes", help="Episodes 0..N-1 are evaluated.")] = 100,
    seed: Annotated[int, typer.Option("--seed", help="Evaluation seed (same for every policy compared).")] = 1000,
    profile: Annotated[str, typer.Option("--profile", help="Task profile: paper | reference.")] = "paper",
    prompt_style: Annotated[str, typer.Option("--prompt-style", help="spatial | color-only.")] = "spatial",
    model: Annotated[str, typer.Option("--model", help="Encoder of an embedded student.")] = "tiny-siglip",
    kind: Annotated[str, typer.Option("--kind", help="Embedding of an embedded encoder: joint | image | text.")] = "joint",
    expert_policy: Annotated[str, typer.Option("--expert-policy", help="Embedded expert: ppo (the paper's, checkpoint in the repo) | pursuit.")] = "ppo",
    workers: Annotated[int, typer.Option("--workers", help="Embedded sim workers.")] = 2,
    envs: Annotated[int, typer.Option("--envs", help="Envs per embedded sim worker.")] = 4,
    embedded: Annotated[str, typer.Option("--embedded", help="auto: start services only if no sim worker of the "
                                                              "run is alive; always; never.")] = "auto",
    timeout_s: Annotated[float, typer.Option("--timeout-s", help="Give up after this long.")] = 900.0,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="Write summary and records here.")] = None,
    logs: Annotated[Path, typer.Option("--logs", help="Log folder of embedded services.")] = Path("runs/evaluate/logs"),
    run: Annotated[str, typer.Option("--run", envvar="VLNAV_RUN", help="Run name.")] = "eval",
    mode: Mode = None, listen: Listen = None, connect: Connect = None, zenoh_config: ZenohConfig = None,
    multicast: Multicast = None, log_level: LogLevel = "warning",
) -> None:
    """Evaluate one policy on episodes 0..N-1 of a seed; starts sims and the actor itself when none run."""
    from common import bus
    from services.evaluator.config import EvalConfig
    from services.stack.launcher import Launcher, hub_session
    from services.evaluator.metrics import summarize
    from services.evaluator.service import EvaluationError
    from services.stack.evaluate import evaluate

    setup_logging("evaluate", log_level)
    try:
        cfg = EvalConfig(run=run, driver=driver, episodes=episodes, seed=seed, profile=profile,
                         prompt_style=prompt_style, checkpoint=checkpoint, model=model, emb_kind=kind,
                         expert_policy=expert_policy, workers=workers, envs=envs, timeout_s=timeout_s,
                         embedded=embedded)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    bus_cfg = bus_config(mode, listen, connect, zenoh_config, multicast)
    stop = bus.install_signal_handlers()
    need_embedded = cfg.embedded == "always"
    try:
        if cfg.embedded == "auto":
            with bus.open_session(bus_cfg) as session:
                need_embedded = not bus.alive(session, cfg.run, "sim", timeout_s=1.0)
        with _progress() as progress:
            task = progress.add_task(f"evaluate {driver}", total=episodes)

            def show(done: int, total: int, ok: int) -> None:
                progress.update(task, completed=done, description=f"evaluate {driver} ({ok}/{done} succeeded)")

            if need_embedded:
                with hub_session() as (session, hub), Launcher(logs, hub) as launcher:
                    records = evaluate(session, dataclasses.replace(cfg, embedded="always"), stop, launcher, show)
            else:
                with bus.open_session(bus_cfg) as session:
                    records = evaluate(session, dataclasses.replace(cfg, embedded="never"), stop, None, show)
    except (EvaluationError, ConnectionError) as exc:
        raise fail(str(exc)) from None
    summary = summarize(records)
    typer.echo(_summary_line(driver, summary))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps({"config": dataclasses.asdict(cfg), "summary": summary, "records": records},
                                       indent=2))
        typer.echo(f"wrote {json_out}")


def _summary_line(label: str, s: dict) -> str:
    lo, hi = s["success_ci95"]
    st = s["steps_success"]
    steps = "-" if not st["n"] else f"{st['mean']:.1f} ({st['min']:.0f}-{st['max']:.0f})"
    return (f"{label}: success {100 * s['success_rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] "
            f"({s['successes']}/{s['n']}), steps over successes {steps}, return {s['return']['mean']:.2f}, "
            f"failures {s['failures']}")


# --- vlnav pipeline ------------------------------------------------------------------------------


def pipeline_cmd(
    model: Annotated[str, typer.Option("--model", help="Encoder: tiny-siglip (offline) or a hub id / local dir, "
                                                       "e.g. google/siglip-so400m-patch14-384.")] = "tiny-siglip",
    profile: Annotated[str, typer.Option("--profile", help="Task profile: paper | reference.")] = "paper",
    train_episodes: Annotated[int, typer.Option("--train-episodes", help="Expert demonstrations.")] = 40,
    eval_episodes: Annotated[int, typer.Option("--eval-episodes", help="Evaluation episodes per policy.")] = 30,
    out: Annotated[Path, typer.Option("--out", help="Run directory.")] = Path("runs/pipeline"),
    controls: Annotated[bool, typer.Option("--controls/--no-controls",
                                           help="Also train and evaluate text-only, image-only and colour-only "
                                                "students.")] = True,
    expert_policy: Annotated[str, typer.Option("--expert-policy", help="ppo (the paper's, checkpoint in the repo) | pursuit.")] = "ppo",
    expert_checkpoint: Annotated[str, typer.Option("--expert-checkpoint", help="PPO weights.")] = "",
    workers: Annotated[int, typer.Option("--workers", help="Sim workers.")] = 2,
    envs: Annotated[int, typer.Option("--envs", help="Envs per sim worker (0: every episode of a stage at once, "
                                                     "at most 16).")] = 0,
    epochs: Annotated[int, typer.Option("--epochs", help="BC epochs.")] = 30,
    train_seed: Annotated[int, typer.Option("--train-seed")] = 0,
    eval_seed: Annotated[int, typer.Option("--eval-seed")] = 1000,
    log_level: LogLevel = "warning",
) -> None:
    """The whole experiment on this machine: demonstrations (MCAP), BC, evaluation of student and expert on the
    same seeds, controls, report. Every service runs as its own process on a peer mesh (no router)."""
    from common import bus
    from services.evaluator.config import PipelineConfig
    from services.stack.pipeline import Pipeline, PipelineError, StageUI

    setup_logging("pipeline", log_level)
    try:
        cfg = PipelineConfig(out=str(out), model=model, profile=profile, train_episodes=train_episodes,
                             eval_episodes=eval_episodes, train_seed=train_seed, eval_seed=eval_seed,
                             expert_policy=expert_policy, expert_checkpoint=expert_checkpoint, workers=workers,
                             envs=envs, epochs=epochs, controls=controls)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    stop = bus.install_signal_handlers()
    try:
        with _progress() as progress:
            paths = Pipeline(cfg, stop, StageUI(progress)).execute()
    except PipelineError as exc:
        raise fail(str(exc)) from None
    doc = json.loads(paths["report_json"].read_text())
    for label, pol in doc["policies"].items():
        typer.echo(_summary_line(label, pol["summary"]))
    typer.echo(f"wall time {doc['extras']['wall_time_s']:.0f} s; report: {paths['report_md']}")


# --- vlnav compare -------------------------------------------------------------------------------


def compare_cmd(
    models: Annotated[str, typer.Option("--models", help="Comma-separated encoders.")] = "tiny-siglip,tiny-clip,tiny-vilt",
    profile: Annotated[str, typer.Option("--profile")] = "paper",
    train_episodes: Annotated[int, typer.Option("--train-episodes")] = 40,
    eval_episodes: Annotated[int, typer.Option("--eval-episodes")] = 30,
    out: Annotated[Path, typer.Option("--out", help="Run directory.")] = Path("runs/compare"),
    demos: Annotated[Optional[Path], typer.Option("--demos", help="Reuse this recording of expert "
                                                                  "demonstrations instead of collecting one.")] = None,
    workers: Annotated[int, typer.Option("--workers")] = 2,
    envs: Annotated[int, typer.Option("--envs", help="Envs per sim worker (0: automatic).")] = 0,
    epochs: Annotated[int, typer.Option("--epochs")] = 30,
    log_level: LogLevel = "warning",
) -> None:
    """One set of demonstrations re-encoded per model, one BC per model, the same evaluation seeds; table + chart."""
    from common import bus
    from services.stack.compare import compare
    from services.evaluator.config import PipelineConfig
    from services.stack.pipeline import PipelineError, StageUI

    setup_logging("compare", log_level)
    names = [m.strip() for m in models.split(",") if m.strip()]
    if not names:
        raise typer.BadParameter(f"--models needs at least one model, got {models!r}")
    try:
        cfg = PipelineConfig(out=str(out), model=names[0], profile=profile, train_episodes=train_episodes,
                             eval_episodes=eval_episodes, workers=workers, envs=envs, epochs=epochs, controls=False)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    stop = bus.install_signal_handlers()
    try:
        with _progress() as progress:
            paths = compare(cfg, names, stop, StageUI(progress), demos)
    except PipelineError as exc:
        raise fail(str(exc)) from None
    typer.echo(paths["comparison_md"].read_text())


# --- vlnav probe spatial -------------------------------------------------------------------------


def probe_spatial_cmd(
    model: Annotated[str, typer.Option("--model", help="Encoder (tiny-siglip, tiny-clip, tiny-vilt or a hub id).")] = "tiny-siglip",
    configs: Annotated[int, typer.Option("--configs", help="Reference images (each with a same- and a "
                                                           "different-cell partner).")] = 45,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/probe"),
    log_level: LogLevel = "warning",
) -> None:
    """The paper's Table 1: cosine distances of joint embeddings, same versus different 3x3 grid cell."""
    from services.stack.probe import ProbeError, run_probe

    setup_logging("probe", log_level)
    try:
        paths = run_probe(model, configs, seed, out)
    except ProbeError as exc:
        raise fail(str(exc)) from None
    typer.echo(paths["spatial_probe_md"].read_text())
