"""`vlnav encoder` (one encoder replica) and `vlnav bench encoder`."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path
from typing import Annotated, Optional

import typer

from common.cli import (Connect, Listen, LogLevel, Mode, Multicast, Run, ZenohConfig, bus_config, fail,
                        setup_logging)

JsonOut = Annotated[Optional[Path], typer.Option("--json", help="Also write the result as JSON to this file.")]
Model = Annotated[str, typer.Option("--model", help="tiny-siglip | tiny-clip | tiny-vilt | so400m-random | checkpoint dir | cached hub id.")]
Device = Annotated[str, typer.Option("--device", help="auto | cpu | cuda | cuda:N.")]
Dtype = Annotated[Optional[str], typer.Option("--dtype", help="float32 | float16 | bfloat16 (default: float32 on CPU, float16 on GPU).")]
Kind = Annotated[str, typer.Option("--kind", help="joint (image + text) | image | text.")]
Preprocess = Annotated[str, typer.Option("--preprocess", help="auto | torch | processor: image preprocessing.")]
Graph = Annotated[str, typer.Option("--graph", help="auto | trace | eager: the image tower traced with torch.jit "
                                    "(checked against eager at load; auto: on a CPU) or run op by op.")]
MaxBatch = Annotated[int, typer.Option("--max-batch", help="A batch closes at this many images ...")]
MaxWait = Annotated[float, typer.Option("--max-wait-ms", help="... or this long after its first request.")]
Threads = Annotated[int, typer.Option("--threads", help="torch CPU threads (0: torch's default).")]


def default_ident() -> str:
    """enc-<host>-<pid>: unique per process, a valid key chunk."""
    host = "".join(c if c.isalnum() or c in "-_." else "-" for c in socket.gethostname())[:40] or "host"
    return f"enc-{host}-{os.getpid()}"


def register(app: typer.Typer, bench: typer.Typer) -> None:
    @app.command("encoder")
    def encoder(
        run: Run = "default",
        model: Model = "tiny-siglip",
        max_batch: MaxBatch = 32,
        max_wait_ms: MaxWait = 5.0,
        device: Device = "auto",
        dtype: Dtype = None,
        kind: Kind = "joint",
        preprocess: Preprocess = "auto",
        graph: Graph = "auto",
        threads: Threads = 0,
        ident: Annotated[str, typer.Option("--id", help="Replica id on the bus (default enc-<host>-<pid>).")] = "",
        inbox_batches: Annotated[int, typer.Option("--inbox-batches", help="Obs batches queued before delivery blocks.")] = 64,
        mode: Mode = None, listen: Listen = None, connect: Connect = None, zenoh_config: ZenohConfig = None,
        multicast: Multicast = None, log_level: LogLevel = "info",
    ) -> None:
        """Run an encoder replica: batch the observation batches routed to it, publish their embeddings."""
        from common import bus
        from services.encoder.config import EncoderConfig

        setup_logging("encoder", log_level)
        try:
            cfg = EncoderConfig(run=run, ident=ident or default_ident(), model=model, kind=kind, device=device,
                                dtype=dtype, preprocess=preprocess, graph=graph, max_batch=max_batch,
                                max_wait_ms=max_wait_ms, threads=threads, inbox_batches=inbox_batches)
        except ValueError as exc:
            raise fail(str(exc)) from None
        from services.encoder import service
        from services.encoder.backends import ModelUnavailableError

        bus_cfg = bus_config(mode, listen, connect, zenoh_config, multicast)
        stop = bus.install_signal_handlers()
        try:
            encoder_obj = service.open_encoder(cfg)  # before the bus: a missing model fails at once
        except (ModelUnavailableError, ValueError) as exc:
            raise fail(str(exc)) from None
        try:
            service.run(cfg, bus_cfg, stop, encoder=encoder_obj)
        except ConnectionError as exc:
            raise fail(str(exc)) from None

    @bench.command("encoder")
    def bench_encoder(
        model: Model = "tiny-siglip",
        max_batch: MaxBatch = 32,
        max_wait_ms: MaxWait = 5.0,
        device: Device = "cpu",
        dtype: Dtype = None,
        preprocess: Preprocess = "auto",
        graph: Graph = "auto",
        threads: Annotated[int, typer.Option("--threads", help="torch CPU threads for raw and service (0: torch's default; the CPU default 1 keeps 2-core figures stable).")] = -1,
        producers: Annotated[int, typer.Option("--producers", help="K stand-in sim workers feeding the service.")] = 2,
        envs: Annotated[int, typer.Option("--envs", help="Images per obs batch of each producer.")] = 16,
        batches: Annotated[int, typer.Option("--batches", help="Obs batches each producer sends in the measured round.")] = 200,
        window: Annotated[int, typer.Option("--window", help="Unanswered obs batches per producer.")] = 2,
        image_px: Annotated[int, typer.Option("--image-px", help="Side of the square camera images.")] = 256,
        raw_s: Annotated[float, typer.Option("--raw-s", help="Seconds of raw timing per batch size.")] = 1.5,
        replicas: Annotated[int, typer.Option("--replicas", help="Encoder replicas serving the producers.")] = 1,
        rounds: Annotated[int, typer.Option("--rounds", help="Service rounds, each between raw measurements; the ratio is their median.")] = 3,
        as_json: JsonOut = None,
        log_level: LogLevel = "warning",
    ) -> None:
        """Raw in-process images/s at batch sizes 1..B, service images/s under K producers, histogram, ratio."""
        from services.bench import suite
        from services.bench import encoder as bench_mod
        from services.encoder.backends import ModelUnavailableError

        setup_logging("bench-encoder", log_level)
        try:
            params = bench_mod.BenchParams(model=model, max_batch=max_batch, max_wait_ms=max_wait_ms, device=device,
                                           dtype=dtype, preprocess=preprocess, graph=graph, threads=threads,
                                           producers=producers,
                                           envs=envs, batches=batches, window=window, image_px=image_px,
                                           raw_s=raw_s, replicas=replicas, rounds=rounds)
            result = bench_mod.run_bench(params)
        except (ModelUnavailableError, ValueError, RuntimeError) as exc:
            raise fail(str(exc)) from None
        typer.echo(bench_mod.render(result))
        suite.write_json(result, as_json)

    from services.bench import suite

    def _quick() -> dict:
        from services.bench import encoder as bench_mod

        return bench_mod.run_bench(bench_mod.BenchParams(batches=100, raw_s=0.8, rounds=2))

    suite.register("encoder", _quick)
