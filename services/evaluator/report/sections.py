"""report.md, one function per section: each takes the run's ReportData and gives its lines (none where it
has nothing to say); report_markdown joins them in SECTIONS' order."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from typing import Any

from vlnav.common import fingerprint
from vlnav.common.machine import COMPUTED_ON, describe_identity
from vlnav.services.evaluator import paper
from vlnav.services.evaluator.metrics import FAILURE_KINDS
from vlnav.services.evaluator.report.checks import META_FIELDS
from vlnav.services.evaluator.report.data import ReportData
from vlnav.services.evaluator.report.markdown import fmt_any, num, pct_ci, seed_cell, steps_cell, table, tiny_banner
from vlnav.services.evaluator.report.paper_sections import paper_section, training_section


def title_section(data: ReportData) -> list[str]:
    """The title, and the warning that heads a run whose numbers cannot stand beside the paper's."""
    meta = data.meta
    L = ["# vlnav evaluation report", ""]
    if meta["is_tiny"]:
        L += [f"> **WARNING: {tiny_banner(meta['model'])}.**", ""]
    elif not data.comparable:
        what = meta.get("encoder", meta["model"])
        L += [f"> **{paper.not_paper_model_note(meta['model'])}** Encoder: {what}.", ""]
    return L


def settings_section(data: ReportData) -> list[str]:
    """Every setting of the run, the task definition that applies, and any policy short of its episodes."""
    meta = data.meta
    L = ["## Settings", "", "Every choice that decides the result (what the paper fixes, and what we chose).", ""]
    rows = [[desc, f"`{meta[k]}`" if k == "model" else meta[k]] for k, (_, desc) in META_FIELDS.items()]
    rows += [
        [k, describe_identity(meta[k]) if k == COMPUTED_ON and isinstance(meta[k], dict) else fmt_any(meta[k])]
        for k in meta
        if k not in META_FIELDS
    ]
    L += table(["setting", "value"], rows)
    L += [
        f"The task as the paper's text defines it: {paper.TASK_PAPER_TEXT}. As the authors' code ran it: "
        f"{paper.TASK_CODE}. Our profile `{meta['profile']}` decides which applies here. "
        f"{paper.anchor_note(str(meta['profile']))}",
        "",
    ]
    for lab, s in data.summaries.items():
        if meta["eval_episodes"] and s["n"] != meta["eval_episodes"]:
            L += [f"Note: policy *{lab}* has {s['n']} episodes, meta says {meta['eval_episodes']}.", ""]
    return L


def results_section(data: ReportData) -> list[str]:
    """Success per setting: each seed's, the mean and spread between seeds, and the pooled rate."""
    summaries = data.summaries
    many = any(len(labs) > 1 for labs in data.settings.values())
    L = [
        "## Results",
        "",
        "Success over the evaluation episodes (the same episodes for every policy). "
        + (
            "A setting trained with several BC seeds gives each seed's success, their mean ± the sample std "
            "between seeds (range in brackets), and the pooled rate over all its episodes with a 95 % Wilson "
            "interval (which counts every episode as independent, so it understates the between-seed spread). "
            if many
            else "Success with a 95 % Wilson interval. "
        )
        + "Steps are real policy steps over successful episodes.",
        "",
    ]
    rows = []
    for name, labs in data.settings.items():
        sd = data.seeds[name]
        pooled = [summaries[lab] for lab in labs]
        fails = {k: sum(s["failures"][k] for s in pooled) for k in FAILURE_KINDS}
        steps = [s["steps_success"] for s in pooled if s["steps_success"]["n"]]
        mean_steps = sum(st["mean"] * st["n"] for st in steps) / sum(st["n"] for st in steps) if steps else None
        rows.append(
            [
                name,
                sd["seeds"],
                " / ".join(f"{summaries[lab]['successes']}/{summaries[lab]['n']}" for lab in labs),
                seed_cell(sd),
                pct_ci(sd["pooled_rate"], sd["pooled_ci95"]),
                num(mean_steps),
                *[fails[k] for k in FAILURE_KINDS],
            ]
        )
    return L + table(
        [
            "setting",
            "seeds",
            "successes per seed",
            "success %: mean ± std (range)",
            "pooled success % [95 % CI]",
            "steps (successes)",
            *[f"fail: {k}" for k in FAILURE_KINDS],
        ],
        rows,
    )


def paired_section(data: ReportData) -> list[str]:
    """The McNemar tests between settings, and the pairs that could not be paired, with why."""
    L = ["## Paired tests", ""]
    if not data.comparisons:
        return L + ["Nothing to pair (one policy, or no expert and no comparisons asked for).", ""]
    L += [
        "Episodes matched by (seed, episode); with several BC seeds, seed k of one setting is paired with "
        "seed k of the other (a single-policy setting such as the expert with every seed), and the "
        "discordant pairs are pooled into one McNemar exact test. A small p says the two success rates "
        "differ beyond chance on these episodes. The episodes recur once per seed, so the pooled test "
        "counts a hard episode once per seed: the per-seed p values, each seed's own test, are the "
        "conservative view.",
        "",
    ]
    rows, errors = [], []
    for p in data.comparisons.values():
        if "error" in p:
            errors.append(f"- *{p['a']}* vs *{p['b']}*: not paired: {p['error']}")
            continue
        per = ", ".join(f"{v:.2g}" for v in p["per_pair_p"]) if p["runs"] > 1 else "–"
        rows.append(
            [
                p["a"],
                p["b"],
                p["n"],
                p["only_a"],
                p["only_b"],
                f"{100 * p['difference']:+.1f}",
                f"{p['mcnemar_p']:.3g}",
                per,
            ]
        )
    if rows:
        L += table(
            ["a", "b", "pairs", "only a succeeds", "only b succeeds", "a − b (points)", "McNemar p", "per seed"],
            rows,
        )
    return L + errors + ([""] if errors else [])


def controls_section(data: ReportData) -> list[str]:
    """How to read the controls, in a run that evaluated them."""
    if not data.controls:
        return []
    return ["## How to read the controls", "", controls_explained(data.meta), ""]


def controls_explained(meta: Mapping[str, Any]) -> str:
    """What each control says, for this run's instruction rule."""
    update = str(meta.get("instruction update", "episode"))
    if update == "episode":
        words = (
            'The spatial instruction ("... which is to your left / right / straight ahead") is computed once, '
            "at the episode's first step, and kept (the paper's Algorithm 1): it tells where the target was at "
            "the start, not where it is after the robot turns. "
        )
    else:
        words = (
            f"The spatial instruction is recomputed from privileged state (instruction update: {update}): the "
            "simulator puts the target's current direction into the words, so a student that reads them is "
            "handed a bearing sensor and can steer without the image. "
        )
    return (
        words + "The controls say what each input contributes. The **text-only** student (instruction embedding "
        'alone) shows how far the words carry; the **color-only** student ("Go to the red ball", no direction) '
        "must find the target in the image; the **image-only** student gets no instruction, so it cannot know "
        "which sphere is meant: at best it reaches some sphere. It is not a chance floor either, since episodes "
        "also end out of bounds, at a wrong sphere or at the step limit. If the joint student is no better "
        "than text-only, the image adds little; if color-only is far below the joint student, the direction "
        "words do the work."
    )


def policies_section(data: ReportData) -> list[str]:
    """Every policy on its own (each BC seed a row): success, steps, return, path ratio, failures."""
    L = ["### Each policy", ""]
    rows = []
    for lab, s in data.summaries.items():
        ret = s["return"]
        rows.append(
            [
                lab,
                s["n"],
                pct_ci(s["success_rate"], s["success_ci95"]),
                steps_cell(s["steps_success"]),
                f"{ret['mean']:.2f} ± {num(ret['std'], 2)}",
                num(s["path_ratio"]["mean"], 2),
                *[s["failures"][k] for k in FAILURE_KINDS],
            ]
        )
    L += table(
        [
            "policy",
            "episodes",
            "success % [95 % CI]",
            "steps: mean (min–max)",
            "return: mean ± std",
            "path ratio",
            *[f"fail: {k}" for k in FAILURE_KINDS],
        ],
        rows,
    )
    return L + ["Path ratio = path length / straight-line distance over successes (1.0 = straight).", ""]


def targets_section(data: ReportData) -> list[str]:
    """Success per setting and target sphere, the targets in the order of their index."""
    targets: dict[int, str] = {}
    for s in data.summaries.values():
        for tname, t in s["per_target"].items():
            targets.setdefault(t["target"], tname)
    order = [targets[t] for t in sorted(targets)]
    rows = []
    for name, labs in data.settings.items():
        cells = []
        for tname in order:
            ts = [data.summaries[lab]["per_target"].get(tname) for lab in labs]
            k, n = sum(t["successes"] for t in ts if t), sum(t["n"] for t in ts if t)
            cells.append("–" if n == 0 else f"{k}/{n} ({100 * k / n:.0f} %)")
        rows.append([name, *cells])
    return ["### Success by target", ""] + table(["setting", *order], rows)


def fingerprints_section(data: ReportData) -> list[str]:
    """The short digests, and what a CPU result's last bits depend on."""
    L = ["## Fingerprints", ""]
    L += [
        "sha256 (first 12 hex digits; the whole digest in report.json): two runs of one command repeat bit for "
        "bit when these match. Demonstrations: embeddings, actions and episode ids in canonical order; "
        "checkpoints: the weights file; outcomes: (seed, episode, target, outcome, steps, return) of every "
        "episode.",
        "",
    ]
    rows = [[what, name, fingerprint.short(h)] for what, t in data.fingerprints.items() for name, h in t.items()]
    L += table(["what", "of", "sha256"], rows)
    if isinstance(data.meta.get(COMPUTED_ON), dict):
        L += [
            f"Computed on: {describe_identity(data.meta[COMPUTED_ON])}. The last bits of a CPU result follow the "
            "kernels torch picks for the CPU capability, the torch build and the thread count: fingerprints are "
            "comparable between runs where these match (`vlnav report` says when they do not).",
            "",
        ]
    return L


def plots_section(data: ReportData) -> list[str]:
    """The plots as images with their captions; a picture made elsewhere too, anything else as a link."""
    comparable, paths = data.comparable, data.paths
    L = ["## Plots", ""]
    captions = {
        "success_png": "Success rate per setting: the pooled rate with its 95 % Wilson interval, each BC seed as a "
        "dot" + ("; black diamonds are the paper's printed values." if comparable else "."),
        "cumulative_reward_png": "Return of each episode (failures marked) and the distribution of returns.",
        "steps_hist_png": "Steps over successful episodes"
        + ("; dashed: the paper's mean in real policy steps." if comparable else "."),
        "bc_loss_png": "Behaviour-cloning loss per epoch (train and validation), the epoch kept marked.",
        **data.captions,
    }
    for key, cap in captions.items():
        if key in paths:
            rel = os.path.relpath(paths[key], data.out_dir)
            if paths[key].suffix == ".png":
                L += [f"![{cap}]({rel})", "", f"*{cap}*", ""]
            else:
                L += [f"- [{cap}]({rel})", ""]
    return L


def extras_section(data: ReportData) -> list[str]:
    """Scalars as one table, flat mappings as a table each; anything deeper is in report.json only."""
    extras = data.extras
    if not extras:
        return []
    L = ["## Run", ""]
    scalars = [[k, fmt_any(v)] for k, v in extras.items() if not isinstance(v, (Mapping, list, tuple))]
    if scalars:
        L += table(["item", "value"], scalars)
    deeper = []
    for k, v in extras.items():
        if isinstance(v, Mapping) and v and all(not isinstance(x, (Mapping, list, tuple)) for x in v.values()):
            L += [f"**{k}**", ""] + table(["", "value"], [[a, fmt_any(b)] for a, b in v.items()])
        elif isinstance(v, (list, tuple)) and v and all(isinstance(x, str) for x in v):
            L += [f"**{k}**", ""] + [f"- {x}" for x in v] + [""]
        elif isinstance(v, (Mapping, list, tuple)):
            deeper.append(k)
    if deeper:
        L += [f"In report.json (`extras`): {', '.join(deeper)}.", ""]
    return L


def full_data_section(data: ReportData) -> list[str]:
    """Where everything report.md leaves out is."""
    return ["Full data (summaries, paired tests, records, fingerprints, the paper's figures): `report.json`.", ""]


#: report.md's sections, in the order they appear.
SECTIONS: tuple[Callable[[ReportData], list[str]], ...] = (
    title_section,
    settings_section,
    results_section,
    paired_section,
    controls_section,
    policies_section,
    targets_section,
    training_section,
    paper_section,
    fingerprints_section,
    plots_section,
    extras_section,
    full_data_section,
)


def report_markdown(data: ReportData) -> str:
    """report.md: the lines of every section of SECTIONS, in order."""
    return "\n".join(line for section in SECTIONS for line in section(data))
