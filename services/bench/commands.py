"""`vlnav bench` (all benchmarks) and `vlnav bench transport`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from services.bench import suite

JsonOut = Annotated[Optional[Path], typer.Option("--json", help="Also write the result as JSON to this file.")]


def register(app: typer.Typer, bench: typer.Typer) -> None:
    @bench.callback()
    def run_all(
        ctx: typer.Context,
        json_out: Annotated[Path, typer.Option("--json", help="Where to write every result as one JSON.")]
        = Path("runs/bench/bench.json"),
        markdown: Annotated[Path, typer.Option("--markdown", help="Where to write the Markdown table.")]
        = Path("runs/bench/bench.md"),
        only: Annotated[Optional[str], typer.Option("--only", help="Comma-separated subset, e.g. transport,sim.")]
        = None,
    ) -> None:
        """Run every benchmark with short settings; one JSON and one Markdown table."""
        if ctx.invoked_subcommand is not None:
            return
        from common.cli import setup_logging

        setup_logging("bench", "warning")
        names = [n.strip() for n in only.split(",")] if only else list(suite.SUITE)
        unknown = [n for n in names if n not in suite.SUITE]
        if unknown:
            raise typer.BadParameter(f"unknown benchmark(s) {unknown}; known: {sorted(suite.SUITE)}")
        results, sections = {}, [f"# vlnav bench\n\nMachine: `{json.dumps(suite.machine())}`\n"]
        for name in names:
            typer.echo(f"== bench {name}", err=True)
            result = suite.SUITE[name]()
            results[name] = result
            ratio = result.get("ratio", {})
            sections.append(f"## {name}\n\n{suite.table(result.get('rows', []))}\n\n"
                            f"ratio: **{ratio.get('value', float('nan')):.3f}** = {ratio.get('of', '?')} / "
                            f"{ratio.get('against', '?')}\n")
            typer.echo(sections[-1])
        suite.write_json({"results": results}, json_out)
        markdown.parent.mkdir(parents=True, exist_ok=True)
        markdown.write_text("\n".join(sections))
        typer.echo(f"wrote {json_out} and {markdown}", err=True)

    @bench.command("transport")
    def transport(
        n: Annotated[int, typer.Option("--n", min=10, help="Timed round trips per payload.")] = 1000,
        shared_memory: Annotated[bool, typer.Option("--shm/--no-shm", help="Zenoh shared memory.")] = True,
        json_out: JsonOut = None,
    ) -> None:
        """Zenoh round trip (p50, p99) between two processes vs a multiprocessing Pipe, 64 B and 8 frames."""
        from services.bench import transport as transport_mod

        result = transport_mod.run(n=n, warmup=max(10, n // 10), shared_memory=shared_memory)
        typer.echo(suite.table(result["rows"]))
        typer.echo(f"ratio (zenoh p50 / pipe p50, obs batch): {result['ratio']['value']:.2f}")
        suite.write_json(result, json_out)

    @bench.command("pipeline")
    def pipeline(
        workers: Annotated[str, typer.Option("--workers", help="Sim worker counts to run, comma separated.")] = "1,2,4",
        envs: Annotated[int, typer.Option("--envs", min=1, help="Envs per sim worker (32: per-batch costs spread over more frames).")] = 32,
        model: Annotated[str, typer.Option("--model", help="Encoder model (tiny-siglip offline).")] = "tiny-siglip",
        profile: Annotated[str, typer.Option("--profile", help="Task profile.")] = "paper",
        seconds: Annotated[float, typer.Option("--seconds", min=1.0, help="Timed seconds per measurement.")] = 10.0,
        warmup_s: Annotated[float, typer.Option("--warmup-s", min=0.0, help="Untimed seconds first.")] = 4.0,
        max_wait_ms: Annotated[float, typer.Option("--max-wait-ms", help="Encoder batching deadline.")] = 5.0,
        threads: Annotated[int, typer.Option("--threads", min=1, help="Encoder torch threads (alone and served).")]
        = 1,
        log_dir: Annotated[Optional[Path], typer.Option("--log-dir", help="Service logs (default: a temp dir).")]
        = None,
        json_out: JsonOut = None,
    ) -> None:
        """End-to-end env steps/s (sim -> encoder -> student -> sim) against the parts alone; stage latency."""
        from common.cli import setup_logging
        from services.bench import pipeline as pipeline_mod

        setup_logging("bench", "warning")
        try:
            counts = tuple(sorted({int(w) for w in workers.split(",")}))
        except ValueError:
            raise typer.BadParameter(f"--workers must be comma-separated integers, got {workers!r}") from None
        if not counts or counts[0] < 1:
            raise typer.BadParameter(f"--workers must be positive, got {workers!r}")
        result = pipeline_mod.run(model=model, workers=counts, envs=envs, seconds=seconds, warmup_s=warmup_s,
                                  profile=profile, max_wait_ms=max_wait_ms, threads=threads,
                                  log_dir=log_dir)
        typer.echo(pipeline_mod.render(result))
        suite.write_json(result, json_out)

    suite.register("transport", _quick_transport)
    suite.register("pipeline", _quick_pipeline)


def _quick_pipeline() -> dict:
    from services.bench import pipeline as pipeline_mod

    return pipeline_mod.quick()


def _quick_transport() -> dict:
    from services.bench import transport as transport_mod

    return transport_mod.quick()
