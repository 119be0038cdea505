"""PNG plots for evaluation reports (matplotlib, Agg canvas, no pyplot global state).

Each function takes already-validated data (summaries from ``metrics.summarize``, records sorted by
``(seed, episode)``) and writes one PNG. Figures are built with ``matplotlib.figure.Figure`` so that
plotting from several threads, or in a process that also uses pyplot, cannot interfere.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

log = logging.getLogger(__name__)

_DPI = 120
_PAPER_COLOR = "black"


def _figure(width_in: float, height_in: float) -> Figure:
    from matplotlib.figure import Figure  # lazy: keep module import cheap

    return Figure(figsize=(width_in, height_in), layout="constrained")


def policy_colors(labels: Sequence[str]) -> dict[str, Any]:
    """One fixed colour per policy label, in label order, shared by every plot of a report."""
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {label: cmap(i % 10) for i, label in enumerate(labels)}


def _save(fig: Figure, path: Path, title: str, is_tiny: bool, ax: Axes | None = None) -> Path:
    """Titles the figure (or its one axes ``ax``) and writes it; a tiny encoder's plot says it is a system test."""
    title += "\n(tiny random-weight encoder: a system test, not a model result)" if is_tiny else ""
    if ax is None:
        fig.suptitle(title)
    else:
        ax.set_title(title)
    fig.savefig(path, dpi=_DPI)
    log.debug("wrote %s", path)
    return path


def plot_returns(
    path: Path,
    records: Mapping[str, Sequence[Mapping[str, Any]]],
    colors: Mapping[str, Any],
    is_tiny: bool,
) -> Path:
    """Episode returns per setting as a strip (left: one dot per episode, x = failed) and as an empirical CDF
    (right). Episodes are independent draws, so no line joins them."""
    fig = _figure(12.0, 4.8)
    ax_ep, ax_cdf = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.4, 1.0]})
    jitter = np.random.default_rng(0)  # fixed: the same data gives the same picture
    labels = list(records)
    for i, label in enumerate(labels):
        recs = records[label]
        ret = np.array([float(r["return"]) for r in recs])
        failed = np.array([r["outcome"] != "success" for r in recs], dtype=bool)
        c = colors[label]
        x = i + jitter.uniform(-0.25, 0.25, size=len(ret))
        ax_ep.scatter(x[~failed], ret[~failed], s=14, color=c, alpha=0.8, marker="o")
        ax_ep.scatter(x[failed], ret[failed], s=22, color=c, alpha=0.9, marker="x")
        if len(ret):
            srt = np.sort(ret)
            ax_cdf.step(srt, np.arange(1, len(srt) + 1) / len(srt), where="post", color=c, lw=1.6, label=label)
    ax_ep.set_xticks(np.arange(len(labels)), [_wrap(lab) for lab in labels], fontsize=8)
    ax_ep.set_ylabel("episode return (cumulative reward)")
    ax_ep.set_title("Return of each episode (o = success, x = failure)")
    ax_ep.grid(axis="y", alpha=0.3)
    ax_cdf.set_xlabel("episode return")
    ax_cdf.set_ylabel("fraction of episodes with return <= x")
    ax_cdf.set_ylim(0, 1.02)
    ax_cdf.set_title("Distribution of returns (further right = better)")
    ax_cdf.grid(alpha=0.3)
    ax_cdf.legend(loc="upper left", fontsize=7)
    return _save(fig, path, "Episode returns", is_tiny)


def _wrap(label: str) -> str:
    return label.replace(" (", "\n(")


def plot_success(
    path: Path,
    seeds: Mapping[str, Mapping[str, Any]],
    paper_points: Mapping[str, tuple[float, tuple[float, float] | None, str]],
    colors: Mapping[str, Any],
    is_tiny: bool,
) -> Path:
    """Success rate per setting: the pooled rate with its 95 % Wilson interval, each seed's rate as a dot, and
    the paper's figure as a marker where one is given.

    seeds maps a setting to :func:`services.evaluator.metrics.across_seeds` of its students; paper_points
    maps a setting to (success %, printed 95 % CI in % or None, paper row label).
    """
    labels = list(seeds)
    fig = _figure(max(6.0, 1.5 * len(labels) + 2.5), 5.0)
    ax = fig.subplots()
    x = np.arange(len(labels))
    rates = np.array([100 * seeds[lab]["pooled_rate"] for lab in labels])
    lo = np.array([100 * seeds[lab]["pooled_ci95"][0] for lab in labels])
    hi = np.array([100 * seeds[lab]["pooled_ci95"][1] for lab in labels])
    ax.bar(
        x, rates, width=0.6, color=[colors[lab] for lab in labels], alpha=0.85, label="ours, pooled (95 % Wilson CI)"
    )
    ax.errorbar(x, rates, yerr=[rates - lo, hi - rates], fmt="none", ecolor="0.2", capsize=5, lw=1.3)
    shown_seed = False
    for xi, lab in enumerate(labels):  # xi == x[xi]: an int, which Axes.text is typed to take
        per = [100 * r for r in seeds[lab]["rates"]]
        if len(per) > 1:
            offsets = np.linspace(-0.18, 0.18, len(per))
            ax.plot(xi + offsets, per, "o", ms=4, mfc="white", mec="0.15", label=None if shown_seed else "one BC seed")
            shown_seed = True
        # Above the interval, in black: never on an error bar, never white on an empty bar.
        k, n = seeds[lab]["successes"], seeds[lab]["n"]
        top = max(hi[xi], max(per, default=0.0))
        ax.text(xi, min(top + 2.0, 101.0), f"{rates[xi]:.0f} %\n{k}/{n}", ha="center", va="bottom", fontsize=8)
    shown_paper = False
    for xi, lab in enumerate(labels):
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
    ax.set_xticks(x, [_wrap(lab) for lab in labels], fontsize=9)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 115)
    ax.set_yticks(np.arange(0, 101, 20))
    ax.set_xlim(-0.6, len(labels) - 0.4)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    return _save(fig, path, "Success rate", is_tiny, ax)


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
    return _save(fig, path, "Steps over successful episodes", is_tiny)


def plot_bc_loss(
    path: Path,
    histories: Mapping[str, Mapping[str, Sequence[float | None]]],
    paper_final: float | None,
    is_tiny: bool,
    kept: Sequence[int] | None = None,
) -> Path:
    """BC training (dashed) and validation (solid) loss per epoch for each student (log scale), the epoch
    whose weights were kept marked with a star (``kept``: its index per history)."""
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    fig = _figure(8.0, 4.6)
    ax = fig.subplots()
    positive = []
    for j, (label, history) in enumerate(histories.items()):
        c = cmap(j % 10)
        epoch = np.asarray(history["epoch"], dtype=float)
        train = np.array([np.nan if v is None else v for v in history["train_loss"]], dtype=float)
        val = np.array([np.nan if v is None else v for v in history["val_loss"]], dtype=float)
        ax.plot(epoch, train, "--", lw=1.0, color=c, alpha=0.8, label=f"{label}: train")
        if np.isfinite(val).any():
            ax.plot(epoch, val, "-", lw=1.6, color=c, label=f"{label}: validation")
        if kept is not None:
            i = kept[j]
            y = val[i] if np.isfinite(val[i]) else train[i]
            ax.plot(epoch[i], y, "*", ms=12, color=c, mec="black", label=None if j else "epoch kept")
        positive.append(train[np.isfinite(train) & (train > 0)])
        positive.append(val[np.isfinite(val) & (val > 0)])
    if paper_final is not None:
        ax.axhline(
            paper_final,
            color=_PAPER_COLOR,
            ls=":",
            lw=1.2,
            label=f"paper: about {paper_final} (their loss; epochs differ)",
        )
    if np.concatenate(positive).size:
        ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE loss")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper right", ncol=2 if len(histories) > 3 else 1)
    return _save(fig, path, "Behaviour-cloning loss", is_tiny, ax)


def plot_model_comparison(path: Path, groups: Sequence[Mapping[str, Any]], is_tiny: bool) -> Path:
    """Grouped bars per model: our success % (Wilson CI) and the paper's (printed CI) side by side.

    Each group is {"name", "ours": (pct, lo, hi, k, n) or None, "paper": (pct, ci or None) or None}. Every
    label stands above its bar's interval, in black, so none sits on an error bar or vanishes on an empty bar.
    """
    fig = _figure(max(6.0, 2.0 * len(groups) + 2.0), 5.2)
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
            ax.text(xi - w / 2, max(hi, pct) + 2.0, f"{pct:.0f} %\n{k}/{n}", ha="center", va="bottom", fontsize=8)
            shown.add("o")
        if g.get("paper") is not None:
            pct, ci = g["paper"]
            ax.bar(xi + w / 2, pct, w, color="0.6", alpha=0.9, label=None if "p" in shown else "paper (printed CI)")
            top = pct
            if ci is not None:
                ax.errorbar(xi + w / 2, pct, yerr=[[pct - ci[0]], [ci[1] - pct]], fmt="none", ecolor="0.2", capsize=4)
                top = max(pct, ci[1])
            ax.text(xi + w / 2, top + 2.0, f"{pct:.0f} %", ha="center", va="bottom", fontsize=8)
            shown.add("p")
    ax.set_xticks(x, [g["name"] for g in groups], fontsize=9)
    ax.set_ylabel("success rate (%)")
    # Room above 100 % for the labels of a full bar; the legend goes below the axes, clear of every bar.
    ax.set_ylim(0, 118)
    ax.set_yticks(np.arange(0, 101, 20))
    ax.grid(axis="y", alpha=0.3)
    fig.legend(loc="outside lower center", ncols=2, fontsize=8, frameon=False)
    return _save(fig, path, "Success rate by vision-language model (BC student)", is_tiny, ax)


def plot_spatial_probe(path: Path, rows: Sequence[Mapping[str, Any]], is_tiny: bool) -> Path:
    """Same-cell vs different-cell cosine distance (mean and std) per model, our rows and the paper's each on
    an axis of its own (ours are far smaller with a tiny encoder; on one linear axis they would be invisible),
    and the relative difference (different - same) / same of every row on one shared axis, where the scales
    do not matter.

    Each row is {"name", "same_mean", "same_std", "diff_mean", "diff_std", "ours": bool}.
    """
    ours = [r for r in rows if r["ours"]]
    theirs = [r for r in rows if not r["ours"]]
    panels = [(p, t) for p, t in ((ours, "ours"), (theirs, "the paper's Table 1")) if p]
    widths = [max(1.2, len(p)) for p, _ in panels] + [max(1.5, 0.8 * len(rows))]
    fig = _figure(max(8.0, 1.6 * len(rows) + 5.0), 4.8)
    axes = fig.subplots(1, len(panels) + 1, gridspec_kw={"width_ratios": widths})
    w = 0.38
    for ax, (prs, title) in zip(axes, panels, strict=False):
        x = np.arange(len(prs))
        hatch = "//" if title != "ours" else None
        for xi, r in zip(x, prs, strict=True):
            for dx, key, color, label in (
                (-w / 2, "same", "tab:green", "same cell"),
                (w / 2, "diff", "tab:purple", "different cell"),
            ):
                ax.bar(
                    xi + dx,
                    r[f"{key}_mean"],
                    w,
                    yerr=r[f"{key}_std"],
                    capsize=4,
                    color=color,
                    alpha=0.8,
                    hatch=hatch,
                    edgecolor="0.2",
                    label=label if xi == 0 else None,
                )
        ax.set_xticks(x, [_wrap(r["name"]) for r in prs], fontsize=8)
        ax.set_ylabel("cosine distance (mean ± std)")
        ax.set_ylim(bottom=0)
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
        ax.grid(axis="y", alpha=0.3)
        ax.set_title(f"{title}: its own scale", fontsize=9)
    # One legend below the panels: inside, it would sit on the tall error bars of a panel.
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=2, fontsize=8, frameon=False)
    ax_rel = axes[-1]
    rel = [100 * (r["diff_mean"] - r["same_mean"]) / r["same_mean"] if r["same_mean"] > 0 else np.nan for r in rows]
    x = np.arange(len(rows))
    colors = ["tab:blue" if r["ours"] else "0.6" for r in rows]
    ax_rel.bar(x, np.nan_to_num(rel), 0.6, color=colors, edgecolor="0.2", hatch=None)
    for i, (r, v) in enumerate(zip(rows, rel, strict=True)):
        text = "n/a" if not np.isfinite(v) else f"{v:+.1f} %"
        ax_rel.text(i, max(0.0, v if np.isfinite(v) else 0.0), text, ha="center", va="bottom", fontsize=8)
        if not r["ours"]:
            ax_rel.patches[i].set_hatch("//")
    ax_rel.axhline(0, color="0.2", lw=0.8)
    ax_rel.set_xticks(x, [_wrap(r["name"]) for r in rows], fontsize=7)
    ax_rel.set_ylabel("(different - same) / same (%)")
    ax_rel.set_title("relative difference: one scale for all", fontsize=9)
    ax_rel.grid(axis="y", alpha=0.3)
    lo, hi = ax_rel.get_ylim()
    ax_rel.set_ylim(min(lo, 0.0), hi * 1.12 if hi > 0 else 1.0)
    return _save(fig, path, "Spatial probe: cosine distance to the reference, same vs different grid cell", is_tiny)


def plot_dagger_curve(
    path: Path,
    chains: Sequence[tuple[str, Sequence[Mapping[str, Any]], Mapping[str, Any] | None]],
    is_tiny: bool,
) -> Path:
    """DAgger's learning curves, one per chain (name, points, bc): one point per iteration (``labels``: the
    expert labels learnt from; ``success_rates``: one per BC seed), the seeds as dots and their mean as a line,
    each point named by its iteration and beta (iteration 0 is BC on the demonstrations); ``bc``: BC on as
    many expert episodes, a diamond in the chain's colour."""
    fig = _figure(6.8, 4.4)
    ax = fig.subplots()
    colours = ("tab:blue", "tab:green", "tab:purple", "tab:red")
    for k, ((name, points, bc), colour) in enumerate(zip(chains, colours, strict=False)):
        xs = [p["labels"] for p in points]
        means = [100 * float(np.mean(p["success_rates"])) for p in points]
        for p in points:
            rates = [100 * r for r in p["success_rates"]]
            ax.scatter([p["labels"]] * len(rates), rates, color=colour, alpha=0.35, s=16, zorder=3)
        ax.plot(xs, means, marker="o", color=colour, label=f"{name}, mean over BC seeds; dots: seeds", zorder=4)
        if bc is not None:
            rates = [100 * r for r in bc["success_rates"]]
            ax.scatter([bc["labels"]] * len(rates), rates, color=colour, alpha=0.35, s=16, zorder=3)
            ax.scatter(
                [bc["labels"]],
                [float(np.mean(rates))],
                marker="D",
                s=60,
                color=colour,
                edgecolor="black",
                zorder=5,
                label=f"BC on as many expert episodes ({name})",
            )
        for p, x, y in zip(points, xs, means, strict=True):
            ax.annotate(
                f"it {p['iteration']}, β={p['beta']:.2g}",
                (x, y),
                textcoords="offset points",
                xytext=(0, 8 if k == 0 else -14 * k),  # the other chains' names below their points: no overlap
                color=colour,
            )
    ax.set_xlabel("expert labels learnt from (policy steps)")
    ax.set_ylabel("success (%)")
    ax.set_ylim(-4, 108)
    ax.margins(x=0.15)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize="small")
    return _save(fig, path, "DAgger: success per iteration", is_tiny, ax)
