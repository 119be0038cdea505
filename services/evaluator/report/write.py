"""write_report: one evaluation run's report.md, report.json and plots, from its episode records."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from vlnav.common import fingerprint
from vlnav.services.evaluator import paper, plots
from vlnav.services.evaluator.metrics import (
    EpisodeRecordError,
    PairingError,
    across_seeds,
    pooled_paired_comparison,
    summarize,
    validate_records,
)
from vlnav.services.evaluator.report.checks import ReportInputError, check_json, check_meta, write_json
from vlnav.services.evaluator.report.data import ReportData
from vlnav.services.evaluator.report.history import best_epoch, read_bc_history
from vlnav.services.evaluator.report.markdown import tiny_banner
from vlnav.services.evaluator.report.sections import report_markdown

log = logging.getLogger(__name__)

REPORT_SCHEMA = "vlnav.evaluation_report/1"


def write_report(
    out_dir: Path,
    results: Mapping[str, Sequence[Mapping[str, Any]]],
    meta: Mapping[str, Any],
    bc_history_csv: Path | None = None,
    extras: Mapping[str, Any] | None = None,
    *,
    paper_match: Mapping[str, str | None] | None = None,
    expert_label: str | None = None,
    groups: Mapping[str, Sequence[str]] | None = None,
    comparisons: Sequence[tuple[str, str]] | None = None,
    bc_histories: Mapping[str, Path] | None = None,
    fingerprints: Mapping[str, Mapping[str, str]] | None = None,
    figures: Mapping[str, tuple[Path, str]] | None = None,
    controls: bool = False,
) -> dict[str, Path]:
    """Write report.md, report.json and the plots for one evaluation run into out_dir.

    results maps a policy label (e.g. "expert (ppo)", "student (joint, spatial) · seed 0") to its episode
    records; meta holds META_FIELDS (extra keys are listed too, as settings); extras is any JSON-serialisable
    mapping, stored in report.json (scalars and flat mappings also in report.md).

    groups maps a setting (e.g. "student (joint, spatial prompt)") to its labels, one per BC seed; a label in
    no group is a setting of its own. comparisons are (setting a, setting b) pairs tested with McNemar's exact
    test on paired episodes, pooled over seeds (seed k of a against seed k of b; a one-label setting such as
    the expert is set against every seed); by default every setting is compared with the expert.
    bc_history_csv / bc_histories: BC loss CSVs (epoch, train_loss, val_loss, lr), one or one per label.
    figures: more pictures made elsewhere, {key: (path, caption)}, shown with the plots.
    controls: whether the run evaluated the controls (text-only, image-only, colour-only): report.md then says
    how to read them.
    fingerprints: {"demonstrations": {name: sha256}, "checkpoints": {label: sha256}}; the per-episode
    outcomes' fingerprints are computed here. paper_match overrides which paper row (a key of
    paper.POLICY_RESULTS, or None) a setting is set beside; the paper's numbers stand beside ours only when
    the encoder is the paper's model (paper.is_paper_model). Raises ReportInputError / EpisodeRecordError.
    """
    meta = check_meta(meta)
    if not isinstance(results, Mapping) or not results:
        raise ReportInputError("results must be a non-empty dict {policy label: [episode records]}")
    if extras is not None:
        if not isinstance(extras, Mapping):
            raise ReportInputError(f"extras must be a dict, got {type(extras).__name__}")
        check_json(dict(extras), "extras")
    check_json({k: v for k, v in meta.items()}, "meta")

    records: dict[str, list[Mapping[str, Any]]] = {}
    summaries: dict[str, dict[str, Any]] = {}
    for label, recs in results.items():
        if not isinstance(label, str) or not label.strip():
            raise ReportInputError(f"policy labels must be non-empty strings, got {label!r}")
        try:
            records[label] = validate_records(recs)
            summaries[label] = summarize(records[label])
        except EpisodeRecordError as e:
            raise EpisodeRecordError(f"policy {label!r}: {e}") from e
    settings = group_settings(records, groups)
    matches = _paper_matches(settings, meta["model"], paper_match)

    if expert_label is None:
        expert_label = next((lab for lab in settings if lab.lower().startswith("expert")), None)
    elif expert_label not in settings:
        raise ReportInputError(f"expert_label {expert_label!r} is not one of the policies {list(settings)}")
    if comparisons is None:
        comparisons = [(name, expert_label) for name in settings if expert_label is not None and name != expert_label]
    paired = paired_comparisons(settings, records, comparisons)
    seeds = {name: across_seeds([summaries[lab] for lab in labs]) for name, labs in settings.items()}

    histories: dict[str, dict[str, list[float | None]]] = {}
    for lab, csv_path in (bc_histories or {}).items():
        histories[lab] = read_bc_history(csv_path)
    if bc_history_csv is not None and not histories:
        histories[next(iter(settings))] = read_bc_history(bc_history_csv)

    prints = {k: dict(v) for k, v in (fingerprints or {}).items()}
    prints["episode outcomes"] = {lab: fingerprint.of_records(recs) for lab, recs in records.items()}
    prints["run"] = {"everything above": fingerprint.of_json(prints)}

    out_dir = Path(out_dir)
    data = ReportData(
        meta=meta,
        records=records,
        summaries=summaries,
        settings=settings,
        seeds=seeds,
        paper_match=matches,
        comparable=paper.is_paper_model(meta["model"]),
        expert_label=expert_label,
        comparisons=paired,
        histories=histories,
        extras=extras,
        fingerprints=prints,
        out_dir=out_dir,
        paths={},
        captions={},
        controls=controls,
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = _plot(data)
    captions = {}
    for key, (path, caption) in (figures or {}).items():
        paths[key], captions[key] = Path(path), caption
    # report.md shows the plots, so the data it is written from learns where they are once they are drawn.
    data = dataclasses.replace(data, paths=dict(paths), captions=captions)
    paths["report_md"] = out_dir / "report.md"
    paths["report_md"].write_text(report_markdown(data))

    doc = _report_document(data)
    doc["files"] = {k: p.name for k, p in paths.items() if k != "report_json"}
    check_json(doc["records"], "episode records")
    paths["report_json"] = write_json(out_dir / "report.json", doc)
    log.info("wrote evaluation report to %s (%d policies)", out_dir, len(records))
    return paths


def group_settings(
    records: Mapping[str, Sequence[Mapping[str, Any]]], groups: Mapping[str, Sequence[str]] | None
) -> dict[str, list[str]]:
    """Every setting with its labels, in the order the results came: a group's, or a label alone."""
    groups = groups or {}
    owner: dict[str, str] = {}
    for name, labs in groups.items():
        if not labs:
            raise ReportInputError(f"group {name!r} has no policies")
        for lab in labs:
            if lab not in records:
                raise ReportInputError(f"group {name!r} names {lab!r}, which has no results")
            if lab in owner:
                raise ReportInputError(f"policy {lab!r} is in two groups: {owner[lab]!r} and {name!r}")
            owner[lab] = name
    out: dict[str, list[str]] = {}
    for lab in records:
        name = owner.get(lab, lab)
        if name in out:
            continue
        if name != lab and name in records:
            raise ReportInputError(f"group {name!r} has the name of a policy that is not in it")
        out[name] = list(groups[name]) if name in groups else [lab]
    return out


def _paper_matches(
    settings: Mapping[str, Sequence[str]], model: str, paper_match: Mapping[str, str | None] | None
) -> dict[str, str | None]:
    """The paper row each setting is set beside: paper_match's choice, else paper.match_policy's."""
    matches: dict[str, str | None] = {}
    for name in settings:
        key = (paper_match or {}).get(name, paper.match_policy(name, model))
        if key is not None and key not in paper.POLICY_RESULTS:
            raise ReportInputError(
                f"paper_match[{name!r}] = {key!r} is not a paper row; choose from {list(paper.POLICY_RESULTS)}"
            )
        matches[name] = key
    return matches


def paired_comparisons(
    settings: Mapping[str, Sequence[str]],
    records: Mapping[str, Sequence[Mapping[str, Any]]],
    comparisons: Sequence[tuple[str, str]],
) -> dict[str, dict[str, Any]]:
    """Pooled paired tests, keyed "a vs b"; a pair that cannot be paired says why instead."""
    out: dict[str, dict[str, Any]] = {}
    for a, b in comparisons:
        for name in (a, b):
            if name not in settings:
                raise ReportInputError(f"comparison names {name!r}, which is not a setting: {list(settings)}")
        la, lb = settings[a], settings[b]
        if len(la) != len(lb) and 1 not in (len(la), len(lb)):
            raise ReportInputError(f"cannot pair {a!r} ({len(la)} seeds) with {b!r} ({len(lb)} seeds)")
        n = max(len(la), len(lb))
        pairs = [(records[la[i % len(la)]], records[lb[i % len(lb)]]) for i in range(n)]
        key = f"{a} vs {b}"
        try:
            out[key] = {"a": a, "b": b, **pooled_paired_comparison(pairs)}
        except PairingError as e:
            log.warning("no paired comparison of %r with %r: %s", a, b, e)
            out[key] = {"a": a, "b": b, "error": str(e)}
    return out


def _plot(data: ReportData) -> dict[str, Path]:
    """The report's own plots in data.out_dir, by key; the paper's points only where they are comparable."""
    out_dir, settings, is_tiny = data.out_dir, data.settings, data.meta["is_tiny"]
    beside = {lab: paper.POLICY_RESULTS[k] for lab, k in data.paper_match.items() if k is not None and data.comparable}
    colors = plots.policy_colors(list(settings))
    pooled = {name: [r for lab in labs for r in data.records[lab]] for name, labs in settings.items()}
    paths: dict[str, Path] = {}
    paths["cumulative_reward_png"] = plots.plot_returns(out_dir / "cumulative_reward.png", pooled, colors, is_tiny)
    paper_points = {lab: (pr.success_pct, pr.ci95_pct, pr.label) for lab, pr in beside.items()}
    paths["success_png"] = plots.plot_success(out_dir / "success.png", data.seeds, paper_points, colors, is_tiny)
    paper_means = {lab: pr.real_steps(pr.steps_mean) for lab, pr in beside.items() if pr.steps_mean is not None}
    paths["steps_hist_png"] = plots.plot_steps_hist(out_dir / "steps_hist.png", pooled, paper_means, colors, is_tiny)
    if data.histories:
        paths["bc_loss_png"] = plots.plot_bc_loss(
            out_dir / "bc_loss.png",
            data.histories,
            paper.BC_LOSS_PAPER_FINAL,
            is_tiny,
            [best_epoch(h) for h in data.histories.values()],
        )
    return paths


def _report_document(data: ReportData) -> dict[str, Any]:
    """report.json without its list of files: everything report.md shows, and the records themselves."""
    meta = data.meta
    return {
        "schema": REPORT_SCHEMA,
        "meta": meta,
        "tiny_banner": tiny_banner(meta["model"]) if meta["is_tiny"] else None,
        "paper_model": data.comparable,
        "settings": {
            name: {"policies": list(labs), "seeds": data.seeds[name], "paper_row": data.paper_match[name]}
            for name, labs in data.settings.items()
        },
        "policies": {
            lab: {"summary": data.summaries[lab], "fingerprint": data.fingerprints["episode outcomes"][lab]}
            for lab in data.records
        },
        "comparisons": data.comparisons,
        "expert_label": data.expert_label,
        "fingerprints": data.fingerprints,
        "paper": paper.paper_figures(),
        "paper_anchor": paper.anchor_note(str(meta["profile"])),
        "bc_histories": data.histories,
        "extras": dict(data.extras) if data.extras is not None else None,
        "records": {lab: [dict(r) for r in recs] for lab, recs in data.records.items()},
    }
