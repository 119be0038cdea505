"""`vlnav pipeline --tensorboard`: a finished run as TensorBoard event files in ``<out>/tensorboard/``.

Written from what the run's report holds (report.json, each student's ``bc_loss.csv``, the report's PNGs)
once the report is written, so a run resumed with every stage reused logs exactly what the original did, and
the directory always describes the report beside it (it is rewritten, never appended to: TensorBoard would
show a resumed run's points twice). Runs under it (TensorBoard's unit of comparison):

- ``.`` (the run itself): ``eval/<policy>/...`` success rate, episodes, successes and each outcome's count,
  mean return and steps of each evaluated policy (the expert, every student of every BC seed, the controls);
  ``setting/<setting>/...`` each setting's pooled and per-seed mean success; ``test/<a> vs <b>/mcnemar_p``;
  ``demos/<set>/...``; ``stage_time_s/<stage>``; the report's figures as images; report.md as text;
- ``bc/<student>``: ``bc/train_loss``, ``bc/val_loss``, ``bc/lr`` per epoch, the tags `vlnav learner train
  --tensorboard` writes, so one student's curves read the same either way;
- ``hparams``: the run's settings as TensorBoard hparams with the headline metrics (each setting's pooled and
  mean success), so the HParams dashboard compares the runs of a ``--logdir`` holding several run directories.
"""

from __future__ import annotations

import json
import math
import re
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeGuard

from vlnav.services.experiments.config import ENCODER_OPTIONS

TENSORBOARD_DIR = "tensorboard"
"""Where a run's event files go, inside its run directory."""

OUTCOMES = ("success", "wrong_sphere", "out_of_bounds", "timeout")

NOT_HPARAMS = ("out", "resume", "overwrite", "tensorboard", "timeout_s", "parallel", "record_evaluations", "videos")
"""Pipeline options that change no result: left out of the hparams, so that two runs' hparams differ only where
their results may."""


def require() -> None:
    """A UserError, before anything runs, when the `tensorboard` package (an optional extra) is missing."""
    from vlnav.services.learner import require_tensorboard

    require_tensorboard()


def log_dir(run_dir: Path) -> Path:
    return Path(run_dir) / TENSORBOARD_DIR


def write_run(run_dir: Path) -> Path:
    """Write ``<run_dir>/tensorboard/`` from the run's report (see the module docstring); returns it."""
    from vlnav.services.learner import open_tensorboard

    run_dir = Path(run_dir)
    doc = json.loads((run_dir / "report.json").read_text())
    root = log_dir(run_dir)
    if root.exists():
        shutil.rmtree(root)  # the directory is this report's, whole: nothing of an earlier run stays
    extras = doc.get("extras") or {}
    writer = open_tensorboard(root)
    try:
        _evaluations(writer, doc)
        _settings(writer, doc)
        _demonstrations(writer, extras.get("demonstrations") or {})
        for stage, seconds in (extras.get("stage_times_s") or {}).items():
            writer.add_scalar(f"stage_time_s/{stage}", float(seconds), 0)
        if "wall_time_s" in extras:
            writer.add_scalar("stage_time_s/whole run", float(extras["wall_time_s"]), 0)
        _figures(writer, run_dir, doc.get("files") or {})
        report_md = run_dir / "report.md"
        if report_md.is_file():
            writer.add_text("report", report_md.read_text(), 0)
        writer.add_hparams(
            _hparams(extras.get("pipeline_config") or {}, doc.get("meta") or {}),
            _headline(doc),
            run_name="hparams",
        )
    finally:
        writer.close()
    _bc_curves(root / "bc", extras.get("students") or {}, doc.get("bc_histories") or {})
    return root


def _finite(v: Any) -> TypeGuard[float]:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _evaluations(writer: Any, doc: Mapping[str, Any]) -> None:
    for label, policy in (doc.get("policies") or {}).items():
        s = policy["summary"]
        failures = s.get("failures") or {}
        values = {
            "success_rate": s["success_rate"],
            "episodes": s["n"],
            "successes": s["successes"],
            **{o: failures.get(o, 0) for o in OUTCOMES if o != "success"},
            "return_mean": (s.get("return") or {}).get("mean"),
            "steps_success_mean": (s.get("steps_success") or {}).get("mean"),
        }
        for name, v in values.items():
            if _finite(v):
                writer.add_scalar(f"eval/{label}/{name}", float(v), 0)


def _settings(writer: Any, doc: Mapping[str, Any]) -> None:
    for name, setting in (doc.get("settings") or {}).items():
        seeds = setting["seeds"]
        for key in ("pooled_rate", "mean", "std"):
            if _finite(seeds.get(key)):
                writer.add_scalar(f"setting/{name}/{key}", float(seeds[key]), 0)
        for k, rate in enumerate(seeds.get("rates") or []):
            if _finite(rate):  # the seeds as steps: one line per setting over its BC seeds
                writer.add_scalar(f"setting/{name}/success_rate_by_seed", float(rate), k)
    for name, cmp in (doc.get("comparisons") or {}).items():
        if _finite(cmp.get("mcnemar_p")):
            writer.add_scalar(f"test/{name}/mcnemar_p", float(cmp["mcnemar_p"]), 0)
        if _finite(cmp.get("difference")):
            writer.add_scalar(f"test/{name}/difference", float(cmp["difference"]), 0)


def _demonstrations(writer: Any, demos: Mapping[str, Mapping[str, Any]]) -> None:
    for name, d in demos.items():
        for key in ("episodes", "success_rate", "steps_total", "steps_mean"):
            if _finite(d.get(key)):
                writer.add_scalar(f"demos/{name}/{key}", float(d[key]), 0)


def _figures(writer: Any, run_dir: Path, files: Mapping[str, str]) -> None:
    from matplotlib.image import imread

    for key, name in files.items():
        path = run_dir / name
        if not (key.endswith("_png") and path.is_file()):
            continue
        image = imread(path)  # float RGB(A) in [0, 1]: what add_image expects of floats
        writer.add_image(f"figures/{path.name}", image[..., :3], 0, dataformats="HWC")


def _hparams(config: Mapping[str, Any], meta: Mapping[str, Any]) -> dict[str, Any]:
    """The settings as hparams: TensorBoard takes numbers, strings and booleans, so anything else is text."""
    out: dict[str, Any] = {}
    for k, v in config.items():
        if k in NOT_HPARAMS:
            continue
        if isinstance(v, Mapping):  # the encoder section: the fields the pipeline takes, as on its command line
            out.update({f"{k}.{name}": value for name, value in _hparams(v, {}).items() if name in ENCODER_OPTIONS})
            continue
        out[k] = v if isinstance(v, (bool, int, float, str)) else ("none" if v is None else str(v))
    for k in ("computed on", "encoder batching"):
        if isinstance(meta.get(k), str):
            out[k] = meta[k]
    return out


def _headline(doc: Mapping[str, Any]) -> dict[str, float]:
    """The report's headline: each setting's pooled and mean success (the README's table)."""
    out: dict[str, float] = {}
    for name, setting in (doc.get("settings") or {}).items():
        seeds = setting["seeds"]
        for key in ("pooled_rate", "mean"):
            if _finite(seeds.get(key)):
                out[f"headline/{name}/{key}"] = float(seeds[key])
    return out


def run_name(label: str) -> str:
    """A folder name for a student's label ("student (joint, spatial prompt) · seed 0": one run per student)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", label).strip("-").lower() or "student"


def _bc_curves(root: Path, students: Mapping[str, Mapping[str, Any]], histories: Mapping[str, Any]) -> None:
    from vlnav.services.evaluator import ReportInputError, read_bc_history
    from vlnav.services.learner import LOSS_CSV, open_tensorboard

    for label, student in students.items():
        history: Mapping[str, list[float | None]] | None
        try:
            history = read_bc_history(Path(student["checkpoint"]) / LOSS_CSV)
        except (ReportInputError, KeyError, TypeError):
            history = histories.get(label)  # the report keeps the paper's setting's curves itself
        if not history:
            continue
        writer = open_tensorboard(root / run_name(label))
        try:
            for i, epoch in enumerate(history["epoch"]):
                step = int(epoch or i + 1)
                for name in ("train_loss", "val_loss", "lr"):
                    v = history[name][i]
                    if _finite(v):
                        writer.add_scalar(f"bc/{name}", float(v), step)
        finally:
            writer.close()
