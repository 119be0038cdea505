"""Side metrics and the gates of a pretrained encoder: figures that take the worst case, so a model that loses
the side of a sphere cannot pass them on an average (docs/encoder.md, "Side metrics").

* the minimum text distance between instructions that differ only in the side word, per pair, over every
  colour and template;
* the image embedding's mirror difference |v(x) - v(flip x)| against its spread;
* a linear side probe per colour on the image embedding, labelled by the angle the image shows.

``side_metrics`` takes any model's features (``ImageText``: `vlnav probe retrieval` and the pretraining
command's model card alike); ``check_gates`` sets them and the retrieval figures against the gates a model must
pass before it is made the default. The spatial probe at the robot's camera height is `vlnav probe spatial`'s
(services/experiments/probe.py: an experiment on the joint embedding).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from functools import partial
from typing import Any, Protocol

import numpy as np

from vlnav.common.task import DIRECTIONS, get_profile, instruction
from vlnav.services.encoder.captions import MIN_PIXELS, Caption
from vlnav.services.encoder.corpus import SIDES, Corpus


class Features(Protocol):
    """What the metrics read of a model (services.encoder.pretrain.ImageText): L2-normalised features."""

    image: Callable[[np.ndarray], np.ndarray]
    text: Callable[[list[str]], np.ndarray]


TEXT_PROFILES = ("paper", "reference")
"""Task profiles whose instruction templates the text distance reads (their spatial prompt style)."""
SIDE_PAIRS = (("left", "right"), ("left", "ahead"), ("right", "ahead"))
ENV_FRAMES = 200
"""Frames of the task's own episodes (VecEnv) for the mirror difference on env frames."""
PROBE_FOLDS = 5
PROBE_L2 = 1e-2

GATES: tuple[tuple[str, str, str, float], ...] = (
    ("text: cos(left, right), the largest over colours and templates", "text_left_right_cos", "<", 0.8),
    ("image: mirror difference, mean over held-out frames", "mirror_mean", ">=", 0.25),
    ("side retrieval (nearest sphere)", "side_retrieval", ">=", 0.90),
    ("side probe, the smallest over colours", "side_probe_min", ">=", 0.95),
    ("nearest-colour retrieval", "colour_retrieval", ">=", 0.90),
)
"""(what, figure, comparison, threshold): what a pretrained model must meet before it is made the default
(issue 30). A model that misses one is still saved; its card and the command say which it missed."""


def side_metrics(
    features: Features,
    held: Corpus,
    seed: int,
    env_frames: int = ENV_FRAMES,
    resize_to: int | None = None,
) -> dict[str, Any]:
    """The side metrics of docs/encoder.md "Side metrics" for one model's features, on held-out frames.

    ``features.image`` takes frames at the held-out frames' size; frames rendered at the task's size (env
    frames) are resized to ``resize_to`` first when it is given (the model's input, as the encoder service
    resizes)."""
    from vlnav.services.encoder.corpus import resize

    def image_any(frames: np.ndarray) -> np.ndarray:
        return features.image(resize(frames, resize_to) if resize_to else frames)

    img = features.image(held.images)
    out: dict[str, Any] = {
        "text_side_distance": text_side_distance(features.text),
        "mirror": mirror_difference(features.image, held.images, seed),
        "side_probe": side_probe(img, held, seed),
    }
    if env_frames > 0:
        out["mirror_env"] = mirror_difference(image_any, env_images(env_frames, seed), seed)
    return out


def side_instructions() -> dict[str, Callable[[str, str], str]]:
    """Each distinct instruction template of the task profiles (spatial prompt style), by the profiles that use
    it, and the side captions the side retrieval asks with."""
    by_text: dict[str, list[str]] = {}
    for name in TEXT_PROFILES:
        task = get_profile(name).with_overrides(prompt_style="spatial")
        by_text.setdefault(instruction(task, task.sphere_names[0], "left"), []).append(name)
    out: dict[str, Callable[[str, str], str]] = {}
    for names in by_text.values():
        task = get_profile(names[0]).with_overrides(prompt_style="spatial")
        out[f"{'+'.join(names)} instruction"] = partial(instruction, task)
    colours = get_profile("paper").sphere_names
    out["side caption"] = lambda c, d: Caption("side", colours.index(c), SIDES.index(d)).text(colours)
    return out


def text_side_distance(text: Callable[[list[str]], np.ndarray]) -> dict[str, Any]:
    """Minimum (and mean) cosine distance between texts that differ only in the side word, per pair kind, over
    every colour and template; the worst case named. The colour pairs of one side beside it."""
    colours = get_profile("paper").sphere_names
    templates = side_instructions()
    strings = {(t, c, d): f(c, d) for t, f in templates.items() for c in colours for d in DIRECTIONS}
    keys = list(strings)
    rows = text([strings[k] for k in keys])
    rows = rows / np.linalg.norm(rows, axis=1, keepdims=True)
    emb = dict(zip(keys, rows, strict=True))
    pairs: dict[str, Any] = {}
    for a, b in SIDE_PAIRS:
        dist = {(t, c): 1.0 - float(emb[(t, c, a)] @ emb[(t, c, b)]) for t in templates for c in colours}
        (wt, wc), worst = min(dist.items(), key=lambda kv: kv[1])
        pairs[f"{a}-{b}"] = {
            "min": worst,
            "mean": float(np.mean(list(dist.values()))),
            "worst": {"template": wt, "colour": wc, "texts": [strings[(wt, wc, a)], strings[(wt, wc, b)]]},
            "by_template": {t: min(v for (tt, _), v in dist.items() if tt == t) for t in templates},
        }
    colour_d = {
        (t, d, a, b): 1.0 - float(emb[(t, a, d)] @ emb[(t, b, d)])
        for t in templates
        for d in DIRECTIONS
        for a, b in itertools.combinations(colours, 2)
    }
    worst_kind = min(pairs, key=lambda k: pairs[k]["min"])
    return {
        "pairs": pairs,
        "min": pairs[worst_kind]["min"],
        "worst_pair": worst_kind,
        "colour_min": min(colour_d.values()),
        "colour_mean": float(np.mean(list(colour_d.values()))),
        "templates": list(templates),
        "colours": list(colours),
    }


def mirror_difference(image: Callable[[np.ndarray], np.ndarray], frames: np.ndarray, seed: int) -> dict[str, Any]:
    """|v(x) - v(flip x)| of the L2-normalised image embedding (mean, 95th percentile, worst), beside the spread
    of the embedding (mean |v(x_i) - v(x_j)| over a fixed random pairing of distinct frames), so the figure reads
    relative to how far apart frames are anyway."""
    v = image(frames)
    w = image(np.ascontiguousarray(frames[:, :, ::-1]))
    d = np.linalg.norm(v - w, axis=1)
    n = len(frames)
    perm = np.random.default_rng([seed, 0x111]).permutation(n)
    other = np.where(perm == np.arange(n), (perm + 1) % n, perm)
    spread = float(np.linalg.norm(v - v[other], axis=1).mean()) if n > 1 else 0.0
    return {
        "mean": float(d.mean()),
        "p95": float(np.percentile(d, 95)),
        "worst": float(d.max()),
        "worst_frame": int(d.argmax()),
        "spread": spread,
        "relative": float(d.mean() / spread) if spread > 0 else None,
        "frames": n,
    }


def angle_sides(bearing_deg: np.ndarray, threshold_deg: float | None = None) -> np.ndarray:
    """Side index (SIDES order) of each bearing by the angle the image shows (the paper's rule, +-15 deg)."""
    t = get_profile("paper").direction_threshold if threshold_deg is None else threshold_deg
    return np.where(bearing_deg > t, SIDES.index("left"), np.where(bearing_deg < -t, SIDES.index("right"), 1))


def side_probe(emb: np.ndarray, held: Corpus, seed: int, labels: np.ndarray | None = None) -> dict[str, Any]:
    """A linear (multinomial logistic) probe of each sphere's side on the image embedding, per colour.

    Rows: the held-out frames where that sphere is in view (MIN_PIXELS); label: its side by the angle the image
    shows (``angle_sides``), or ``labels`` [N, K] when given (tests: random labels). Accuracy is
    PROBE_FOLDS-fold cross-validated with a fixed permutation of the seed; the baseline is the training folds'
    most common side, scored the same way."""
    sides = angle_sides(held.bearing_deg) if labels is None else labels
    per: dict[str, Any] = {}
    for k, colour in enumerate(held.colours):
        rows = np.flatnonzero(held.pixels[:, k] >= MIN_PIXELS)
        if len(rows) < 2 * PROBE_FOLDS:
            per[colour] = {"accuracy": None, "majority_baseline": None, "frames": int(len(rows))}
            continue
        x, y = emb[rows].astype(np.float64), sides[rows, k].astype(np.int64)
        folds = np.array_split(np.random.default_rng([seed, 0x9B0B, k]).permutation(len(rows)), PROBE_FOLDS)
        ok = base = 0
        for f in folds:
            train = np.setdiff1d(np.arange(len(rows)), f)
            pred = _logistic_fit_predict(x[train], y[train], x[f], len(SIDES))
            ok += int((pred == y[f]).sum())
            base += int((y[f] == np.bincount(y[train], minlength=len(SIDES)).argmax()).sum())
        per[colour] = {
            "accuracy": ok / len(rows),
            "majority_baseline": base / len(rows),
            "frames": int(len(rows)),
            "side_counts": np.bincount(y, minlength=len(SIDES)).tolist(),
        }
    scored = {c: v for c, v in per.items() if v["accuracy"] is not None}
    worst = min(scored, key=lambda c: scored[c]["accuracy"]) if scored else None
    return {
        "per_colour": per,
        "min": scored[worst]["accuracy"] if worst else None,
        "worst_colour": worst,
        "mean": float(np.mean([v["accuracy"] for v in scored.values()])) if scored else None,
        "majority_baseline_mean": float(np.mean([v["majority_baseline"] for v in scored.values()])) if scored else None,
        "folds": PROBE_FOLDS,
        "l2": PROBE_L2,
        "labels": "angle" if labels is None else "given",
    }


def _logistic_fit_predict(x: np.ndarray, y: np.ndarray, x_test: np.ndarray, classes: int) -> np.ndarray:
    """Multinomial logistic regression on standardised features (L2 PROBE_L2), full-batch L-BFGS in float64."""
    import torch

    mu, sd = x.mean(axis=0), x.std(axis=0) + 1e-8
    xt = torch.from_numpy((x - mu) / sd)
    yt = torch.from_numpy(y)
    w = torch.zeros(x.shape[1], classes, dtype=torch.float64, requires_grad=True)
    b = torch.zeros(classes, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], lr=1.0, max_iter=200, line_search_fn="strong_wolfe")

    def closure() -> Any:
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(xt @ w + b, yt) + PROBE_L2 * (w * w).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        return (torch.from_numpy((x_test - mu) / sd) @ w + b).argmax(dim=1).numpy()


def env_images(n: int, seed: int) -> np.ndarray:
    """n ego-camera frames of the task's own episodes (VecEnv of each profile in turn): an episode's start,
    then a number of steps of one random wheel command, so the frames are what a policy sees."""
    from vlnav.common.env import VecEnv

    rng = np.random.default_rng([seed, 0xE17])
    out = []
    envs = [VecEnv(get_profile(p), 1) for p in TEXT_PROFILES]
    try:
        for i in range(n):
            env = envs[i % len(envs)]
            env.reset(0, seed, i)
            action = rng.uniform(-1.0, 1.0, size=(1, 2))
            for _ in range(int(rng.integers(0, 40))):
                if env.step(action).done[0]:
                    break
            out.append(env.render_ego(0).copy())
    finally:
        for env in envs:
            env.close()
    return np.stack(out)


def format_side_metrics(m: dict[str, Any]) -> str:
    """The side metrics as a markdown section (the retrieval command prints it; a model card holds it)."""

    def pct(v: float | None) -> str:
        return "n/a" if v is None else f"{100 * v:.1f} %"

    t = m["text_side_distance"]
    lines = [
        "## Side metrics",
        "",
        "Text: cosine distance between instructions that differ only in the side word, the minimum over every "
        f"colour and template ({', '.join(t['templates'])}).",
        "",
        "| pair | minimum | worst case | mean |",
        "|---|---|---|---|",
    ]
    for kind, p in t["pairs"].items():
        w = p["worst"]
        lines.append(f"| {kind} | {p['min']:.6f} | {w['colour']}, {w['template']} | {p['mean']:.4f} |")
    lines += [
        "",
        f"Smallest: {t['worst_pair']} {t['min']:.6f}; texts that differ only in the colour: minimum "
        f"{t['colour_min']:.4f}, mean {t['colour_mean']:.4f}.",
        "",
        "| image mirror difference \\|v(x) - v(flip x)\\| | mean | 95th percentile | worst | spread | mean / spread | frames |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, key in (("held-out frames", "mirror"), ("env frames", "mirror_env")):
        if key in m:
            r = m[key]
            rel = "n/a" if r["relative"] is None else f"{r['relative']:.3f}"
            lines.append(
                f"| {name} | {r['mean']:.4f} | {r['p95']:.4f} | {r['worst']:.4f} | {r['spread']:.4f} | {rel} | "
                f"{r['frames']} |"
            )
    sp = m["side_probe"]
    lines += [
        "",
        f"Linear side probe on the image embedding (side by the angle the image shows, +-15 deg; "
        f"{sp['folds']}-fold cross-validated): minimum {pct(sp['min'])} ({sp['worst_colour']}), mean "
        f"{pct(sp['mean'])}, always the training folds' most common side {pct(sp['majority_baseline_mean'])}.",
        "",
        "| colour | accuracy | most common side | frames |",
        "|---|---|---|---|",
    ]
    for colour, r in sp["per_colour"].items():
        lines.append(f"| {colour} | {pct(r['accuracy'])} | {pct(r['majority_baseline'])} | {r['frames']} |")
    return "\n".join(lines)


def check_gates(metrics: dict[str, Any], side: dict[str, Any]) -> list[dict[str, Any]]:
    """Each gate of GATES with the model's figure (retrieval ``metrics`` of pretrain.evaluate, ``side`` of
    side_metrics) and whether it is met; a figure that could not be measured (no frames) is not met."""
    figures = {
        "text_left_right_cos": 1.0 - side["text_side_distance"]["pairs"]["left-right"]["min"],
        "mirror_mean": side["mirror"]["mean"],
        "side_retrieval": metrics.get("side"),
        "side_probe_min": side["side_probe"]["min"],
        "colour_retrieval": metrics.get("colour"),
    }
    out = []
    for what, key, op, threshold in GATES:
        value = figures[key]
        met = value is not None and (value < threshold if op == "<" else value >= threshold)
        out.append({"gate": what, "figure": key, "value": value, "op": op, "threshold": threshold, "met": met})
    return out


def gates_met(gates: list[dict[str, Any]]) -> bool:
    return all(g["met"] for g in gates)


def gates_line(gates: list[dict[str, Any]]) -> str:
    """One line: how many gates are met and which are not."""
    if gates_met(gates):
        return f"gates: all {len(gates)} met: fit to be made the default"
    missed = [g["gate"] for g in gates if not g["met"]]
    return f"gates: {len(gates) - len(missed)} of {len(gates)} met; missed: {'; '.join(missed)}: not fit to be made the default"


def format_gates(gates: list[dict[str, Any]]) -> str:
    """The gates as a markdown section."""
    lines = [
        "## Gates",
        "",
        "What a model must meet before it is made the default (a model that misses one is saved all the same).",
        "",
        "| gate | figure | needed | met |",
        "|---|---|---|---|",
    ]
    for g in gates:
        v = "n/a" if g["value"] is None else f"{g['value']:.4f}"
        lines.append(f"| {g['gate']} | {v} | {g['op']} {g['threshold']:g} | {'yes' if g['met'] else '**no**'} |")
    return "\n".join([*lines, "", gates_line(gates)])
