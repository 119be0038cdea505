"""write_spatial_probe: the paper's Table 1 (same- vs different-cell cosine distance of joint embeddings)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from vlnav.services.evaluator import paper, plots
from vlnav.services.evaluator.report.checks import ReportInputError, check_json, finite, write_json
from vlnav.services.evaluator.report.markdown import fmt_any, table, tiny_banner

SPATIAL_SCHEMA = "vlnav.spatial_probe/1"

_PROBE_NUMBERS = ("same_mean", "same_std", "diff_mean", "diff_std")


def _check_probe(result: Any) -> dict[str, Any]:
    if not isinstance(result, Mapping):
        raise ReportInputError(f"spatial probe result must be a dict, got {type(result).__name__}")
    missing = [k for k in ("model", "is_tiny", *_PROBE_NUMBERS, "n_images") if k not in result]
    if missing:
        raise ReportInputError(f"spatial probe result is missing key(s) {missing}")
    if not isinstance(result["model"], str) or not isinstance(result["is_tiny"], bool):
        raise ReportInputError(
            f"spatial probe: model must be str and is_tiny bool, got {result['model']!r}, {result['is_tiny']!r}"
        )
    for k in _PROBE_NUMBERS:
        if not finite(result[k]) or result[k] < 0:
            raise ReportInputError(f"spatial probe: {k} must be a finite number >= 0, got {result[k]!r}")
    n = result["n_images"]
    if not isinstance(n, int) or isinstance(n, bool) or n <= 0:
        raise ReportInputError(f"spatial probe: n_images must be an int > 0, got {n!r}")
    same, diff = float(result["same_mean"]), float(result["diff_mean"])
    expected = (diff - same) / same if same > 0 else None
    given = result.get("relative_difference")
    if given is not None:
        if not finite(given):
            raise ReportInputError(f"spatial probe: relative_difference must be a finite number, got {given!r}")
        # The paper's relative difference is (diff - same) / same of the means, as a fraction here.
        if expected is None or abs(given - expected) > 1e-6 * max(1.0, abs(expected)):
            raise ReportInputError(
                f"spatial probe: relative_difference {given!r} is not (diff_mean - same_mean) / same_mean = "
                f"{expected!r} (a fraction, not a percentage)"
            )
    out = dict(result)
    out["relative_difference"] = expected
    return out


def write_spatial_probe(out_dir: Path, result: Mapping[str, Any]) -> dict[str, Path]:
    """Write spatial_probe.md, spatial_probe.json and spatial_probe.png in the format of the paper's Table 1.

    result: {"model", "is_tiny", "same_mean", "same_std", "diff_mean", "diff_std", "n_images"} plus
    optional "relative_difference" (a fraction, (diff_mean - same_mean) / same_mean, checked) and
    "per_cell" (any JSON; a {cell: {stat: number}} mapping is also tabulated). The paper's three models
    are set beside ours, the one of our model's family first. Returns {"spatial_probe_md",
    "spatial_probe_json", "spatial_probe_png"}. Raises ReportInputError for a malformed result.
    """
    res = _check_probe(result)
    check_json(res, "spatial probe result")
    fam = paper.encoder_family(res["model"])
    paper_rows = sorted(paper.SPATIAL_PROBE.values(), key=lambda p: p.family != fam)

    plot_rows = [
        {
            "name": res["model"].split("/")[-1] + (" (tiny, ours)" if res["is_tiny"] else " (ours)"),
            **{k: float(res[k]) for k in _PROBE_NUMBERS},
            "ours": True,
        }
    ]
    plot_rows += [
        {
            "name": f"{p.model}\n(paper)",
            "same_mean": p.same_mean,
            "same_std": p.same_std,
            "diff_mean": p.diff_mean,
            "diff_std": p.diff_std,
            "ours": False,
        }
        for p in paper_rows
    ]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"spatial_probe_png": plots.plot_spatial_probe(out_dir / "spatial_probe.png", plot_rows, res["is_tiny"])}

    L = ["# vlnav spatial probe", ""]
    if res["is_tiny"]:
        L += [f"> **WARNING: {tiny_banner(res['model'])}.**", ""]
    L += [
        f"Cosine distance between joint image-text embeddings of a reference image and an image with the same "
        f"coloured sphere in the same 3x3 grid cell, or in a different cell ({res['n_images']} images). "
        "Relative difference = (different - same) / same of the means, as the paper's text computes it.",
        "",
    ]
    rel = res["relative_difference"]
    rows = [
        [
            f"`{res['model']}` (ours)",
            "Same Cell",
            f"{res['same_mean']:.4f}",
            f"{res['same_std']:.4f}",
            "–" if rel is None else f"{100 * rel:.1f} %",
            "this run",
        ],
        ["", "Different Cell", f"{res['diff_mean']:.4f}", f"{res['diff_std']:.4f}", "", ""],
    ]
    for p in paper_rows:
        rows += [
            [
                f"{p.model} (paper)",
                "Same Cell",
                f"{p.same_mean:.4f}",
                f"{p.same_std:.4f}",
                f"{p.relative_difference_pct:.1f} %",
                p.source,
            ],
            ["", "Different Cell", f"{p.diff_mean:.4f}", f"{p.diff_std:.4f}", "", ""],
        ]
    L += table(["model", "spatial relation", "mean distance (μ)", "std (σ)", "relative difference", "source"], rows)
    per_cell = res.get("per_cell")
    if isinstance(per_cell, Mapping) and per_cell and all(isinstance(v, Mapping) for v in per_cell.values()):
        stats = sorted({k for v in per_cell.values() for k in v})
        L += ["### Per cell", ""]
        L += table(["cell", *stats], [[c, *[fmt_any(v.get(s)) for s in stats]] for c, v in per_cell.items()])
    elif per_cell is not None:
        L += ["Per-cell data: see `spatial_probe.json`.", ""]
    L += [f"![Spatial probe]({paths['spatial_probe_png'].name})", ""]
    paths["spatial_probe_md"] = out_dir / "spatial_probe.md"
    paths["spatial_probe_md"].write_text("\n".join(L))
    doc = {
        "schema": SPATIAL_SCHEMA,
        "result": res,
        "paper": {p.family: p.to_dict() for p in paper_rows},
        "tiny_banner": tiny_banner(res["model"]) if res["is_tiny"] else None,
        "files": {k: p.name for k, p in paths.items()},
    }
    paths["spatial_probe_json"] = write_json(out_dir / "spatial_probe.json", doc)
    return paths
