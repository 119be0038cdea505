"""`vlnav evaluate`: options from its config (services/stack/config.py)."""

from __future__ import annotations

import json
from typing import Any

import typer

from vlnav.common.cli import Command, Invocation
from vlnav.common.config import to_dict
from vlnav.common.outputs import output_dir, output_file
from vlnav.services.stack.config import EvalConfig


def summary_line(label: str, s: dict[str, Any]) -> str:
    lo, hi = s["success_ci95"]
    st = s["steps_success"]
    steps = "-" if not st["n"] else f"{st['mean']:.1f} ({st['min']:.0f}-{st['max']:.0f})"
    return (
        f"{label}: success {100 * s['success_rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] "
        f"({s['successes']}/{s['n']}), steps over successes {steps}, return {s['return']['mean']:.2f}, "
        f"failures: {failures_text(s['failures'])}"
    )


def failures_text(failures: dict[str, int]) -> str:
    """The failure counts as words, e.g. "wrong sphere 3, out of bounds 27, timeout 0"."""
    return ", ".join(f"{kind.replace('_', ' ')} {n}" for kind, n in failures.items())


def evaluate(cfg: EvalConfig, inv: Invocation) -> None:
    """Evaluate one policy on episodes 0..N-1 of a seed; starts sims and the actor itself when none run.

    Stopped by a signal, it writes the summary and the JSON of the episodes that ended, marked partial, and
    exits 0 (1 if none had ended)."""
    import dataclasses

    from vlnav.common import bus
    from vlnav.common.errors import RuntimeFailure
    from vlnav.common.progress import track
    from vlnav.services.evaluator import progress_of, summarize
    from vlnav.services.stack.evaluate import EvaluationStopped, check_embedded
    from vlnav.services.stack.evaluate import evaluate as run_evaluation
    from vlnav.services.stack.launcher import Launcher, hub_session

    assert inv.bus is not None
    if cfg.json_out is not None:
        output_file(cfg.json_out, "--json")  # before the episodes, whose results it must keep
    need_embedded = cfg.embedded == "always"
    if cfg.embedded == "auto":
        # Nobody at the endpoint is the usual answer here (it means: start the services embedded).
        with bus.open_session(inv.bus, alone_ok=True) as session:
            need_embedded = not bus.alive(session, cfg.run, "sim", timeout_s=1.0)
    if need_embedded:
        # A missing or broken checkpoint is one line before anything is made or shown (the stack checks it
        # again when it starts, for the pipeline's sake: a checkpoint read twice costs milliseconds).
        check_embedded(cfg)
        output_dir(cfg.out)  # its logs and configs
    with track(f"evaluate {cfg.driver}", total=cfg.episodes, unit="episodes") as stage:
        show = progress_of(stage)  # a bar on a terminal, plain progress lines in a log
        partial = ""
        try:
            if need_embedded:
                with (
                    hub_session() as (session, hub),
                    Launcher(cfg.out / "logs", hub, config_dir=cfg.out / "configs") as launcher,
                ):
                    records = run_evaluation(
                        session, dataclasses.replace(cfg, embedded="always"), inv.stop, launcher, show
                    )
            else:
                with bus.open_session(inv.bus) as session:
                    records = run_evaluation(session, dataclasses.replace(cfg, embedded="never"), inv.stop, None, show)
        except EvaluationStopped as exc:
            records, partial = exc.records, str(exc)
    if partial and not records:
        raise RuntimeFailure(f"{partial}: nothing to summarise")
    summary = summarize(records)
    typer.echo(summary_line(cfg.driver, summary) + (f" [partial: {partial}]" if partial else ""))
    if cfg.json_out is not None:
        cfg.json_out.parent.mkdir(parents=True, exist_ok=True)
        doc = {"config": to_dict(cfg), "partial": bool(partial), "summary": summary, "records": records}
        if partial:
            doc["stopped"] = partial
        cfg.json_out.write_text(json.dumps(doc, indent=2))
        typer.echo(f"wrote {cfg.json_out}")


COMMANDS = (Command("evaluate", EvalConfig, evaluate, log_level="warning"),)
