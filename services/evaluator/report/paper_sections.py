"""The sections of report.md that set our numbers beside the paper's: training (BC loss) and the paper's figures."""

from __future__ import annotations

from vlnav.services.evaluator import paper
from vlnav.services.evaluator.metrics import wilson_interval
from vlnav.services.evaluator.report.data import ReportData
from vlnav.services.evaluator.report.history import best_epoch
from vlnav.services.evaluator.report.markdown import num, pct_ci, steps_cell, table

PAPER_HEADER = [
    "paper row",
    "n",
    "success %",
    "95 % CI as printed",
    "Wilson 95 % CI on the paper's counts",
    "steps (successes) as printed: mean (min–max)",
    "in real policy steps",
    "source",
]


def paper_row_cells(row: paper.PaperPolicyResult) -> list[str]:
    """One row of the paper's table under PAPER_HEADER: as printed, and in real policy steps."""
    lo, hi = wilson_interval(row.successes, row.n_episodes)
    printed_ci = "–" if row.ci95_pct is None else f"[{row.ci95_pct[0]:.1f}, {row.ci95_pct[1]:.1f}]"
    if row.steps_mean is None:
        printed, real = "–", "–"
    else:
        rng = "" if row.steps_min is None else f" ({row.steps_min:.0f}–{row.steps_max:.0f})"
        printed = f"{row.steps_mean:.1f}{rng}"
        rng_r = (
            ""
            if row.steps_min is None
            else (f" ({row.real_steps(row.steps_min):.0f}–{row.real_steps(row.steps_max):.0f})")
        )
        real = f"{row.real_steps(row.steps_mean):.1f}{rng_r}" + (" ÷3" if row.steps_triple_counted else "")
    return [
        row.label,
        str(row.n_episodes),
        f"{row.success_pct:.1f}",
        printed_ci,
        f"[{100 * lo:.1f}, {100 * hi:.1f}]",
        printed,
        real,
        row.source,
    ]


def training_section(data: ReportData) -> list[str]:
    """Each student's losses at the epoch kept, beside the paper's final BC loss; nothing without histories."""
    if not data.histories:
        return []
    L = [
        "## Training",
        "",
        f"The paper's BC loss settled \"around {paper.BC_LOSS_PAPER_FINAL}\" (Sec. Results, 'Learning Dynamics'); "
        "whether on training or held-out data is not said, and its epochs differ from ours "
        f"({paper.BC_LOSS_NOTE}; the authors' logs by epoch: {paper.BC_LOSS_CODE_BY_EPOCH}). The comparable "
        "figure of ours is the validation loss on held-out episodes at the epoch kept.",
        "",
    ]
    rows = []
    for lab, h in data.histories.items():
        i = best_epoch(h)
        rows.append(
            [
                lab,
                f"{h['epoch'][i]:g} of {len(h['epoch'])}",
                num(h["val_loss"][i], 4),
                num(h["train_loss"][i], 4),
                paper.BC_LOSS_PAPER_FINAL,
            ]
        )
    return L + table(["student", "epoch kept", "validation loss", "train loss", "paper"], rows)


def paper_section(data: ReportData) -> list[str]:
    """The paper's figures as printed, and ours beside them when the encoder is the paper's model."""
    comparable = data.comparable
    L = ["## The paper's figures" + ("" if comparable else " (not comparable with ours)"), ""]
    if not comparable:
        L += [
            f"Our encoder `{data.meta['model']}` is not the paper's model, so the paper's numbers stand here "
            "on their own, for reference, not beside ours.",
            "",
        ]
    L += [
        "As printed, with where each number comes from. The paper's intervals match a normal approximation; "
        "the Wilson interval on the paper's counts is given for a like-for-like view. The authors' BC "
        "evaluation counted every policy step three times (reference-code.md: every BC count is divisible by "
        "3), so their BC step counts are divided by 3 to give real policy steps; the expert's were counted "
        "correctly.",
        "",
    ]
    L += table(PAPER_HEADER, [paper_row_cells(r) for r in paper.POLICY_RESULTS.values()])
    L += ["From the authors' evaluation logs (reference-code.md):", ""]
    L += [f"- {paper.POLICY_RESULTS[k].label}: {v}" for k, v in paper.CODE_FACTS.items()] + [""]
    L += [
        f"Color-only prompts in the paper: {paper.COLOR_ONLY_PAPER}. Learned-policy returns in the paper: "
        f"about {paper.BC_RETURN_RANGE_PAPER[0]:g} to {paper.BC_RETURN_RANGE_PAPER[1]:g} "
        "(Sec. Results, 'Reward and Consistency'; reward scale not stated, so not comparable to ours).",
        "",
    ]
    if not comparable:
        return L
    rows = []
    for name, key in data.paper_match.items():
        if key is None:
            continue
        sd, pr = data.seeds[name], paper.POLICY_RESULTS[key]
        p_steps = "–" if pr.steps_mean is None else f"{pr.real_steps(pr.steps_mean):.1f}"
        steps = [data.summaries[lab]["steps_success"] for lab in data.settings[name]]
        rows.append(
            [
                name,
                pr.label,
                pct_ci(sd["pooled_rate"], sd["pooled_ci95"]),
                f"{pr.success_pct:.1f}",
                " / ".join(steps_cell(st) for st in steps),
                p_steps,
            ]
        )
    L += ["### Ours beside the paper", ""]
    L += table(
        [
            "our setting",
            "paper row",
            "ours: pooled success % [95 % CI]",
            "paper: success %",
            "ours: steps mean (min–max)",
            "paper: real steps mean",
        ],
        rows,
    )
    return L
