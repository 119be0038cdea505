"""Evaluation reports: Markdown, JSON and PNG plots of our results set beside the paper's figures.

Three writers, each returning the paths it wrote:
  write_report          one evaluation run (expert and students), with paired tests against the expert;
  write_comparison      success by vision-language model, like the paper's model comparison figure;
  write_spatial_probe   the paper's Table 1 (same- vs different-cell cosine distance).

Import from this package, not from its modules: write.py builds a ReportData from a run and sections.py
writes report.md from it, one function per section; comparison.py and probe.py write the other two reports;
checks.py, history.py and markdown.py hold what they share.
"""

from __future__ import annotations

from vlnav.services.evaluator.report.checks import META_FIELDS, ReportInputError, upgrade_meta
from vlnav.services.evaluator.report.comparison import COMPARISON_SCHEMA, write_comparison
from vlnav.services.evaluator.report.data import ReportData
from vlnav.services.evaluator.report.history import best_epoch, read_bc_history
from vlnav.services.evaluator.report.markdown import tiny_banner
from vlnav.services.evaluator.report.probe import SPATIAL_SCHEMA, write_spatial_probe
from vlnav.services.evaluator.report.sections import SECTIONS, controls_explained, report_markdown
from vlnav.services.evaluator.report.write import REPORT_SCHEMA, write_report

__all__ = [
    "COMPARISON_SCHEMA",
    "META_FIELDS",
    "REPORT_SCHEMA",
    "SECTIONS",
    "SPATIAL_SCHEMA",
    "ReportData",
    "ReportInputError",
    "best_epoch",
    "controls_explained",
    "read_bc_history",
    "report_markdown",
    "tiny_banner",
    "upgrade_meta",
    "write_comparison",
    "write_report",
    "write_spatial_probe",
]
