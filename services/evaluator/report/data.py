"""ReportData: one evaluation run as report.md and report.json are written from it."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class ReportData:
    """The checked inputs of write_report and what it computed from them.

    Every section of report.md reads this and nothing else, so a section can be written or tested on its own.
    """

    #: META_FIELDS (checked), then any further settings the run names, in the order given.
    meta: Mapping[str, Any]
    #: policy label -> its episode records (metrics.validate_records), in the order the results came.
    records: Mapping[str, Sequence[Mapping[str, Any]]]
    #: policy label -> metrics.summarize of its records.
    summaries: Mapping[str, Mapping[str, Any]]
    #: setting -> its policy labels, one per BC seed (a label in no group is a setting of its own).
    settings: Mapping[str, Sequence[str]]
    #: setting -> metrics.across_seeds over its labels' summaries.
    seeds: Mapping[str, Mapping[str, Any]]
    #: setting -> the paper row (a key of paper.POLICY_RESULTS) set beside it, or None.
    paper_match: Mapping[str, str | None]
    #: whether the encoder is the paper's model: only then do the paper's numbers stand beside ours.
    comparable: bool
    #: the setting the others are compared with by default, if any.
    expert_label: str | None
    #: "a vs b" -> the pooled paired test ({"a", "b", ...}), or {"a", "b", "error"} where it could not pair.
    comparisons: Mapping[str, Mapping[str, Any]]
    #: label -> its BC history (history.read_bc_history).
    histories: Mapping[str, Mapping[str, list[float | None]]]
    #: anything else the run stores; scalars and flat mappings are also shown in report.md.
    extras: Mapping[str, Any] | None
    #: {what: {name: sha256}}: the given fingerprints, the episode outcomes' and the run's over all of them.
    fingerprints: Mapping[str, Mapping[str, str]]
    #: the report's folder: report.md's links are relative to it.
    out_dir: Path
    #: the plots and other pictures report.md shows, by key.
    paths: Mapping[str, Path]
    #: captions of the pictures made elsewhere, by their key in paths.
    captions: Mapping[str, str]
    #: whether the run evaluated the controls, so report.md says how to read them.
    controls: bool
