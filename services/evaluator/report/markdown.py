"""The Markdown the report writers share: cells (numbers, rates with intervals, step ranges), tables, and the
warning that heads every report made with a tiny random-weight encoder."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from vlnav.services.evaluator import paper
from vlnav.services.evaluator.report.checks import finite


def tiny_banner(model: str) -> str:
    """The warning printed at the top of every report made with a tiny random-weight encoder."""
    real = {"siglip": "SigLIP", "clip": "CLIP", "vilt": "ViLT"}.get(paper.encoder_family(model) or "", "SigLIP")
    return f"results obtained with a tiny RANDOM-WEIGHT encoder: they say nothing about {real}; they test the system"


def num(v: float | None, digits: int = 1) -> str:
    """A number to `digits` decimals, a dash for none."""
    return "–" if v is None else f"{v:.{digits}f}"


def pct_ci(rate: float, ci: Sequence[float]) -> str:
    """A rate and its interval in percent: ``75.0 [53.1, 88.8]``."""
    return f"{100 * rate:.1f} [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def steps_cell(st: Mapping[str, Any]) -> str:
    """Steps over successes (a metrics summary's ``steps_success``): ``107.0 (100–114)``."""
    if not st["n"]:
        return "–"
    return f"{st['mean']:.1f} ({st['min']:.0f}–{st['max']:.0f})"


def seed_cell(sd: Mapping[str, Any]) -> str:
    """Success over BC seeds (metrics.across_seeds): the mean, with the spread and range when seeds are several."""
    if sd["seeds"] == 1:
        return f"{100 * sd['mean']:.1f}"
    spread = "" if sd["std"] is None else f" ± {100 * sd['std']:.1f}"
    return f"{100 * sd['mean']:.1f}{spread} ({100 * sd['min']:.0f}–{100 * sd['max']:.0f})"


def fmt_any(v: Any) -> str:
    """Any value as a cell: 4 significant digits for a float under 1000, whole numbers above, a dash for None."""
    if v is None:
        return "–"
    if finite(v) and not isinstance(v, int):
        return f"{float(v):.4g}" if abs(float(v)) < 1000 else f"{float(v):.0f}"
    return str(v)


def table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    """A Markdown table and the blank line after it; a `|` or a line break in a cell cannot break its row."""

    def esc(c: Any) -> str:
        return str(c).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(esc(h) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(esc(c) for c in r) + " |" for r in rows]
    return lines + [""]
