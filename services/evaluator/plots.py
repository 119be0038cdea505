"""PNG plots for evaluation reports (matplotlib, Agg canvas, no pyplot global state).

Each function takes already-validated data (summaries from ``metrics.summarize``, records sorted by
``(seed, episode)``) and writes one PNG. Figures are built with ``matplotlib.figure.Figure`` so that
plotting from several threads, or in a process that also uses pyplot, cannot interfere.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

_DPI = 120
_PAPER_COLOR = "black"


def _figure(width_in: float, height_in: float):
    from matplotlib.figure import Figure  # lazy: keep module import cheap

    return Figure(figsize=(width_in, height_in), layout="constrained")


def policy_colors(labels: Sequence[str]) -> dict[str, Any]:
    """One fixed colour per policy label, in label order, shared by every plot of a report."""
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {label: cmap(i % 10) for i, label in enumerate(labels)}


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=_DPI)
    log.debug("wrote %s", path)
    return path


def _title(text: str, is_tiny: bool) -> str:
    return text + ("\n(tiny random-weight encoder: a system test, not a model result)" if is_tiny else "")


def plot_returns(
    path: Path,
    records: Mapping[str, Sequence[Mapping[str, Any]]],
    colors: Mapping[str, Any],
    is_tiny: bool,
) -> Path:
    """Episode return per episode (left, failures marked x) and sorted returns as an empirical CDF (right)."""
    fig = _figure(12.0, 4.8)
    ax_ep, ax_cdf = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.6, 1.0]})
    for label, recs in records.items():
        ret = np.array([float(r["return"]) for r in recs])
        idx = np.arange(len(ret))
        failed = np.array([r["outcome"] != "success" for r in recs])
        c = colors[label]
        ax_ep.plot(idx, ret, "-", color=c, lw=1.0, alpha=0.75, label=label)
        if failed.any():
            ax_ep.plot(idx[failed], ret[failed], "x", color=c, ms=6, mew=1.5)
        srt = np.sort(ret)
        frac = np.arange(1, len(srt) + 1) / len(srt)
        ax_cdf.step(srt, frac, where="post", color=c, lw=1.6, label=label)
    ax_ep.set_xlabel("episode (ordered by seed, episode index)")
    ax_ep.set_ylabel("episode return (cumulative reward)")
    ax_ep.set_title("Return per episode (x = failed episode)")
    ax_ep.grid(alpha=0.3)
    ax_cdf.set_xlabel("episode return")
    ax_cdf.set_ylabel("fraction of episodes with return <= x")
    ax_cdf.set_ylim(0, 1.02)
    ax_cdf.set_title("Distribution of returns (further right = better)")
    ax_cdf.grid(alpha=0.3)
    ax_cdf.legend(loc="upper left", fontsize=8)
    fig.suptitle(_title("Cumulative reward per episode", is_tiny))
    return _save(fig, path)


def plot_success(
    path: Path,
    summaries: Mapping[str, Mapping[str, Any]],
    paper_points: Mapping[str, tuple[float, tuple[float, float] | None, str]],
    colors: Mapping[str, Any],
    is_tiny: bool,
) -> Path:
    """Success rate per policy with 95 % Wilson intervals; the paper's figure as a marker where one matches.

    paper_points maps a policy label to (success %, printed 95 % CI in % or None, paper row label).
    """
    labels = list(summaries)
    fig = _figure(max(6.0, 1.5 * len(labels) + 2.5), 5.0)
    ax = fig.subplots()
    x = np.arange(len(labels))
    rates = np.array([100 * summaries[lab]["success_rate"] for lab in labels])
    lo = np.array([100 * summaries[lab]["success_ci95"][0] for lab in labels])
    hi = np.array([100 * summaries[lab]["success_ci95"][1] for lab in labels])
    ax.bar(x, rates, width=0.6, color=[colors[lab] for lab in labels], alpha=0.85, label="ours (95 % Wilson CI)")
    ax.errorbar(x, rates, yerr=[rates - lo, hi - rates], fmt="none", ecolor="0.2", capsize=5, lw=1.3)
    for xi, lab, r in zip(x, labels, rates, strict=True):
        k, n = summaries[lab]["successes"], summaries[lab]["n"]
        # White on the bar; black above an empty or very short bar, where white would be invisible.
        short = r < 12
        ax.text(
            xi,
            r + 1.5 if short else 1.5,
            f"{r:.0f} %\n{k}/{n}",
            ha="center",
            va="bottom",
            fontsize=8,
            color="black" if short else "white",
            fontweight="bold",
        )
    shown_paper = False
    for xi, lab in zip(x, labels, strict=True):
        if lab not in paper_points:
            continue
        pct, ci, _name = paper_points[lab]
        yerr = None if ci is None else [[pct - ci[0]], [ci[1] - pct]]
        ax.errorbar(
            xi + 0.38,
            pct,
            yerr=yerr,
            fmt="D",
            color=_PAPER_COLOR,
            ms=7,
            capsize=4,
            lw=1.0,
            label=None if shown_paper else "paper (printed value and CI)",
        )
        shown_paper = True
    ax.set_xticks(x, [lab.replace(" (", "\n(") for lab in labels], fontsize=9)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_xlim(-0.6, len(labels) - 0.4)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    ax.set_title(_title("Success rate", is_tiny))
    return _save(fig, path)


def plot_steps_hist(
    path: Path,
    records: Mapping[str, Sequence[Mapping[str, Any]]],
    paper_means: Mapping[str, float],
    colors: Mapping[str, Any],
    is_tiny: bool,
) -> Path:
    """Histogram of steps over successful episodes, one panel per policy on a shared x axis.

    paper_means maps a policy label to the paper's mean steps in real policy steps (dashed line).
    """
    labels = list(records)
    steps = {lab: np.array([r["steps"] for r in records[lab] if r["outcome"] == "success"]) for lab in labels}
    all_steps = np.concatenate([s for s in steps.values() if s.size] or [np.array([0])])
    extra = list(paper_means.values())
    top = max(float(all_steps.max()), max(extra) if extra else 0.0, 1.0)
    bins = np.linspace(0.0, top * 1.05, 31)
    fig = _figure(8.0, 1.6 * len(labels) + 1.4)
    axes = np.atleast_1d(fig.subplots(len(labels), 1, sharex=True))
    for ax, lab in zip(axes, labels, strict=True):
        s = steps[lab]
        c = colors[lab]
        if s.size:
            ax.hist(s, bins=bins, color=c, alpha=0.8)
            ax.axvline(s.mean(), color=c, lw=2, label=f"ours: mean {s.mean():.1f} (n={s.size})")
        else:
            ax.text(0.5, 0.5, "no successful episode", transform=ax.transAxes, ha="center", va="center")
        if lab in paper_means:
            ax.axvline(
                paper_means[lab],
                color=_PAPER_COLOR,
                ls="--",
                lw=1.5,
                label=f"paper: mean {paper_means[lab]:.1f} (real steps)",
            )
        ax.set_ylabel("episodes", fontsize=8)
        ax.set_title(lab, fontsize=9, loc="left")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("policy steps to success")
    fig.suptitle(_title("Steps over successful episodes", is_tiny))
    return _save(fig, path)


def plot_bc_loss(
    path: Path,
    history: Mapping[str, Sequence[float | None]],
    paper_final: float | None,
    is_tiny: bool,
) -> Path:
    """BC training and validation loss per epoch (log scale) and the learning rate on a second axis."""
    epoch = np.asarray(history["epoch"], dtype=float)
    fig = _figure(8.0, 4.6)
    ax = fig.subplots()
    train = np.array([np.nan if v is None else v for v in history["train_loss"]], dtype=float)
    val = np.array([np.nan if v is None else v for v in history["val_loss"]], dtype=float)
    ax.plot(epoch, train, "-o", ms=3, color="tab:blue", label="train loss")
    if np.isfinite(val).any():
        ax.plot(epoch, val, "-s", ms=3, color="tab:orange", label="validation loss")
    if paper_final is not None:
        ax.axhline(
            paper_final,
            color=_PAPER_COLOR,
            ls="--",
            lw=1.2,
            label=f"paper: final loss about {paper_final} (their epochs differ)",
        )
    positive = np.concatenate([train[np.isfinite(train) & (train > 0)], val[np.isfinite(val) & (val > 0)]])
    if positive.size:
        ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE loss")
    ax.grid(alpha=0.3, which="both")
    lr = np.array([np.nan if v is None else v for v in history["lr"]], dtype=float)
    handles, names = ax.get_legend_handles_labels()
    if np.isfinite(lr).any():
        ax_lr = ax.twinx()
        ax_lr.plot(epoch, lr, ":", color="tab:green", lw=1.5, label="learning rate (right axis)")
        if np.all(lr[np.isfinite(lr)] > 0):
            ax_lr.set_yscale("log")
        ax_lr.set_ylabel("learning rate", color="tab:green")
        h2, n2 = ax_lr.get_legend_handles_labels()
        handles, names = handles + h2, names + n2
    ax.legend(handles, names, fontsize=8, loc="upper right")
    ax.set_title(_title("Behaviour-cloning loss", is_tiny))
    return _save(fig, path)


def plot_model_comparison(
    path: Path,
    groups: Sequence[Mapping[str, Any]],
    is_tiny: bool,
) -> Path:
    """Grouped bars per model: our success % (Wilson CI) and the paper's (printed CI) side by side.

    Each group is {"name", "ours": (pct, lo, hi, k, n) or None, "paper": (pct, ci or None) or None}.
    """
    fig = _figure(max(6.0, 2.0 * len(groups) + 2.0), 5.0)
    ax = fig.subplots()
    w = 0.38
    x = np.arange(len(groups))
    shown = set()
    for xi, g in zip(x, groups, strict=True):
        if g.get("ours") is not None:
            pct, lo, hi, k, n = g["ours"]
            ax.bar(
                xi - w / 2,
                pct,
                w,
                color="tab:blue",
                alpha=0.85,
                label=None if "o" in shown else "ours (95 % Wilson CI)",
            )
            ax.errorbar(xi - w / 2, pct, yerr=[[pct - lo], [hi - pct]], fmt="none", ecolor="0.2", capsize=4)
            ax.text(
                xi - w / 2,
                1.5,
                f"{pct:.0f} %\n{k}/{n}",
                ha="center",
                va="bottom",
                fontsize=8,
                color="white",
                fontweight="bold",
            )
            shown.add("o")
        if g.get("paper") is not None:
            pct, ci = g["paper"]
            ax.bar(xi + w / 2, pct, w, color="0.6", alpha=0.9, label=None if "p" in shown else "paper (printed CI)")
            if ci is not None:
                ax.errorbar(xi + w / 2, pct, yerr=[[pct - ci[0]], [ci[1] - pct]], fmt="none", ecolor="0.2", capsize=4)
            ax.text(xi + w / 2, 1.5, f"{pct:.0f} %", ha="center", va="bottom", fontsize=8, color="black")
            shown.add("p")
    ax.set_xticks(x, [g["name"] for g in groups], fontsize=9)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(_title("Success rate by vision-language model (BC student)", is_tiny))
    return _save(fig, path)


def plot_spatial_probe(
    path: Path,
    rows: Sequence[Mapping[str, Any]],
    is_tiny: bool,
) -> Path:
    """Same-cell vs different-cell cosine distance (mean and std) per model; ours and the paper's rows.

    Each row is {"name", "same_mean", "same_std", "diff_mean", "diff_std", "ours": bool}.
    """
    fig = _figure(max(6.0, 1.8 * len(rows) + 2.0), 4.8)
    ax = fig.subplots()
    w = 0.38
    x = np.arange(len(rows))
    for xi, r in zip(x, rows, strict=True):
        hatch = None if r["ours"] else "//"
        ax.bar(
            xi - w / 2,
            r["same_mean"],
            w,
            yerr=r["same_std"],
            capsize=4,
            color="tab:green",
            alpha=0.8,
            hatch=hatch,
            edgecolor="0.2",
            label="same cell" if xi == 0 else None,
        )
        ax.bar(
            xi + w / 2,
            r["diff_mean"],
            w,
            yerr=r["diff_std"],
            capsize=4,
            color="tab:purple",
            alpha=0.8,
            hatch=hatch,
            edgecolor="0.2",
            label="different cell" if xi == 0 else None,
        )
        if r["same_mean"] > 0:
            rel = 100 * (r["diff_mean"] - r["same_mean"]) / r["same_mean"]
            top = max(r["same_mean"] + r["same_std"], r["diff_mean"] + r["diff_std"])
            ax.text(xi, top * 1.03, f"{rel:+.1f} %", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(x, [r["name"] for r in rows], fontsize=8)
    ax.set_ylabel("cosine distance (mean ± std)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper left", fontsize=8, title="hatched = paper", title_fontsize=8)
    ax.set_title(_title("Spatial probe: same vs different grid cell (label: relative difference)", is_tiny))
    ax.set_ylim(0, ax.get_ylim()[1] * 1.1)
    return _save(fig, path)
