"""write_comparison: success by vision-language model, like the paper's model comparison figure."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from vlnav.services.evaluator import paper, plots
from vlnav.services.evaluator.report.checks import ReportInputError, check_json, write_json
from vlnav.services.evaluator.report.markdown import pct_ci, steps_cell, table

COMPARISON_SCHEMA = "vlnav.model_comparison/1"


def write_comparison(
    out_dir: Path,
    rows: Sequence[Mapping[str, Any]],
    paper_rows: Sequence[paper.PaperPolicyResult] | None = None,
) -> dict[str, Path]:
    """Write comparison.md, comparison.json and model_comparison.png: success by encoder model.

    rows: [{"model": model id, "is_tiny": bool, "summary": metrics.summarize(...)}], one per BC student.
    paper_rows: the paper's rows to set beside ours (default: its SigLIP, CLIP and ViLT BC rows); ours
    and the paper's are matched by encoder family. Returns {"comparison_md", "comparison_json",
    "model_comparison_png"}. Raises ReportInputError for malformed rows.
    """
    if not isinstance(rows, Sequence) or isinstance(rows, (str, bytes)) or not rows:
        raise ReportInputError("write_comparison needs a non-empty list of rows {model, is_tiny, summary}")
    for i, r in enumerate(rows):
        if not isinstance(r, Mapping) or not {"model", "is_tiny", "summary"} <= set(r):
            raise ReportInputError(f"comparison row #{i} must have keys model, is_tiny, summary; got {r!r:.200}")
        if not isinstance(r["model"], str) or not isinstance(r["is_tiny"], bool):
            raise ReportInputError(
                f"comparison row #{i}: model must be str and is_tiny bool, got {r['model']!r}, {r['is_tiny']!r}"
            )
        s = r["summary"]
        if not isinstance(s, Mapping) or not {"n", "successes", "success_rate", "success_ci95", "steps_success"} <= set(
            s
        ):
            raise ReportInputError(f"comparison row #{i} ({r['model']}): summary is not a metrics.summarize() result")
    if paper_rows is None:
        paper_rows = [paper.POLICY_RESULTS[k] for k in ("bc_siglip", "bc_clip", "bc_vilt")]
    pr: paper.PaperPolicyResult | None  # a paper row, or None where none matches ours
    for pr in paper_rows:
        if not isinstance(pr, paper.PaperPolicyResult):
            raise ReportInputError(f"paper_rows must be paper.PaperPolicyResult, got {type(pr).__name__}")
    by_family: dict[str | None, paper.PaperPolicyResult] = {pr.family: pr for pr in paper_rows if pr.family}
    any_tiny = any(r["is_tiny"] for r in rows)

    groups, used, json_rows = [], set(), []
    for r in rows:
        s = r["summary"]
        fam = paper.encoder_family(r["model"])
        pr = by_family.get(fam)
        if pr is not None:
            used.add(pr.key)
        lo, hi = s["success_ci95"]
        groups.append(
            {
                "name": r["model"].split("/")[-1] + (" (tiny)" if r["is_tiny"] else ""),
                "ours": (100 * s["success_rate"], 100 * lo, 100 * hi, s["successes"], s["n"]),
                "paper": None if pr is None else (pr.success_pct, pr.ci95_pct),
            }
        )
        json_rows.append(
            {
                "model": r["model"],
                "is_tiny": r["is_tiny"],
                "family": fam,
                "summary": dict(s),
                "paper_row": None if pr is None else pr.key,
            }
        )
    for pr in paper_rows:
        if pr.key not in used:
            groups.append({"name": f"{pr.family} (paper only)", "ours": None, "paper": (pr.success_pct, pr.ci95_pct)})

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"model_comparison_png": plots.plot_model_comparison(out_dir / "model_comparison.png", groups, any_tiny)}

    L = ["# vlnav model comparison", ""]
    if any_tiny:
        tiny = [r["model"] for r in rows if r["is_tiny"]]
        L += [
            f"> **WARNING: {', '.join(tiny)}: tiny RANDOM-WEIGHT encoder(s); these results say nothing about the "
            "real models; they test the system.**",
            "",
        ]
    md_rows = []
    for t in json_rows:
        s = t["summary"]
        pr = paper.POLICY_RESULTS.get(t["paper_row"]) if t["paper_row"] else None
        pr = next((p for p in paper_rows if p.key == t["paper_row"]), pr)
        md_rows.append(
            [
                f"`{t['model']}`",
                "yes" if t["is_tiny"] else "no",
                s["n"],
                pct_ci(s["success_rate"], s["success_ci95"]),
                steps_cell(s["steps_success"]),
                "–"
                if pr is None
                else f"{pr.success_pct:.1f}"
                + ("" if pr.ci95_pct is None else f" [{pr.ci95_pct[0]:.1f}, {pr.ci95_pct[1]:.1f}]"),
                "–"
                if pr is None or pr.steps_mean is None
                else f"{pr.steps_mean:.1f} printed = {pr.real_steps(pr.steps_mean):.1f} real",
                "–" if pr is None else pr.source,
            ]
        )
    L += table(
        [
            "model",
            "tiny",
            "episodes",
            "ours: success % [95 % Wilson CI]",
            "ours: steps mean (min–max)",
            "paper: success % [printed CI]",
            "paper: steps (successes)",
            "source",
        ],
        md_rows,
    )
    L += [
        "The paper's BC step counts were triple-counted (reference-code.md); 'real' divides by 3.",
        "",
        f"![Success by model]({paths['model_comparison_png'].name})",
        "",
    ]
    paths["comparison_md"] = out_dir / "comparison.md"
    paths["comparison_md"].write_text("\n".join(L))
    doc = {
        "schema": COMPARISON_SCHEMA,
        "rows": json_rows,
        "paper_rows": [p.to_dict() for p in paper_rows],
        "files": {k: p.name for k, p in paths.items()},
    }
    check_json(doc, "comparison rows")
    paths["comparison_json"] = write_json(out_dir / "comparison.json", doc)
    return paths
