"""`vlnav bench dagger`: does the DAgger loop keep the speed of plain collection?

A DAgger iteration (services/experiments/dagger.py) records episodes in which the student drives, the expert actor
labels every observation batch and each step applies the expert's action with probability beta: per step one
more actor answers and the worker waits for both. This measures the env steps/s of that collection against
expert-driven collection of the same episodes, with the pipeline's own stages (Pipeline.record_stage: encoder,
expert, recorder, sim workers on the pipeline's peer mesh; the student too in a DAgger phase). Phases
alternate E D E D ... E; each DAgger phase is compared with the mean of the expert phases around it. The rate
of a phase is the sum of its workers' steady env steps/s (from their first applied batch to their last, so
process start-ups are left out).
"""

from __future__ import annotations

import ast
import dataclasses
import re
import statistics
import tempfile
import threading
from pathlib import Path
from typing import Any

from vlnav.services.bench import suite
from vlnav.services.bench.config import DaggerBench
from vlnav.services.bench.pipeline import make_student_checkpoint


def _steady_rate(log_dir: Path, workers: list[Any]) -> float:
    """Sum of the workers' steady env steps/s, from the final line each logged ("sim worker W done: {...}")."""
    total = 0.0
    for w in workers:
        found = re.findall(r"sim worker \S+ done: (\{.*\})", (log_dir / f"{w.name}.log").read_text())
        if not found:
            raise RuntimeError(f"sim worker {w.name} logged no final stats; see {log_dir / (w.name + '.log')}")
        total += float(ast.literal_eval(found[-1])["steady_env_steps_per_s"])
    return total


def run(cfg: DaggerBench) -> dict[str, Any]:
    if cfg.log_dir is not None:
        return _measure(cfg, Path(cfg.log_dir))
    with tempfile.TemporaryDirectory(prefix="vlnav-bench-dagger-") as scratch:  # recordings of every phase
        return _measure(cfg, Path(scratch) / "run")


def _measure(cfg: DaggerBench, out: Path) -> dict[str, Any]:
    from vlnav.services.experiments.config import PipelineConfig
    from vlnav.services.experiments.pipeline import Pipeline
    from vlnav.services.stack import description

    pcfg = PipelineConfig(
        out=out,
        encoder=dataclasses.replace(PipelineConfig.ENCODER, model=cfg.model),
        profile=cfg.profile,
        expert_policy=cfg.expert_policy,
        train_episodes=cfg.episodes,
        dagger_episodes=cfg.episodes,
        num_workers=cfg.num_workers,
        overwrite=True,
    )
    pipe = Pipeline(pcfg, threading.Event())
    pipe.open_run_dir()
    student = make_student_checkpoint(cfg.model, out / "student", cfg.profile)
    rows: list[dict[str, Any]] = []
    expert_rates: list[float] = []
    dagger_rates: list[float] = []
    with pipe.mesh():
        for phase in range(2 * cfg.rounds + 1):
            kind = "expert" if phase % 2 == 0 else "dagger"
            run_name = f"{pipe.run}-bench{phase}"
            folder = out / "recordings" / f"phase{phase}"
            if kind == "expert":
                services, workers = description.demonstrations(pcfg, run_name, "spatial", folder)
                driver, supervisor = "expert", None
            else:
                online, supervisor = _online_learner(cfg, pipe, out, phase)
                services, workers = description.dagger_iteration(
                    pcfg, run_name, student, folder, cfg.beta, pcfg.train_seed, online=online
                )
                if supervisor is not None:
                    supervisor.bind(run_name, next(s for s in services if s.kind == "learner"))
                driver = "student"
            records = pipe.record_stage(
                f"bench phase {phase} ({kind})",
                run_name,
                services,
                workers,
                driver,
                pcfg.train_seed,
                cfg.episodes,
                folder,
                supervisor=supervisor,
            )
            rate = _steady_rate(out / "logs", workers)
            (expert_rates if kind == "expert" else dagger_rates).append(rate)
            rows.append(
                {
                    "phase": phase,
                    "collection": "expert drives" if kind == "expert" else _dagger_phase(cfg),
                    "episodes": len(records),
                    "env steps": sum(int(r["steps"]) for r in records),
                    "env steps/s": rate,
                }
            )
    ratios = [d / suite.around(expert_rates, i) for i, d in enumerate(dagger_rates)]
    return {
        "name": "dagger",
        "model": cfg.model,
        "profile": cfg.profile,
        "rows": rows,
        "ratio": {
            "value": statistics.median(ratios),
            "of": f"env steps/s of {'online ' if cfg.online else ''}DAgger collection ({cfg.num_workers} workers, "
            f"beta {cfg.beta:g}, expert labelling every batch, recorder on"
            f"{', learner training and publishing' if cfg.online else ''})",
            "against": "expert-driven collection of the same episodes, phases alternated in the same run",
            "rounds": ratios,
        },
        "notes": [
            f"{cfg.episodes} episodes per phase, seed {pcfg.train_seed}, expert {cfg.expert_policy}, encoder "
            f"{cfg.model} ({'a stand-in model with random weights' if cfg.model.startswith('tiny') else cfg.model})",
            "each DAgger phase against the mean of the expert phases before and after it; median over phases",
        ],
    }


def _dagger_phase(cfg: DaggerBench) -> str:
    if cfg.online:
        return f"online DAgger (student follows the learner, beta {cfg.beta:g})"
    return f"DAgger (student drives, beta {cfg.beta:g})"


def _online_learner(cfg: DaggerBench, pipe: Any, out: Path, phase: int) -> tuple[dict[str, Any] | None, Any]:
    """With --online: the learner's settings for a DAgger phase (online DAgger's, prefilled from the first
    expert phase's recording, its final policy saved under ``out``) and the stage's supervisor of it."""
    if not cfg.online:
        return None, None
    from vlnav.services.experiments import dagger

    settings = dagger.online_learner_settings(
        pipe.cfg, 0, [out / "recordings" / "phase0"], out / "learner" / f"phase{phase}"
    )
    return settings, dagger.OnlineLearner(pipe)


def render(result: dict[str, Any]) -> str:
    return "\n".join(
        [
            f"model {result['model']}, profile {result['profile']}",
            suite.table(result["rows"]),
            "",
            suite.ratio_line(result["ratio"], bold=False),
            *result["notes"],
        ]
    )
