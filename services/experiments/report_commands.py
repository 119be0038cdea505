"""`vlnav report RUN_DIR...`: several pipeline runs combined into one table and one plot.

Each run directory holds the pipeline's report.json (services/evaluator/report/write.py). Per setting (expert,
joint student, each control) the runs' BC seeds are put together: every seed's success rate, their mean and
sample std across all seeds of all runs, and the pooled rate with a Wilson interval over every episode. Runs
are combined only when the settings that decide the result agree (:data:`DECIDING`); ``--allow-mixed``
combines them anyway and lists what differs. The same results twice (one run directory named twice, or two
runs whose run fingerprints match) are always refused: they would count each episode twice.
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import typer

from vlnav.common import fingerprint
from vlnav.common.cli import Command, Invocation
from vlnav.common.config import opt, paths_in
from vlnav.common.errors import UserError
from vlnav.common.machine import COMPUTED_ON, describe_identity

log = logging.getLogger(__name__)

SCHEMA = "vlnav.runs_report/1"

DECIDING: tuple[str, ...] = (
    "model",
    "profile",
    "instruction update",
    "direction rule",
    "success",
    "step limit",
    "wrong sphere ends the episode",
    "seed",
    "eval_episodes",
    "train_episodes",
    "expert",
    "expert actions",
    "BC recipe",
    "encoder input",
    "encoder batching",
)
"""meta keys of report.json that decide a result: runs that differ in one measure different things. The
demonstrations' seed, the number of BC seeds, the date, the machine and the workers may differ (they are what
repeated runs vary, or do not change results). ``prompt_style`` is left out: it says whether the controls ran,
and each setting's name says its own prompt."""

_GRADIENT_STEPS = re.compile(r"\s*=\s*[\d?]+ gradient steps")


@dataclass(frozen=True, kw_only=True)
class ReportConfig:
    """Combine pipeline runs (their report.json) into one table and one plot: mean, spread and pooled
    interval per setting over every BC seed of every run."""

    runs: tuple[Path, ...] = field(metadata=opt(positional=True))
    """Pipeline run directories (each with report.json), or report.json files."""
    out: Path = Path("runs/report")
    """Directory for runs_report.md, runs_report.json and runs_success.png."""
    allow_mixed: bool = False
    """Combine runs whose deciding settings differ (model, profile, instruction rule, evaluation seed and
    episodes, ...); the report then lists what differs."""
    overwrite: bool = False
    """Replace an earlier combined report in --out (refused otherwise)."""

    def __post_init__(self) -> None:
        paths_in(self, "runs", "name at least one run directory (with report.json)")


@dataclass
class Run:
    """One run's report, as read."""

    path: Path
    """The report.json."""
    doc: dict[str, Any]

    @property
    def name(self) -> str:
        return self.path.parent.name if self.path.name == "report.json" else self.path.stem

    @property
    def meta(self) -> dict[str, Any]:
        return self.doc["meta"]

    @property
    def fingerprint(self) -> str | None:
        return (self.doc.get("fingerprints") or {}).get("run", {}).get("everything above")

    @property
    def computed_on(self) -> str:
        """Where its fingerprints were made (CPU capability, torch, threads), or 'unknown' for a report
        written before vlnav recorded it."""
        ident = self.meta.get(COMPUTED_ON)
        return describe_identity(ident) if isinstance(ident, dict) else "unknown (an older report)"


def computed_on_differs(runs: Sequence[Run]) -> bool:
    """Whether the runs' fingerprints were made under different CPU capabilities, torch builds or threads."""
    return len({r.computed_on for r in runs}) > 1


# --- reading -------------------------------------------------------------------------------------------


def read_run(path: Path) -> Run:
    """A run's report.json (the directory's, or the file named); a UserError naming the file when it is
    missing, not JSON, or lacks what combining needs."""
    file = path / "report.json" if path.is_dir() else path
    if not file.is_file():
        raise UserError(f"{path}: no report.json (not a pipeline run directory?)")
    try:
        doc = json.loads(file.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{file}: not a readable JSON report: {exc}") from None
    if not isinstance(doc, dict) or not str(doc.get("schema", "")).startswith("vlnav.evaluation_report/"):
        raise UserError(
            f"{file}: not a vlnav evaluation report (schema {doc.get('schema') if isinstance(doc, dict) else None!r})"
        )
    for key in ("settings", "meta", "policies"):
        if not isinstance(doc.get(key), dict):
            raise UserError(f"{file}: the report has no {key!r} (written by an older vlnav? run the pipeline again)")
    for name, setting in doc["settings"].items():
        labels = setting.get("policies") if isinstance(setting, dict) else None
        if not isinstance(labels, list) or not labels:
            raise UserError(f"{file}: setting {name!r} names no policies")
        for label in labels:
            summary = doc["policies"].get(label, {}).get("summary")
            if not isinstance(summary, dict) or not {"successes", "n", "success_rate"} <= set(summary):
                raise UserError(f"{file}: policy {label!r} of setting {name!r} has no summary")
    from vlnav.services.evaluator import upgrade_meta

    doc["meta"] = upgrade_meta(doc["meta"])  # a report written before vlnav spelt each concept once
    return Run(file, doc)


def _comparable(key: str, value: Any) -> Any:
    if key == "BC recipe" and isinstance(value, str):  # the step count follows the demonstrations' length
        return _GRADIENT_STEPS.sub("", value)
    return value


def differences(runs: Sequence[Run]) -> list[tuple[str, list[Any]]]:
    """(meta key, each run's value) of every deciding setting that is not the same in all runs."""
    out = []
    for key in DECIDING:
        values = [r.meta.get(key) for r in runs]
        if len({json.dumps(_comparable(key, v), sort_keys=True) for v in values}) > 1:
            out.append((key, values))
    return out


def _refuse_duplicates(runs: Sequence[Run]) -> None:
    seen: dict[Any, Run] = {}
    for r in runs:
        for ident in (("path", r.path.resolve()), ("fingerprint", r.fingerprint)):
            if ident[1] is None:
                continue
            if ident in seen:
                other = seen[ident]
                if ident[0] == "path":
                    why = "named twice"
                else:
                    assert r.fingerprint is not None  # ident[1], not None (skipped above)
                    why = f"the same results (run fingerprint {r.fingerprint[:12]})"
                if ident[0] == "fingerprint" and other.computed_on != r.computed_on:
                    why += f", although computed on {other.computed_on} and on {r.computed_on}"
                raise UserError(
                    f"{other.path.parent} and {r.path.parent} are {why}: combining them would count each episode twice"
                )
            seen[ident] = r


# --- combining ---------------------------------------------------------------------------------------------


def combine(runs: Sequence[Run], allow_mixed: bool = False) -> dict[str, Any]:
    """The combined table: per setting (in the order the runs name them), the runs that have it, every seed's
    rate, mean and spread across all of them, the pooled rate and its Wilson interval."""
    from vlnav.services.evaluator import across_seeds

    if not runs:
        raise UserError("no run to combine")
    _refuse_duplicates(runs)
    diff = differences(runs)
    if diff and not allow_mixed:
        key, values = diff[0]
        i = next(i for i, v in enumerate(values) if _comparable(key, v) != _comparable(key, values[0]))
        more = f" (and {len(diff) - 1} more: {', '.join(k for k, _ in diff[1:])})" if len(diff) > 1 else ""
        raise UserError(
            f"the runs differ in {key!r}: {runs[0].path.parent} has {values[0]!r}, {runs[i].path.parent} has "
            f"{values[i]!r}{more}; pass --allow-mixed to combine them anyway"
        )
    names: list[str] = []
    for r in runs:
        names += [n for n in r.doc["settings"] if n not in names]
    settings: dict[str, Any] = {}
    for name in names:
        summaries, per_run = [], []
        for r in runs:
            setting = r.doc["settings"].get(name)
            if setting is None:
                continue
            sums = [r.doc["policies"][lab]["summary"] for lab in setting["policies"]]
            summaries += sums
            per_run.append(
                {
                    "run": r.name,
                    "policies": list(setting["policies"]),
                    "rates": [float(s["success_rate"]) for s in sums],
                    "successes": sum(int(s["successes"]) for s in sums),
                    "n": sum(int(s["n"]) for s in sums),
                }
            )
        settings[name] = {"runs": len(per_run), "per_run": per_run, **across_seeds(summaries)}
    meta = {k: runs[0].meta.get(k) for k in DECIDING if k in runs[0].meta}
    doc = {
        "schema": SCHEMA,
        "runs": [
            {
                "name": r.name,
                "report": str(r.path),
                "date": r.meta.get("date"),
                "demonstrations": r.meta.get("demonstrations"),
                "bc_seeds": r.meta.get("BC seeds"),
                "vlnav_version": r.meta.get("vlnav_version"),
                "run_fingerprint": r.fingerprint,
                "computed_on": r.computed_on,
            }
            for r in runs
        ],
        "computed_on_differs": computed_on_differs(runs),
        "deciding_settings": meta,
        "mixed": [{"setting": k, "values": v} for k, v in diff],
        "is_tiny": any(bool(r.meta.get("is_tiny")) for r in runs),
        "settings": settings,
    }
    doc["fingerprint"] = fingerprint.of_json([r.fingerprint for r in runs])
    return doc


# --- writing ---------------------------------------------------------------------------------------------


def _pct(v: float | None) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{100 * v:.1f}"


def _markdown(doc: Mapping[str, Any], png: str) -> str:
    L = ["# vlnav: results across runs", ""]
    if doc["is_tiny"]:
        L += ["> **WARNING: a tiny RANDOM-WEIGHT encoder: these results test the system, not the model.**", ""]
    L += [
        f"{len(doc['runs'])} runs combined. Per setting: every BC seed of every run counts as one sample of the "
        "success rate (mean and sample std across them, with their range); the pooled rate puts every episode of "
        "every seed of every run together, with a Wilson 95 % interval that treats them as independent. Runs "
        "evaluated on the same episodes (the same evaluation seed) repeat each start pose once per seed and run, "
        "so the pooled interval is narrower than the episodes justify; the spread across seeds is the honest "
        "measure of what changes from one training to the next.",
        "",
        "| setting | runs | seeds | mean ± std across seeds (%) | range (%) | pooled [95 % Wilson] (%) | successes |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s in doc["settings"].items():
        std = "" if s["std"] is None else f" ± {100 * s['std']:.1f}"
        lo, hi = s["pooled_ci95"]
        L.append(
            f"| {name} | {s['runs']} | {s['seeds']} | {_pct(s['mean'])}{std} | {_pct(s['min'])}–{_pct(s['max'])} | "
            f"{_pct(s['pooled_rate'])} [{_pct(lo)}, {_pct(hi)}] | {s['successes']}/{s['n']} |"
        )
    L += ["", f"![success across runs]({png})", "", "## Runs", ""]
    L += [
        "| run | date | demonstrations | BC seeds | run fingerprint | computed on |",
        "|---|---|---|---|---|---|",
    ]
    for r in doc["runs"]:
        fp = (r["run_fingerprint"] or "–")[:12]
        on = r.get("computed_on", "unknown")
        L.append(f"| {r['name']} | {r['date']} | {r['demonstrations']} | {r['bc_seeds']} | `{fp}` | {on} |")
    if doc.get("computed_on_differs"):
        L += [
            "",
            "**The runs were computed on different CPU capabilities, torch builds or thread counts:** their "
            "fingerprints cannot be compared bit for bit (the same command gives other last bits there), so equal "
            "settings with different fingerprints are expected between them, not a sign of a different run.",
        ]
    L += ["", "## Per run", "", "| setting | run | seeds' rates (%) | successes |", "|---|---|---|---|"]
    for name, s in doc["settings"].items():
        for pr in s["per_run"]:
            rates = ", ".join(_pct(v) for v in pr["rates"])
            L.append(f"| {name} | {pr['run']} | {rates} | {pr['successes']}/{pr['n']} |")
    L += ["", "## Settings that decide the result", ""]
    if doc["mixed"]:
        L += ["**Mixed (combined with --allow-mixed): these differ between the runs.**", ""]
        L += ["| setting | " + " | ".join(r["name"] for r in doc["runs"]) + " |"]
        L += ["|---|" + "---|" * len(doc["runs"])]
        for m in doc["mixed"]:
            L.append(f"| {m['setting']} | " + " | ".join(f"`{v}`" for v in m["values"]) + " |")
        L.append("")
    mixed = {m["setting"] for m in doc["mixed"]}
    L += ["| setting | value |", "|---|---|"]
    L += [f"| {k} | `{v}` |" for k, v in doc["deciding_settings"].items() if k not in mixed]
    L += ["", f"Fingerprint of the combined runs: `{doc['fingerprint'][:12]}`", ""]
    return "\n".join(L)


def plot_runs(path: Path, doc: Mapping[str, Any]) -> Path:
    """Per setting: the pooled rate as a bar with its Wilson interval, each seed of each run as a dot (one
    marker per run), the mean across seeds as a black tick."""
    from matplotlib.figure import Figure

    names = list(doc["settings"])
    runs = [r["name"] for r in doc["runs"]]
    markers = "osD^vP*X<>"
    fig = Figure(figsize=(max(6.5, 1.6 * len(names) + 3.0), 5.2), layout="constrained")
    ax = fig.subplots()
    for xi, name in enumerate(names):
        s = doc["settings"][name]
        rate, (lo, hi) = 100 * s["pooled_rate"], s["pooled_ci95"]
        ax.bar(xi, rate, 0.62, color="tab:blue", alpha=0.35, label="pooled (95 % Wilson CI)" if xi == 0 else None)
        ax.errorbar(xi, rate, yerr=[[rate - 100 * lo], [100 * hi - rate]], fmt="none", ecolor="0.2", capsize=5)
        dots = [(runs.index(pr["run"]), v) for pr in s["per_run"] for v in pr["rates"]]
        offsets = [0.0] if len(dots) == 1 else list([-0.22 + 0.44 * i / (len(dots) - 1) for i in range(len(dots))])
        for (ri, v), dx in zip(dots, offsets, strict=True):
            ax.plot(xi + dx, 100 * v, markers[ri % len(markers)], ms=5, mfc="white", mec=f"C{ri % 10}", mew=1.4)
        if s["mean"] is not None:
            ax.plot(
                [xi - 0.3, xi + 0.3],
                [100 * s["mean"]] * 2,
                color="black",
                lw=1.6,
                label="mean across seeds" if xi == 0 else None,
            )
        ax.text(
            xi,
            min(100 * max(hi, s["max"]) + 2.0, 104.0),
            f"{rate:.0f} %\n{s['successes']}/{s['n']}",
            ha="center",
            va="bottom",
            fontsize=8,
        )
    for ri, run in enumerate(runs):
        ax.plot([], [], markers[ri % len(markers)], mfc="white", mec=f"C{ri % 10}", mew=1.4, label=f"{run}: a seed")
    ax.set_xticks(range(len(names)), [n.replace(" (", "\n(") for n in names], fontsize=8)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-4, 118)  # a seed at 0 % shows above the axis line
    ax.set_yticks(range(0, 101, 20))
    ax.grid(axis="y", alpha=0.3)
    fig.legend(loc="outside lower center", ncols=min(4, len(runs) + 2), fontsize=8, frameon=False)
    title = f"Success across {len(runs)} runs (every BC seed of every run)"
    if doc["is_tiny"]:
        title += "\n(tiny random-weight encoder: a system test, not a model result)"
    ax.set_title(title)
    fig.savefig(path, dpi=120)
    return path


OUTPUTS = ("runs_report.md", "runs_report.json", "runs_success.png")


def write_runs_report(cfg: ReportConfig) -> dict[str, Path]:
    """Read, check and combine the runs; write the table, its JSON and the plot into cfg.out."""
    runs = [read_run(p) for p in cfg.runs]
    doc = combine(runs, cfg.allow_mixed)
    existing = [n for n in OUTPUTS if (cfg.out / n).exists()]
    if existing and not cfg.overwrite:
        raise UserError(f"{cfg.out / existing[0]} exists: pass --overwrite to replace it")
    cfg.out.mkdir(parents=True, exist_ok=True)
    paths = {"md": cfg.out / OUTPUTS[0], "json": cfg.out / OUTPUTS[1], "png": cfg.out / OUTPUTS[2]}
    plot_runs(paths["png"], doc)
    paths["json"].write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    paths["md"].write_text(_markdown(doc, paths["png"].name))
    return paths


def report(cfg: ReportConfig, inv: Invocation) -> None:
    """Combine pipeline runs (their report.json) into one table and one plot."""
    paths = write_runs_report(cfg)
    doc = json.loads(paths["json"].read_text())
    for name, s in doc["settings"].items():
        lo, hi = s["pooled_ci95"]
        typer.echo(
            f"{name}: {s['runs']} runs, {s['seeds']} seeds, mean {_pct(s['mean'])} %, pooled {_pct(s['pooled_rate'])} % "
            f"[{_pct(lo)}, {_pct(hi)}] ({s['successes']}/{s['n']})"
        )
    if doc.get("computed_on_differs"):
        typer.echo(
            "note: the runs were computed on "
            + "; ".join(sorted({r["computed_on"] for r in doc["runs"]}))
            + ": their fingerprints are not comparable bit for bit",
            err=True,
        )
    typer.echo(json.dumps({k: str(p) for k, p in paths.items()}))


COMMANDS = (Command("report", ReportConfig, report, bus=False),)
