"""`vlnav expert evaluate`: it starts `vlnav expert serve` and `vlnav sim` processes (with --bus), so it
belongs to the orchestration; its settings are the expert's (services/expert/config.py: ExpertEvalConfig)."""

from __future__ import annotations

import json

import typer

from vlnav.common.cli import Command, Invocation
from vlnav.common.errors import RuntimeFailure
from vlnav.common.outputs import output_file
from vlnav.services.expert import ExpertEvalConfig


def evaluate(cfg: ExpertEvalConfig, inv: Invocation) -> None:
    from vlnav.services.experiments import expert_eval
    from vlnav.services.stack.launcher import LaunchError

    if cfg.json_out is not None:
        output_file(cfg.json_out, "--json")  # before the episodes, whose results it must keep
    try:
        if cfg.over_bus:
            results = expert_eval.run_over_bus(cfg, cfg.log_dir, stop=inv.stop)
        else:
            results = expert_eval.run_in_process(cfg)
    except (LaunchError, TimeoutError) as exc:
        raise RuntimeFailure(str(exc)) from None
    if inv.stop.is_set():
        raise RuntimeFailure(f"stopped after {len(results)} of {cfg.episodes} episodes")
    summary = {
        "profile": cfg.profile,
        "policy": cfg.policy,
        "sample": cfg.sample,
        "spawn": cfg.spawn,
        "seed": cfg.seed,
        "via": "bus" if cfg.over_bus else "in-process",
        **expert_eval.summarise(results),
    }
    typer.echo(expert_eval.render(summary))
    if cfg.json_out is not None:
        cfg.json_out.parent.mkdir(parents=True, exist_ok=True)
        cfg.json_out.write_text(json.dumps({"summary": summary, "episodes": results}, indent=2) + "\n")


COMMANDS = (
    Command(
        "evaluate", ExpertEvalConfig, evaluate, group="expert", bus=False, log_level="warning", service="expert-eval"
    ),
)
