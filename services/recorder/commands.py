"""CLI of the recorder: `vlnav record`, `vlnav replay`, `vlnav reencode`, `vlnav foxglove`, `vlnav bench record`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from common.cli import (Connect, Listen, LogLevel, Mode, Multicast, Run, ZenohConfig, bus_config, fail,
                        setup_logging)

Images = Annotated[str, typer.Option("--images", help="Camera channels: raw (RawImage rgb8) | png | none.")]
JsonOut = Annotated[Optional[Path], typer.Option("--json", help="Also write the result as JSON to this file.")]


def register(app: typer.Typer, bench: typer.Typer) -> None:
    @app.command()
    def record(
        run: Run,
        out: Annotated[Path, typer.Option("--out", help="Directory of the MCAP files (<run>_NNN.mcap).")],
        images: Images = "raw",
        raw_bus: Annotated[bool, typer.Option("--raw-bus/--no-raw-bus", help="Keep every bus payload byte for byte "
                                              "(needed by the dataset reader, replay, reencode).")] = True,
        compression: Annotated[str, typer.Option("--compression", help="zstd | lz4 | none.")] = "zstd",
        compression_level: Annotated[int, typer.Option("--compression-level", help="0 = library default; 1 is "
                                                       "fastest zstd.")] = 1,
        compression_threads: Annotated[int, typer.Option("--compression-threads", help="Extra compression "
                                                         "threads (0: on the writer thread).")] = 0,
        chunk_size_bytes: Annotated[int, typer.Option("--chunk-size-bytes", help="Target chunk size.")] = 4 * 1024 ** 2,
        flush_interval_s: Annotated[float, typer.Option("--flush-interval-s", help="Close a chunk at least this "
                                                        "often (bounds what a SIGKILL loses).")] = 2.0,
        max_file_bytes: Annotated[int, typer.Option("--max-file-bytes", help="Rotate at this size (0: never).")]
        = 2 * 1024 ** 3,
        max_file_episodes: Annotated[int, typer.Option("--max-file-episodes", help="Rotate after this many episode "
                                                       "ends (0: never).")] = 0,
        inbox_size: Annotated[int, typer.Option("--inbox-size", help="Samples buffered before backpressure.")] = 256,
        path_every_steps: Annotated[int, typer.Option("--path-every-steps", help="Path update period in the 3-D "
                                                      "scene (0: no paths).")] = 10,
        ident: Annotated[str, typer.Option("--id", help="Recorder id on the bus.")] = "recorder",
        priority: Annotated[str, typer.Option("--priority", help="CPU priority on shared cores: idle (runs in "
                                              "the sim's and encoder's idle time; Linux SCHED_IDLE) | low "
                                              "(nice 10) | normal.")] = "idle",
        mode: Mode = None, listen: Listen = None, connect: Connect = None, zenoh_config: ZenohConfig = None,
        multicast: Multicast = None, log_level: LogLevel = "info",
    ) -> None:
        """Record every topic of a run into MCAP files that Foxglove opens and the dataset reader trains from."""
        from common import bus
        from services.recorder import service
        from services.recorder.config import RecorderConfig, ViewConfig

        setup_logging("recorder", log_level)
        try:
            cfg = RecorderConfig(run=run, out_dir=str(out), compression=compression, chunk_size_bytes=chunk_size_bytes,
                                 compression_level=compression_level, compression_threads=compression_threads,
                                 flush_interval_s=flush_interval_s, max_file_bytes=max_file_bytes,
                                 max_file_episodes=max_file_episodes, inbox_size=inbox_size, ident=ident,
                                 priority=priority,
                                 view=ViewConfig(images=images, raw_bus=raw_bus, path_every_steps=path_every_steps))
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from None
        bus_cfg = bus_config(mode, listen, connect, zenoh_config, multicast)
        stop = bus.install_signal_handlers()
        try:
            result = service.run(cfg, bus_cfg, stop)
        except (ConnectionError, FileExistsError) as exc:
            raise fail(str(exc)) from None
        typer.echo(json.dumps({"files": result["files"], "received": result["received"]}, indent=1))

    @app.command()
    def replay(
        file: Annotated[list[Path], typer.Argument(help="Recorded MCAP file(s), played in the order given.")],
        rate: Annotated[str, typer.Option("--rate", help="Speed against the recording (1.0 = as recorded) or max.")]
        = "1.0",
        what: Annotated[str, typer.Option("--what", help="obs (observation batches) | all (every bus topic).")]
        = "obs",
        run: Annotated[Optional[str], typer.Option("--run", help="Publish under this run's keys instead of the "
                                                   "recorded one (payloads are unchanged).")] = None,
        route: Annotated[Optional[str], typer.Option("--route", help="Re-route observation batches to this encoder "
                                                     "id (the recorded route names a replica that may be gone).")]
        = None,
        wait_subscribers_s: Annotated[float, typer.Option("--wait-subscribers-s", help="Wait this long for a "
                                                          "subscriber before the first batch.")] = 5.0,
        mode: Mode = None, listen: Listen = None, connect: Connect = None, zenoh_config: ZenohConfig = None,
        multicast: Multicast = None, log_level: LogLevel = "info",
    ) -> None:
        """Publish recorded observation batches back onto the bus, byte for byte."""
        from common import bus
        from services.recorder import replay as replay_mod
        from common.dataset import RecordingError

        setup_logging("replay", log_level)
        try:
            cfg = replay_mod.ReplayConfig(files=tuple(str(f) for f in file), rate=replay_mod.parse_rate(rate),
                                          what=what, run=run, route=route, wait_subscribers_s=wait_subscribers_s)
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from None
        bus_cfg = bus_config(mode, listen, connect, zenoh_config, multicast)
        stop = bus.install_signal_handlers()
        try:
            result = replay_mod.run(cfg, bus_cfg, stop)
        except (ConnectionError, RecordingError) as exc:
            raise fail(str(exc)) from None
        typer.echo(json.dumps(result, indent=1))

    @app.command()
    def reencode(
        file: Annotated[list[Path], typer.Argument(help="Recorded MCAP file(s) with images (pixels mode).")],
        model: Annotated[str, typer.Option("--model", help="Encoder model: tiny-siglip | tiny-clip | tiny-vilt | "
                                           "a hub id.")],
        out: Annotated[Path, typer.Option("--out", help="MCAP file to write (never overwritten).")],
        kind: Annotated[str, typer.Option("--kind", help="joint | image | text embedding.")] = "joint",
        device: Annotated[str, typer.Option("--device", help="cpu | cuda | auto.")] = "auto",
        dtype: Annotated[str, typer.Option("--dtype", help="float32 | float16 | bfloat16 | auto.")] = "auto",
        images: Images = "none",
        log_level: LogLevel = "info",
    ) -> None:
        """Write the same demonstrations with embeddings of another model (one set of demos, several encoders)."""
        from services.stack import reencode as reencode_mod
        from common.dataset import RecordingError

        setup_logging("reencode", log_level)
        try:
            cfg = reencode_mod.ReencodeConfig(files=tuple(str(f) for f in file), model=model, out=str(out),
                                              kind=kind, device=device, dtype=dtype, images=images)
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from None
        try:
            result = reencode_mod.run(cfg)
        except (RecordingError, FileExistsError) as exc:
            raise fail(str(exc)) from None
        typer.echo(json.dumps(result, indent=1))

    @app.command()
    def foxglove(
        run: Run,
        port: Annotated[int, typer.Option("--port", help="WebSocket port.")] = 8765,
        host: Annotated[str, typer.Option("--host", help="Address to bind (0.0.0.0 for other machines).")]
        = "127.0.0.1",
        images: Images = "raw",
        mode: Mode = None, listen: Listen = None, connect: Connect = None, zenoh_config: ZenohConfig = None,
        multicast: Multicast = None, log_level: LogLevel = "info",
    ) -> None:
        """Serve a live run to the Foxglove app (Open connection -> Foxglove WebSocket -> ws://HOST:PORT)."""
        from common import bus
        from services.recorder import foxglove_live
        from services.recorder.config import LiveConfig, ViewConfig

        setup_logging("foxglove", log_level)
        try:
            cfg = LiveConfig(run=run, host=host, port=port, view=ViewConfig(images=images, raw_bus=False))
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from None
        bus_cfg = bus_config(mode, listen, connect, zenoh_config, multicast)
        stop = bus.install_signal_handlers()
        try:
            foxglove_live.run(cfg, bus_cfg, stop)
        except (ConnectionError, OSError) as exc:
            raise fail(str(exc)) from None

    @bench.command("record")
    def bench_record(
        envs: Annotated[int, typer.Option("--envs", min=1, help="Envs per step (rendered 256x256 frames).")] = 8,
        steps: Annotated[int, typer.Option("--steps", min=10, help="Steps per phase.")] = 150,
        rounds: Annotated[int, typer.Option("--rounds", min=1, help="Recording phases, each between two phases without; the ratio is the median over them.")] = 5,
        images: Images = "raw",
        priority: Annotated[str, typer.Option("--priority", help="The recorder's CPU priority: idle | low | "
                                              "normal (as `vlnav record --priority`).")] = "idle",
        json_out: JsonOut = None,
    ) -> None:
        """Recording throughput (MB/s, frames/s) and env steps/s with a recorder on vs off, in the same run."""
        from services.bench import suite
        from services.bench import recorder as bench_mod

        setup_logging("bench", "warning")
        from services.recorder.config import PRIORITIES

        if priority not in PRIORITIES:
            raise typer.BadParameter(f"--priority must be one of {PRIORITIES}, got {priority!r}")
        result = bench_mod.run(envs=envs, steps=steps, rounds=rounds, images=images, priority=priority)
        typer.echo(suite.table(result["rows"]))
        r = result["ratio"]
        typer.echo(f"ratio ({r['of']} / {r['against']}): {r['value']:.3f}; per round "
                   + ", ".join(f"{x:.3f}" for x in r["rounds"]) + "; "
                   f"1-min load average {result['load_average_1min']} on {suite.machine()['cpus']} CPUs; "
                   f"driver CPU per step on/off: {result['driver_cpu_ratio_on_off']:.3f}")
        suite.write_json(result, json_out)

    from services.bench import suite

    suite.register("record", _quick_bench)


def _quick_bench() -> dict:
    from services.bench import recorder as bench_mod

    return bench_mod.run(envs=4, steps=60, rounds=1, images="raw")
