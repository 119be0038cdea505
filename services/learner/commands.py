"""CLI of the learner package: `vlnav learner train|serve`, `vlnav student`, `vlnav bench learner`.

Heavy imports (torch) happen inside the command bodies so that `vlnav --help` stays fast.
"""

from __future__ import annotations

import json
import logging
import tempfile
from pathlib import Path
from typing import Annotated, Optional

import typer

from common.cli import (Connect, Listen, LogLevel, Mode, Multicast, Run, ZenohConfig, bus_config, fail,
                        setup_logging)

logger = logging.getLogger(__name__)

learner_app = typer.Typer(help="Behaviour cloning: offline from recordings (train) or online from the bus (serve).",
                          no_args_is_help=True)


def _hidden(value: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(v) for v in value.split(",") if v.strip())
    except ValueError:
        raise typer.BadParameter(f"--hidden must be comma-separated ints like 256,256, got {value!r}") from None
    return sizes


Hidden = Annotated[str, typer.Option("--hidden", help="Hidden layer widths, comma separated (empty: linear).")]
Device = Annotated[str, typer.Option("--device", help="Torch device: cpu, cuda, cuda:1.")]


@learner_app.command("train")
def train(
    data: Annotated[list[Path], typer.Option("--data", help="MCAP recordings or .npz files, or directories of them (repeatable).")],
    out: Annotated[Path, typer.Option("--out", help="Checkpoint directory to write (replaced atomically).")],
    epochs: Annotated[int, typer.Option(help="Passes over the training split.")] = 30,
    batch_size: Annotated[int, typer.Option(help="Samples per optimiser step.")] = 256,
    lr: Annotated[float, typer.Option(help="Initial Adam learning rate.")] = 1e-3,
    lr_schedule: Annotated[str, typer.Option(help="cosine | exponential | constant.")] = "cosine",
    hidden: Hidden = "256,256",
    val_fraction: Annotated[float, typer.Option(help="Fraction of episodes held out for validation.")] = 0.1,
    seed: Annotated[int, typer.Option(help="Seed of split, initialisation and batch order.")] = 0,
    standardize: Annotated[bool, typer.Option("--standardize/--no-standardize", help="Standardise inputs (fitted on the training split).")] = True,
    actor: Annotated[str, typer.Option(help="Actor whose recorded actions are the targets (MCAP).")] = "expert",
    outcomes: Annotated[Optional[list[str]], typer.Option("--outcome", help="Keep only episodes that ended so (repeatable, MCAP), e.g. success.")] = None,
    encoder_model: Annotated[Optional[str], typer.Option(help="Encoder model id, when the data does not name it.")] = None,
    task_profile: Annotated[str, typer.Option(help="Task profile of the demonstrations: paper | reference.")] = "paper",
    prompt_style: Annotated[str, typer.Option(help="Prompt style of the demonstrations: spatial | color-only.")] = "spatial",
    device: Device = "cpu",
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Show a progress bar.")] = True,
    threads: Annotated[int, typer.Option(help="Torch CPU threads (0: torch's default, all cores). One by default: on a "
                                              "busy host two contended threads were 16x slower than one.")] = 1,
    log_level: LogLevel = "info",
) -> None:
    """Train a BC policy offline; writes the checkpoint (with bc_loss.csv / bc_loss.png inside it)."""
    setup_logging("learner", log_level)
    import torch

    if threads:
        torch.set_num_threads(threads)
    from common import __version__
    from services.learner import data as data_mod
    from services.learner.checkpoint import CheckpointError, check_destination, save_checkpoint
    from services.learner.config import check_task_names
    from services.learner.train import TrainConfig, train_bc

    try:
        check_task_names(task_profile, prompt_style)
        check_destination(out)
        cfg = TrainConfig(hidden_sizes=_hidden(hidden), lr=lr, lr_schedule=lr_schedule, batch_size=batch_size,
                          epochs=epochs, val_fraction=val_fraction, seed=seed, standardize=standardize, device=device)
        ds = data_mod.load(data, actor=actor, outcomes=outcomes)
    except ValueError as exc:  # CheckpointError is a ValueError too
        raise fail(str(exc)) from None
    model_id = encoder_model or ds.model
    if not model_id:
        raise fail("the data does not name its encoder: pass --encoder-model")
    if encoder_model and ds.model and encoder_model != ds.model:
        raise fail(f"--encoder-model {encoder_model!r} but the data was encoded by {ds.model!r}")
    with tempfile.TemporaryDirectory() as curves:
        try:
            result = train_bc(ds.X, ds.Y, ds.episodes, cfg, out_dir=Path(curves), progress=progress)
        except ValueError as exc:
            raise fail(str(exc)) from None
        extra_files = {f.name: f.read_bytes() for f in Path(curves).iterdir()}
    meta = {
        "encoder_model_id": model_id, "embedding_kind": ds.kind,
        "task_profile": task_profile, "prompt_style": prompt_style,
        "vlnav_version": __version__, "policy_version": 0,
        "training_data": {**result.data_summary(), "files": ds.files, "actor": actor, "outcomes": outcomes,
                          **({"recording_stats": ds.extra["recording_stats"]} if "recording_stats" in ds.extra else {})},
    }
    try:
        save_checkpoint(out, result.model, meta, extra_files=extra_files)
    except CheckpointError as exc:
        raise fail(str(exc)) from None
    typer.echo(f"checkpoint {out}: {result.n_train} train / {result.n_val} validation samples, best epoch "
               f"{result.best_epoch}, val loss {result.best_val_loss}, {result.samples_per_s:.0f} samples/s; "
               f"loss curves {out / 'bc_loss.csv'}, {out / 'bc_loss.png'}")


@learner_app.command("serve")
def serve(
    run: Run,
    publish_every: Annotated[int, typer.Option(help="Publish a policy update every this many optimiser steps.")] = 500,
    max_steps: Annotated[int, typer.Option(help="Stop after this many steps (0: until stopped).")] = 0,
    idle_exit_s: Annotated[float, typer.Option(help="Stop when no sample came for this long (0: never).")] = 0.0,
    steps_per_sample: Annotated[float, typer.Option(help="Training budget in sample-uses per received sample (0: unlimited).")] = 4.0,
    buffer_rows: Annotated[int, typer.Option(help="Replay buffer capacity in samples.")] = 200_000,
    min_samples: Annotated[int, typer.Option(help="Samples needed before training starts.")] = 512,
    batch_size: Annotated[int, typer.Option(help="Samples per optimiser step.")] = 256,
    lr: Annotated[float, typer.Option(help="Initial Adam learning rate.")] = 1e-3,
    hidden: Hidden = "256,256",
    expert: Annotated[str, typer.Option(help="Actor whose actions are the targets.")] = "expert",
    task_profile: Annotated[str, typer.Option(help="Task profile of the run: paper | reference.")] = "paper",
    prompt_style: Annotated[str, typer.Option(help="Prompt style of the run: spatial | color-only.")] = "spatial",
    out: Annotated[Optional[Path], typer.Option(help="Also save the final policy as a checkpoint here.")] = None,
    ident: Annotated[str, typer.Option("--id", help="Service id.")] = "learner-0",
    device: Device = "cpu",
    mode: Mode = None, listen: Listen = None, connect: Connect = None, zenoh_config: ZenohConfig = None,
    multicast: Multicast = None, log_level: LogLevel = "info",
) -> None:
    """Learn online from the bus: join embeddings with expert actions, train, publish policy updates."""
    setup_logging("learner", log_level)
    from common import bus
    from services.learner import service
    from services.learner.checkpoint import check_destination
    from services.learner.config import LearnerConfig

    try:
        if out is not None:
            check_destination(out)
        cfg = LearnerConfig(run=run, expert_actor=expert, ident=ident, hidden_sizes=_hidden(hidden), lr=lr,
                            batch_size=batch_size, buffer_rows=buffer_rows, min_samples=min(min_samples, buffer_rows),
                            steps_per_sample=steps_per_sample, publish_every_steps=publish_every,
                            max_steps=max_steps, idle_exit_s=idle_exit_s, device=device, out=out,
                            task_profile=task_profile, prompt_style=prompt_style)
    except ValueError as exc:
        raise fail(str(exc)) from None
    bus_cfg = bus_config(mode, listen, connect, zenoh_config, multicast)
    stop = bus.install_signal_handlers()
    try:
        result = service.run(cfg, bus_cfg, stop)
    except ConnectionError as exc:
        raise fail(str(exc)) from None
    typer.echo(json.dumps({"published_versions": result.published_versions[-5:], **result.stats}, default=str))


def student(
    run: Run,
    checkpoint: Annotated[Optional[Path], typer.Option(help="Checkpoint directory to act with.")] = None,
    follow: Annotated[Optional[str], typer.Option(help="Run whose policy updates to follow (swapped in between steps).")] = None,
    actor: Annotated[str, typer.Option(help="Actor name of the answers.")] = "student",
    first_policy_timeout_s: Annotated[float, typer.Option(help="With --follow and no checkpoint: give up after this long without a policy (0: wait).")] = 0.0,
    ident: Annotated[str, typer.Option("--id", help="Service id.")] = "student-0",
    device: Device = "cpu",
    mode: Mode = None, listen: Listen = None, connect: Connect = None, zenoh_config: ZenohConfig = None,
    multicast: Multicast = None, log_level: LogLevel = "info",
) -> None:
    """The student actor: answer every embedding batch of the run with the BC policy's wheel commands."""
    setup_logging("student", log_level)
    from common import bus
    from services.learner import student as student_mod
    from services.learner.checkpoint import CheckpointError
    from services.learner.config import StudentConfig

    try:
        cfg = StudentConfig(run=run, checkpoint=checkpoint, follow=follow, actor=actor, ident=ident,
                            first_policy_timeout_s=first_policy_timeout_s, device=device)
    except ValueError as exc:
        raise fail(str(exc)) from None
    bus_cfg = bus_config(mode, listen, connect, zenoh_config, multicast)
    stop = bus.install_signal_handlers()
    try:
        stats = student_mod.run(cfg, bus_cfg, stop)
    except (CheckpointError, TimeoutError, ConnectionError) as exc:  # mismatch errors are CheckpointErrors
        raise fail(str(exc)) from None
    typer.echo(json.dumps(stats.__dict__, default=str))


def bench_learner(
    samples: Annotated[int, typer.Option(help="Offline training samples.")] = 10000,
    dim: Annotated[int, typer.Option(help="Embedding size (768: SigLIP base; 1152: So400M).")] = 768,
    epochs: Annotated[int, typer.Option(help="Offline epochs.")] = 2,
    online_s: Annotated[float, typer.Option(help="Seconds of simulated stream for the online lag (0: skip).")] = 10.0,
    workers: Annotated[int, typer.Option(help="Simulated sim workers.")] = 4,
    envs: Annotated[int, typer.Option(help="Envs per simulated worker.")] = 8,
    rate_hz: Annotated[float, typer.Option(help="Steps per second of each simulated worker.")] = 10.0,
    student_steps: Annotated[int, typer.Option(help="Lock-step batches through a student process (0: skip).")] = 200,
    json_path: Annotated[Optional[Path], typer.Option("--json", help="Write the result as JSON here.")] = None,
    log_level: LogLevel = "warning",
) -> None:
    """Training throughput offline (samples/s), the online learner's lag at a simulated pipeline rate, and the
    student's round trip against the policy's in-process time."""
    setup_logging("bench", log_level)
    from services.bench import suite
    from services.bench import learner as bench

    result = bench.run(samples=samples, dim=dim, epochs=epochs, online_s=online_s, workers=workers, envs=envs,
                       rate_hz=rate_hz, student_steps=student_steps)
    for row in result["rows"]:  # one table per kind of row: their columns differ
        typer.echo(suite.table([row]))
    r = result["ratio"]
    typer.echo(f"ratio: {r['value']:.3g} ({r['of']} / {r['against']}); load average {result['load_average']}")
    suite.write_json(result, json_path)


def register(app: typer.Typer, bench: typer.Typer) -> None:
    from services.bench import suite

    app.add_typer(learner_app, name="learner")
    app.command("student")(student)
    bench.command("learner")(bench_learner)

    def quick() -> dict:
        from services.bench import learner as bench_mod

        return bench_mod.run(samples=4000, dim=768, epochs=1, online_s=4.0, workers=2, envs=8, rate_hz=10.0,
                             student_steps=50)

    suite.register("learner", quick)
