"""`vlnav compare`: the paper's model comparison. One set of expert demonstrations, re-encoded per model
(`vlnav reencode`), one BC student per model, every student evaluated on the same seeds; a table and a bar
chart with the paper's SigLIP / CLIP / ViLT rows beside ours."""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

from vlnav.common import dataset, fingerprint
from vlnav.services.experiments.config import CompareConfig
from vlnav.services.experiments.pipeline import Pipeline, StageUI
from vlnav.services.experiments.variants import Variant, student_label

log = logging.getLogger(__name__)


def compare(cfg: CompareConfig, stop: threading.Event, ui: StageUI | None = None) -> dict[str, Path]:
    """Collect (or reuse) demonstrations encoded with the first model, re-encode them for the others, train and
    evaluate one student per model, write comparison.{md,json} and model_comparison.png under cfg.out."""
    from vlnav.services.encoder import is_tiny_name
    from vlnav.services.evaluator import summarize, write_comparison

    models, demos = list(cfg.models), cfg.demos
    t0 = time.monotonic()
    pipe = Pipeline(cfg, stop, ui)
    pipe.open_run_dir()
    # With reused demos, every model is re-encoded (we do not know which model encoded them).
    variants = [
        Variant(f"student ({m})", "joint", "spatial", m, model="" if (i == 0 and demos is None) else m)
        for i, m in enumerate(models)
    ]
    with pipe.mesh():
        if demos is None:
            recording = pipe.collect("spatial")
        else:
            files = dataset.expand([demos])
            recording = (demos, fingerprint.of_json({str(f): fingerprint.of_file(f) for f in files}))
        for v in variants:
            pipe.train(v, *recording)
        rows = []
        for v, m in zip(variants, models, strict=True):
            # One row per model: its BC seeds' episodes pooled (each seed is another student on the same episodes).
            records = []
            for seed in range(cfg.bc_seeds):
                pipe.results[student_label(v, seed)] = pipe.evaluate_student(v, seed)
                records += pipe.results[student_label(v, seed)]
            rows.append({"model": m, "is_tiny": is_tiny_name(m), "summary": summarize(records)})
    paths = write_comparison(pipe.out, rows)
    extras = {
        "wall_time_s": round(time.monotonic() - t0, 1),
        "stage_times_s": dict(pipe.ui.times),
        "students": pipe.trained,
        "eval_seed": cfg.eval_seed,
        "eval_episodes": cfg.eval_episodes,
        "train_episodes": cfg.train_episodes,
        "records": pipe.results,
    }
    (pipe.out / "compare_run.json").write_text(json.dumps(extras, indent=2, default=str))
    return paths
