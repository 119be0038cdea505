"""DAgger on the bus (Ross, Gordon and Bagnell 2011) as stages of `vlnav pipeline --dagger-iterations N`.

Iteration 0 is the BC student of the paper's setting, trained on the expert's demonstrations. Iteration i
(1..N) records new episodes (seed --train-seed + 100 i) in which the student of iteration i-1 drives while the
expert actor labels every observation batch (it answers whoever drives); each sim worker applies, row by row,
the expert's action instead of the student's with probability beta_i = p ** i (--dagger-beta p; the draws are
seeded, services/sim/worker.py, so a run repeats). BC then retrains from scratch, with the same BC seed, on every
expert label so far: the demonstrations and the recordings of iterations 1..i. Choices of ours, not the paper's
(which has no DAgger): the schedule, retraining from scratch rather than fine-tuning, and the episodes per
iteration. Each BC seed has its own chain.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any

from services.stack import description
from services.stack.config import DAGGER_SEED_STEP, PipelineConfig

if TYPE_CHECKING:
    from services.stack.pipeline import Pipeline, Variant


def beta(cfg: PipelineConfig, iteration: int) -> float:
    """The probability that a step of ``iteration`` (1..N) applies the expert's action."""
    return float(cfg.dagger_beta**iteration)


def episode_budget(cfg: PipelineConfig) -> int:
    """Expert-labelled episodes of a DAgger student: the demonstrations' and every iteration's."""
    return cfg.train_episodes + cfg.dagger_iterations * cfg.dagger_episodes


def episode_seed(cfg: PipelineConfig, iteration: int) -> int:
    return cfg.train_seed + DAGGER_SEED_STEP * iteration


def variant(base: Variant, iteration: int) -> Variant:
    """The student of ``iteration`` as a setting of the report (the last one is "DAgger")."""
    return dataclasses.replace(
        base,
        label=f"DAgger, iteration {iteration} (joint, spatial prompt)",
        short=f"DAgger {iteration}",
        method=f"dagger{iteration}",
    )


def run_chain(pipe: Pipeline, base: Variant, seed: int, demos: Path, demos_sha256: str) -> list[dict[str, Any]]:
    """Iterations 1..N of BC seed ``seed``, starting from that seed's BC student of ``base``; returns one
    entry per iteration (its checkpoint, the labels used so far, its episodes' records)."""
    from services.stack.pipeline import student_label

    cfg = pipe.cfg
    checkpoint = Path(pipe.trained[student_label(base, seed)]["checkpoint"])
    demo_records = pipe.results["expert demonstrations (spatial)"]
    labels = sum(int(r["steps"]) for r in demo_records)
    data: list[tuple[Path, str]] = [(demos, demos_sha256)]
    chain = []
    for i in range(1, cfg.dagger_iterations + 1):
        folder = pipe.out / "dagger" / f"seed{seed}" / f"iter{i}"
        records, digest = collect(pipe, i, seed, checkpoint, folder)
        labels += sum(int(r["steps"]) for r in records)
        data.append((folder, digest))
        v = variant(base, i)
        checkpoint = pipe.train_student(v, seed, data)
        chain.append({"iteration": i, "beta": beta(cfg, i), "checkpoint": str(checkpoint), "labels": labels})
        pipe.trained[student_label(v, seed)].update(labels=labels, iterations=i, beta=beta(cfg, i))
        pipe.results[f"DAgger episodes, iteration {i} · seed {seed}"] = records
    return chain


def collect(pipe: Pipeline, iteration: int, seed: int, checkpoint: Path, folder: Path) -> tuple[list[Any], str]:
    """Record one iteration's episodes (reused by --resume when its inputs are unchanged); its records and
    the fingerprint of its files."""
    from common import fingerprint

    cfg = pipe.cfg
    stage = f"dagger-seed{seed}-iter{iteration}"
    inputs = {
        "stage": stage,
        "student": fingerprint.of_file(checkpoint / "model.safetensors"),
        "beta": beta(cfg, iteration),
        "seed": episode_seed(cfg, iteration),
        "episodes": cfg.dagger_episodes,
        **{
            k: str(getattr(cfg, k)) for k in ("model", "profile", "expert_policy", "expert_checkpoint", "deterministic")
        },
        "expert_actions": cfg.expert_actions,
    }
    entry = pipe.ledger.done(stage, inputs)
    if entry is not None:
        return entry["result"], entry["outputs_sha256"]
    run = f"{pipe.run}-dagger{iteration}-s{seed}"
    services, workers = description.dagger_iteration(
        cfg, run, checkpoint, folder, beta(cfg, iteration), episode_seed(cfg, iteration)
    )
    records = pipe.record_stage(
        f"DAgger seed {seed} iteration {iteration}",
        run,
        services,
        workers,
        "student",
        episode_seed(cfg, iteration),
        cfg.dagger_episodes,
        folder,
    )
    digest = pipe.ledger.record(stage, inputs, sorted(folder.glob("*.mcap")), records)
    return records, digest
