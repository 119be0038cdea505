"""`vlnav encoder pretrain`: a SigLIP pretrained on the arena's own frames, with SigLIP's sigmoid loss, on a CPU.

The model is ``transformers.SiglipModel`` built from a config (no download), trained on the corpus of
services/encoder/corpus.py with the captions of services/encoder/captions.py. The loss is SigLIP's: every
(image, caption) pair of a batch is a binary question, ``-log sigmoid(z * (t * cos + b))`` with z = +1 for a
pair that matches and -1 otherwise. transformers' own ``return_loss=True`` path takes only the diagonal as
positives, which is wrong here: captions repeat within a batch and a caption drawn for one frame is often true
of another, so the targets are the truth of each caption on each frame (captions.truth), with undecided pairs
left out, and the loss is written here.

Runs are deterministic for a seed and a thread count: torch's deterministic algorithms, a fixed number of
threads, one numpy stream for batches and captions, weights drawn under ``torch.manual_seed``. The output is a
standard ``save_pretrained`` directory (model, processor with a word-level tokenizer over the caption words),
with a model card (README.md), the loss curve (loss.csv, loss.png) and the held-out metrics (metrics.json).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import os
import shutil
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vlnav.common import fingerprint
from vlnav.common.config import opt
from vlnav.common.errors import RuntimeFailure, UserError
from vlnav.services.encoder import captions as cap
from vlnav.services.encoder import tiny
from vlnav.services.encoder.corpus import SIDES, Corpus, CorpusSpec, corpus_dir, describe, load_or_render
from vlnav.services.encoder.side_metrics import (
    ENV_FRAMES,
    angle_sides,
    check_gates,
    format_gates,
    format_side_metrics,
    gates_line,
    side_metrics,
)

log = logging.getLogger(__name__)

PRETRAIN_FAMILIES = ("siglip",)
MARKER_FILE = "vlnav_pretrain.json"
WORDS = tiny.VOCAB_WORDS + cap.EXTRA_WORDS
"""Vocabulary of a pretrained model's tokenizer: the instruction words and the caption words."""
TEXT_MAX_TOKENS = 32
"""Text length of the tokenizer: the task's instructions and the longest caption fit (half of SigLIP's 64: the
text tower's cost is in proportion)."""
EVAL_BATCH = 256
SIDE_LABELS = ("rule", "angle")


@dataclass(frozen=True, kw_only=True)
class PretrainConfig:
    """Pretrain a SigLIP on frames of the MuJoCo arena (CPU, seeded, deterministic); writes a save_pretrained
    directory with a model card, loadable as --model DIR."""

    out: Path
    """Output directory (replaced when the run ends)."""
    family: str = field(default="siglip", metadata=opt(choices=PRETRAIN_FAMILIES))
    """Model family (SigLIP: its architecture and sigmoid loss)."""
    captions: str = field(default="spatial", metadata=opt(choices=cap.CAPTION_MODES))
    """spatial: colours, sides, near/far and the task's spatial instruction; color: colour words only."""
    image_size: int = 128
    """Input side of the model, pixels (frames are rendered at the task's 256 and resized like the encoder)."""
    patch_size: int = 16
    """Side of an image patch, pixels; must divide --image-size."""
    width: int = 64
    """Transformer width of both towers (= embedding size)."""
    layers: int = 4
    """Layers of the image tower."""
    text_layers: int = 2
    """Layers of the text tower."""
    frames: int = 16000
    """Training frames rendered from the arena."""
    eval_frames: int = 1000
    """Held-out frames (another random stream), for the metrics."""
    steps: int = 24000
    """Optimiser steps."""
    batch: int = 16
    """Frames per step (each with one drawn caption)."""
    lr: float = 2e-3
    """Peak learning rate (AdamW; linear warm-up over 5 % of the steps, then cosine to zero)."""
    flip: bool = True
    """Mirror half of the frames left to right (their captions' sides swapped)."""
    twins: bool = False
    """Mirror twins in every batch: half the batch's frames, each beside its own left-right flip (each with a
    caption of its own), so every side caption meets its frame's twin, where it is false, as a negative in the
    same step (issue 30's lever; replaces --flip's random halves)."""
    side_margin: float = 0.5
    """Text side term (issue 30's lever; 0: off): each step, every drawn caption with a side word is encoded
    beside its twin with left and right swapped, and cos(caption, twin) above this margin is added to the loss,
    so the text tower tells the sides apart from the first step. A prior on the words only: no privileged
    fact of the frame enters it."""
    side_choice: float = 1.0
    """Weight of the side-choice term (issue 30's lever; 0: off): each step, for every sphere in view on every
    frame of the batch, the image embedding must pick that sphere's three side captions' true one ('the <c> ball
    is to your left.' / 'straight ahead.' / 'to your right.') in a softmax at the model's temperature, so each
    side caption always meets its two twins as hard negatives. The answers are the captions' own facts (no fact
    the captions do not already carry), asked as a choice instead of one yes/no pair at a time."""
    side_labels: str = field(default="angle", metadata=opt(choices=SIDE_LABELS))
    """What a side caption's side is: rule, each profile's direction rule (the reference profile's 0.2 m
    offset); angle, the bearing the image shows (+-15 deg, the paper's rule) on every frame, held-out ones
    included."""
    seed: int = 0
    """Seed of the frames, the weights, the batches and the captions."""
    threads: int = 1
    """torch threads (results are bit-identical for a seed and a thread count; on a shared 2-core machine one
    thread ran faster than two)."""
    corpus: Path | None = None
    """Cache file of the rendered frames (.npz); default: one per frame settings under the model cache's parent."""
    progress: bool = True
    """Print progress lines (every few percent, also when the output is not a terminal)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        if self.corpus is not None:
            object.__setattr__(self, "corpus", Path(self.corpus))
        for name, low in (
            ("image_size", 16),
            ("patch_size", 1),
            ("width", 8),
            ("layers", 1),
            ("text_layers", 1),
            ("frames", 1),
            ("eval_frames", 1),
            ("steps", 1),
            ("batch", 2),
            ("threads", 1),
            ("seed", 0),
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise UserError(f"--{name.replace('_', '-')} must be an int >= {low}, got {value!r}")
        if self.image_size % self.patch_size:
            raise UserError(f"--patch-size {self.patch_size} does not divide --image-size {self.image_size}")
        if self.batch > self.frames:
            raise UserError(f"--batch {self.batch} is more than --frames {self.frames}")
        if self.twins and self.batch % 2:
            raise UserError(f"--twins needs an even --batch (a frame and its flip), got {self.batch}")
        if not (isinstance(self.side_margin, (int, float)) and -1.0 <= self.side_margin < 1.0):
            raise UserError(f"--side-margin must be in [-1, 1) (0: off), got {self.side_margin!r}")
        if not (isinstance(self.side_choice, (int, float)) and 0.0 <= self.side_choice <= 100.0):
            raise UserError(f"--side-choice must be a weight in [0, 100] (0: off), got {self.side_choice!r}")
        if self.side_labels not in SIDE_LABELS:
            raise UserError(f"--side-labels must be {' | '.join(SIDE_LABELS)}, got {self.side_labels!r}")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise UserError(f"--lr must be a positive number, got {self.lr!r}")
        if self.family not in PRETRAIN_FAMILIES:
            raise UserError(f"--family must be {' | '.join(PRETRAIN_FAMILIES)}, got {self.family!r}")
        if self.captions not in cap.CAPTION_MODES:
            raise UserError(f"--captions must be {' | '.join(cap.CAPTION_MODES)}, got {self.captions!r}")

    def corpus_spec(self) -> CorpusSpec:
        return CorpusSpec(
            frames=self.frames, eval_frames=self.eval_frames, image_size_px=self.image_size, seed=self.seed
        )


def heads(width: int) -> int:
    """Attention heads: one per 32 channels (one when the width is not a multiple of 32)."""
    return width // 32 if width % 32 == 0 else 1


def build_config(cfg: PretrainConfig) -> Any:
    from transformers import SiglipConfig

    ids = tiny.special_token_ids("siglip")
    common = {"hidden_size": cfg.width, "intermediate_size": 4 * cfg.width, "num_attention_heads": heads(cfg.width)}
    text = {
        **common,
        "num_hidden_layers": cfg.text_layers,
        "vocab_size": tiny.vocabulary_size("siglip", WORDS),
        "max_position_embeddings": TEXT_MAX_TOKENS,
        "pad_token_id": ids["pad"],
        "eos_token_id": ids["eos"],
        "bos_token_id": None,
    }
    vision = {**common, "num_hidden_layers": cfg.layers, "image_size": cfg.image_size, "patch_size": cfg.patch_size}
    return SiglipConfig(text_config=text, vision_config=vision)


def build_processor(image_size: int) -> Any:
    """SigLIP's image processor and a word-level tokenizer over WORDS that pads on the left.

    SigLIP's text tower pools the last position and (as trained, and as the encoder service runs it) attends to
    the padding too. Padded on the right, the last position is a pad token that must find the words among 32
    positions; a tiny tower trained so embedded every colour alike (cosine 0.98-1.00 between 'the nearest
    ball is red.' and '... blue.' after 600 steps). Padded on the left, the last position is the end-of-text
    token right after the words. The side is saved with the tokenizer, so the service pads the same way."""
    return tiny.build_processor("siglip", image_size, TEXT_MAX_TOKENS, WORDS, padding_side="left")


# --- the batches ---------------------------------------------------------------------------------------------


class Texts:
    """Token ids of caption texts, tokenized once each (padding to TEXT_MAX_TOKENS, as the encoder does)."""

    def __init__(self, tokenizer: Any) -> None:
        self._tok = tokenizer
        self._ids: dict[str, list[int]] = {}

    def ids(self, texts: Sequence[str]) -> Any:
        import torch

        missing = [t for t in dict.fromkeys(texts) if t not in self._ids]
        if missing:
            enc = self._tok(missing, padding="max_length", truncation=True, max_length=TEXT_MAX_TOKENS)
            self._ids.update(zip(missing, enc["input_ids"], strict=True))
        return torch.tensor([self._ids[t] for t in texts], dtype=torch.long)


@functools.lru_cache(maxsize=1 << 18)
def _truth(caption: cap.Caption, strict: cap.View, loose: cap.View) -> int:
    return cap.truth(caption, strict, loose)


def frame_views(corpus: Corpus, flip: bool) -> list[tuple[cap.View, cap.View]]:
    return [cap.views(corpus.pixels[i], corpus.distance_m[i], corpus.side[i], flip) for i in range(len(corpus))]


def pixel_values(images_uint8: Any) -> Any:
    """[N, S, S, 3] uint8 tensor -> SigLIP's input (rescale 1/255, mean = std = 0.5), like torch_preprocess."""
    x = images_uint8.permute(0, 3, 1, 2).float() * (1.0 / 255.0)
    return (x - 0.5) / 0.5


def sigmoid_loss(logits: Any, targets: Any) -> Any:
    """SigLIP's loss with several positives per row: targets +1 / -1, 0 = left out; summed, divided by rows."""
    import torch.nn.functional as F

    return -(F.logsigmoid(targets * logits) * (targets != 0)).sum() / logits.shape[0]


_SWAP = {"left": "right", "right": "left"}


def side_twin(text: str) -> str | None:
    """``text`` with left and right swapped, None when it names neither."""
    words = text.split(" ")
    swapped = [_SWAP.get(w.rstrip(".,"), None) for w in words]
    if not any(swapped):
        return None
    return " ".join(w.replace(w.rstrip(".,"), t) if t else w for w, t in zip(words, swapped, strict=True))


def side_term(model: Any, texts: Texts, captions: list[str], margin: float) -> Any:
    """Mean over the captions that name a side of relu(cos(caption, its left-right twin) - margin)."""
    import torch

    pairs = [(c, t) for c in captions if (t := side_twin(c)) is not None]
    if not pairs:
        return torch.zeros(())
    ids = texts.ids([c for c, _ in pairs] + [t for _, t in pairs])
    u = torch.nn.functional.normalize(model.text_model(input_ids=ids).pooler_output, dim=-1)
    cos = (u[: len(pairs)] * u[len(pairs) :]).sum(dim=1)
    return torch.relu(cos - margin).mean()


def side_choice_term(
    img: Any, scale: Any, model: Any, texts: Texts, pair: list[tuple[cap.View, cap.View]], colours: tuple[str, ...]
) -> Any:
    """Mean cross-entropy of each decided sphere in view's side among its colour's three side captions.

    ``img``: the batch's L2-normalised image embeddings; ``pair``: each frame's strict and loose views."""
    import torch

    rows, cols, labels = [], [], []
    for i, (strict, loose) in enumerate(pair):
        for k, (seen, faint) in enumerate(zip(strict.visible, loose.visible, strict=True)):
            if seen and faint:
                rows.append(i)
                cols.append(k)
                labels.append(strict.side[k])
    if not rows:
        return torch.zeros(())
    queries = [c.text(colours) for k in range(len(colours)) for c in cap.side_queries(k)]
    q = torch.nn.functional.normalize(model.text_model(input_ids=texts.ids(queries)).pooler_output, dim=-1)
    q = q.view(len(colours), len(cap.side_queries(0)), -1)
    logits = torch.einsum("nd,nsd->ns", img[rows], q[cols]) * scale
    return torch.nn.functional.cross_entropy(logits, torch.tensor(labels))


def relabel_by_angle(corpus: Corpus) -> Corpus:
    """The corpus with every sphere's side by the bearing the image shows (side_metrics.angle_sides)."""
    return dataclasses.replace(corpus, side=angle_sides(corpus.bearing_deg).astype(np.int8))


# --- training ------------------------------------------------------------------------------------------------


@dataclass
class Result:
    out: Path
    params: int
    seconds: float
    metrics: dict[str, Any]
    sha256: str
    gates: list[dict[str, Any]] = field(default_factory=list)
    """vlnav.services.encoder.side_metrics.check_gates: what it met of what a default model must meet."""


def pretrain(
    cfg: PretrainConfig, echo: Callable[[str], None] | None = None, stop: threading.Event | None = None
) -> Result:
    """Render (or load) the corpus, train, evaluate on the held-out frames, write ``cfg.out``.

    ``stop`` set (the CLI sets it on SIGTERM / Ctrl-C) ends the run before its next step, writing nothing."""
    import torch
    from transformers import SiglipModel

    say = echo or (lambda line: print(line, file=sys.stderr, flush=True))
    progress = say if cfg.progress else (lambda line: None)
    t_start, cpu_start = time.monotonic(), time.process_time()
    torch.set_num_threads(cfg.threads)
    torch.use_deterministic_algorithms(True)
    spec = cfg.corpus_spec()
    cached = (cfg.corpus or corpus_dir() / f"corpus-{spec.fingerprint()}.npz").exists()
    corpus = load_or_render(spec, cfg.corpus, progress)
    if cfg.side_labels == "angle":
        corpus = relabel_by_angle(corpus)
    train, held = corpus.part(False), corpus.part(True)
    t_corpus = time.monotonic() - t_start

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = SiglipModel(build_config(cfg))
    with torch.no_grad():
        # SigLIP's initial temperature and bias (log 10, -10): most pairs are negatives, so start saying no.
        model.logit_scale.fill_(math.log(10.0))
        model.logit_bias.fill_(-10.0)
    processor = build_processor(cfg.image_size)
    texts = Texts(processor.tokenizer)
    params = sum(p.numel() for p in model.parameters())
    say(
        f"pretrain: SigLIP {params:,} parameters, {len(train)} training / {len(held)} held-out frames, {cfg.steps} steps"
    )

    images = torch.from_numpy(train.images)
    views = [frame_views(train, False), frame_views(train, True)]
    rng = np.random.default_rng([cfg.seed, 0x5EED])
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "embedding" not in n]
    other = [p for n, p in model.named_parameters() if not (p.ndim >= 2 and "embedding" not in n)]
    optim = torch.optim.AdamW(
        [{"params": decay, "weight_decay": 1e-4}, {"params": other, "weight_decay": 0.0}],
        lr=cfg.lr,
        betas=(0.9, 0.98),
        eps=1e-6,
    )
    warmup = max(1, cfg.steps // 20)

    def lr_at(step: int) -> float:
        if step < warmup:
            return cfg.lr * (step + 1) / warmup
        return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * (step - warmup) / max(1, cfg.steps - warmup)))

    curve: list[tuple[int, float, float, float]] = []
    model.train()
    t_train = time.monotonic()
    every = max(1, cfg.steps // 50)
    for step in range(cfg.steps):
        if stop is not None and stop.is_set():
            raise RuntimeFailure(f"pretraining stopped at step {step} of {cfg.steps}; nothing written to {cfg.out}")
        if cfg.twins:
            half = np.sort(rng.choice(len(train), cfg.batch // 2, replace=False))
            rows, flips = np.concatenate([half, half]), np.repeat([False, True], cfg.batch // 2)
        else:
            rows = np.sort(rng.choice(len(train), cfg.batch, replace=False))
            flips = rng.random(cfg.batch) < 0.5 if cfg.flip else np.zeros(cfg.batch, bool)
        pair = [views[int(f)][int(r)] for r, f in zip(rows, flips, strict=True)]
        drawn = [cap.draw(strict, cfg.captions, rng) for strict, _ in pair]
        unique = list(dict.fromkeys(drawn))
        targets = torch.tensor([[_truth(c, s, lo) for c in unique] for s, lo in pair], dtype=torch.float32)
        batch = images[rows]
        if flips.any():
            batch[torch.from_numpy(flips)] = batch[torch.from_numpy(flips)].flip(2)
        ids = texts.ids([c.text(train.colours) for c in unique])
        for group in optim.param_groups:
            group["lr"] = lr_at(step)
        img = torch.nn.functional.normalize(model.vision_model(pixel_values=pixel_values(batch)).pooler_output, dim=-1)
        txt = torch.nn.functional.normalize(model.text_model(input_ids=ids).pooler_output, dim=-1)
        logits = img @ txt.T * model.logit_scale.exp() + model.logit_bias
        loss = sigmoid_loss(logits, targets)
        if cfg.side_margin:
            loss = loss + side_term(model, texts, [c.text(train.colours) for c in unique], cfg.side_margin)
        if cfg.side_choice:
            scale = model.logit_scale.exp()
            loss = loss + cfg.side_choice * side_choice_term(img, scale, model, texts, pair, train.colours)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optim.step()
        value = float(loss.detach())
        if not math.isfinite(value):
            raise UserError(f"the loss became {value} at step {step}; try a lower --lr")
        curve.append((step, value, lr_at(step), time.monotonic() - t_train))
        if step % every == 0 or step == cfg.steps - 1:
            spent = time.monotonic() - t_train
            eta = spent / (step + 1) * (cfg.steps - step - 1)
            recent = np.mean([c[1] for c in curve[-every:]])
            progress(
                f"step {step + 1}/{cfg.steps} loss {recent:.4f} lr {lr_at(step):.2e} "
                f"{spent / (step + 1):.2f} s/step, {eta / 60:.1f} min left"
            )
    t_fit = time.monotonic() - t_train
    model.eval()
    features = ImageText.of_model(model, processor)
    metrics = evaluate(features, held, cfg.captions, include_examples=False, images_are_model_size=True)
    progress(f"held-out: {format_metrics(metrics)}")
    # The worst-case side figures and the gates (a few frames of the task's own episodes, at most as many as the
    # held-out frames, for the mirror difference on what a policy sees).
    side = side_metrics(features, held, cfg.seed, env_frames=min(ENV_FRAMES, len(held)), resize_to=cfg.image_size)
    gates = check_gates(metrics, side)
    progress(gates_line(gates))
    seconds = time.monotonic() - t_start
    load = os.getloadavg()[1] if hasattr(os, "getloadavg") else None
    info = {
        "config": _jsonable(dataclasses.asdict(cfg)),
        "parameters": params,
        "corpus": {
            "fingerprint": spec.fingerprint(),
            "cached": cached,
            **describe(train, cap.MIN_PIXELS),
            "heldout_frames": len(held),
            "profiles": list(corpus.profiles),
        },
        "seconds": {
            "total": round(seconds, 1),
            "corpus": round(t_corpus, 1),
            "train": round(t_fit, 1),
            # CPU seconds of this process: what the run cost, whatever else shared the machine.
            "cpu": round(time.process_time() - cpu_start, 1),
            "host_load_5min": None if load is None else round(load, 2),
            "host_cpus": os.cpu_count(),
        },
        "metrics": metrics,
        "side_metrics": side,
        "gates": gates,
        "torch": torch.__version__,
    }
    sha = write_output(cfg, model, processor, info, curve)
    return Result(cfg.out, params, seconds, metrics, sha, gates)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, Path):
        return str(value)
    return value


# --- evaluation ----------------------------------------------------------------------------------------------


class ImageText:
    """L2-normalised image and text features of a model, however it was loaded."""

    def __init__(self, image: Callable[[np.ndarray], np.ndarray], text: Callable[[list[str]], np.ndarray]) -> None:
        self.image = image
        self.text = text

    @classmethod
    def of_model(cls, model: Any, processor: Any) -> ImageText:
        import torch

        texts = Texts(processor.tokenizer)

        def image(frames: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                out = [
                    model.vision_model(pixel_values=pixel_values(torch.from_numpy(frames[i : i + EVAL_BATCH])))
                    for i in range(0, len(frames), EVAL_BATCH)
                ]
                x = torch.cat([o.pooler_output for o in out])
                return torch.nn.functional.normalize(x, dim=-1).numpy()

        def text(strings: list[str]) -> np.ndarray:
            with torch.inference_mode():
                x = model.text_model(input_ids=texts.ids(strings)).pooler_output
                return torch.nn.functional.normalize(x, dim=-1).numpy()

        return cls(image, text)


def evaluate(
    features: ImageText, held: Corpus, mode: str, include_examples: bool = False, images_are_model_size: bool = True
) -> dict[str, Any]:
    """Zero-shot image-to-text retrieval on held-out frames.

    colour: among one caption per colour ('the nearest ball is <c>.'; colour captions: 'a <c> ball.'), the most
    similar to the image must name the nearest sphere in view (frames with a sphere in view whose nearest is
    not decided by a faint sphere). colour_or_none: the same with 'no ball in view.' ('no ball.') as a sixth
    answer, over every frame that is not undecided. side: among 'the <nearest colour> ball is to your left. /
    straight ahead. / to your right.', the most similar must give its side, by the angle the image shows
    (+-15 deg on every frame: the reference profile's offset rule disagrees with the image for about 16 % of
    visible spheres, and a retrieval from the image can only be judged by what it shows).
    """
    held = relabel_by_angle(held)
    colours = held.colours
    img = features.image(held.images)
    strict_loose = frame_views(held, False)
    cq = cap.colour_queries(mode, len(colours))
    none = cap.Caption("none", flag=mode == "spatial")
    cq_emb = features.text([c.text(colours) for c in cq + [none]])
    sims = img @ cq_emb.T
    colour_rows, none_rows, colour_ok, none_ok, side_ok = [], [], [], [], []  # typed by their appends below
    near_ok: list[bool] = []  # appended through a conditional, which mypy does not follow
    far_ok: list[bool] = []
    side_emb = {k: features.text([c.text(colours) for c in cap.side_queries(k)]) for k in range(len(colours))}
    for i, (strict, loose) in enumerate(strict_loose):
        if strict.nearest == loose.nearest:
            answer = strict.nearest if strict.nearest >= 0 else len(colours)
            none_rows.append(i)
            none_ok.append(int(np.argmax(sims[i])) == answer)
        if strict.nearest < 0 or strict.nearest != loose.nearest:
            continue
        k = strict.nearest
        colour_rows.append(i)
        ok = int(np.argmax(sims[i, : len(colours)])) == k
        colour_ok.append(ok)
        (near_ok if strict.near[k] else far_ok).append(ok)
        side_ok.append(int(np.argmax(img[i] @ side_emb[k].T)) == strict.side[k])
    nearest = np.array([strict_loose[i][0].nearest for i in colour_rows])
    sides = np.array([strict_loose[i][0].side[strict_loose[i][0].nearest] for i in colour_rows])
    answers = [strict_loose[i][0].nearest if strict_loose[i][0].nearest >= 0 else len(colours) for i in none_rows]

    def share(values: list[bool]) -> float | None:
        return float(np.mean(values)) if values else None

    def majority(values: Any) -> float | None:
        return float(np.bincount(values).max() / len(values)) if len(values) else None

    return {
        "colour": share(colour_ok),
        "colour_frames": len(colour_ok),
        "colour_near": share(near_ok),
        "colour_near_frames": len(near_ok),
        "colour_far": share(far_ok),
        "colour_far_frames": len(far_ok),
        "colour_majority_baseline": majority(nearest),
        "colour_or_none": share(none_ok),
        "colour_or_none_frames": len(none_ok),
        "colour_or_none_majority_baseline": majority(np.array(answers, dtype=np.int64)),
        "side": share(side_ok),
        "side_frames": len(side_ok),
        "side_majority_baseline": majority(sides),
        "queries": {
            "colour": [c.text(colours) for c in cq],
            "none": none.text(colours),
            "side": [c.text(colours) for c in cap.side_queries(0)],
        },
        "sides": list(SIDES),
    }


def format_metrics(m: dict[str, Any]) -> str:
    def pct(v: float | None) -> str:
        return "n/a" if v is None else f"{100 * v:.1f} %"

    return (
        f"nearest colour {pct(m['colour'])} of {m['colour_frames']} (near {pct(m['colour_near'])}, far "
        f"{pct(m['colour_far'])}; always the most common: {pct(m['colour_majority_baseline'])}), "
        f"colour or none {pct(m['colour_or_none'])} of {m['colour_or_none_frames']} "
        f"(most common {pct(m['colour_or_none_majority_baseline'])}), "
        f"side {pct(m['side'])} of {m['side_frames']} (most common {pct(m['side_majority_baseline'])})"
    )


# --- output --------------------------------------------------------------------------------------------------


def write_output(
    cfg: PretrainConfig, model: Any, processor: Any, info: dict[str, Any], curve: list[tuple[int, float, float, float]]
) -> str:
    """save_pretrained into a fresh directory beside ``cfg.out``, add the card and curves, swap it into place."""
    out = cfg.out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    model.save_pretrained(tmp)
    processor.save_pretrained(tmp)
    sha = fingerprint.of_file(tmp / "model.safetensors")
    info = {**info, "model_safetensors_sha256": sha}
    with open(tmp / "loss.csv", "w") as fh:
        fh.write("step,loss,lr,seconds\n")
        for step, loss, lr, sec in curve:
            fh.write(f"{step},{loss:.6f},{lr:.6g},{sec:.2f}\n")
    _plot(tmp / "loss.png", curve)
    (tmp / MARKER_FILE).write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
    (tmp / "README.md").write_text(model_card(out.name, info))
    tiny.share_permissions(tmp)
    if out.exists():
        aside = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.rename(out, aside)
        shutil.rmtree(aside, ignore_errors=True)
    os.rename(tmp, out)
    return sha


def _plot(path: Path, curve: list[tuple[int, float, float, float]]) -> None:
    from matplotlib.figure import Figure

    steps = np.array([c[0] for c in curve])
    loss = np.array([c[1] for c in curve])
    fig = Figure(figsize=(6, 3.5), layout="constrained")
    ax = fig.subplots()
    ax.plot(steps, loss, lw=0.5, alpha=0.4, label="step")
    k = max(1, len(loss) // 50)
    if len(loss) >= k:
        smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1 :], smooth, lw=1.5, label=f"mean of {k}")
    ax.set_xlabel("step")
    ax.set_ylabel("sigmoid loss")
    ax.set_yscale("log")
    ax.legend()
    fig.savefig(path, dpi=90)


def _side_sections(info: dict[str, Any]) -> str:
    """The card's side metrics and gates (docs/encoder.md), where the run measured them."""
    if "side_metrics" not in info:
        return ""
    return f"{format_side_metrics(info['side_metrics'])}\n\n{format_gates(info['gates'])}\n\n"


def model_card(name: str, info: dict[str, Any]) -> str:
    c, m, corpus = info["config"], info["metrics"], info["corpus"]

    def pct(v: float | None) -> str:
        return "n/a" if v is None else f"{100 * v:.1f} %"

    frames_note = ", read from the corpus cache" if corpus.get("cached") else ""
    return f"""# {name}

The SigLIP architecture pretrained by vlnav on its own MuJoCo arena ({info["parameters"]:,} parameters). This
is **not** Google's SigLIP: it was trained from random weights by `vlnav encoder pretrain` on
{corpus["frames"]:,} rendered ego-camera frames and knows nothing but this arena.

- Architecture: `transformers.SiglipModel`, width {c["width"]}, image tower {c["layers"]} layers, text tower
  {c["text_layers"]} layers, {c["image_size"]} px input, {c["patch_size"]} px patches, embedding {c["width"]}.
- Tokenizer: word level over the instruction and caption words ({len(WORDS)} words), padded to
  {TEXT_MAX_TOKENS} tokens; SigLIP's image processor (resize to {c["image_size"]} px, mean = std = 0.5).
- Data: task profiles {", ".join(corpus["profiles"])} (alternating frames), robot poses over the whole arena,
  most facing a sphere at a bearing up to 70 deg, the rest anywhere; {pct(corpus["no_sphere_in_view"])} of
  the training frames show no sphere, {corpus["mean_spheres_in_view"]:.2f} spheres in view on average.
  Rendered at the task's 256 px and resized as the encoder service resizes. Held-out: {corpus["heldout_frames"]}
  frames from another random stream.
- Captions: `{c["captions"]}`; a sphere is in view from {cap.MIN_PIXELS:g} pixels of the input, near below
  {cap.NEAR_M:g} m; every caption's truth is decided on every frame of a batch (equal and equivalent captions
  are positives), pairs that a faint sphere decides are left out.
- Sides: {"by the bearing the image shows (+-15 deg) on every frame" if c.get("side_labels") == "angle" else "by each profile's direction rule"}{f"; text side term (cos of a caption and its left-right twin above {c['side_margin']:g})" if c.get("side_margin") else ""}{f"; side-choice term of weight {c['side_choice']:g} (every sphere in view picks its side among its three side captions)" if c.get("side_choice") else ""}.
- Training: SigLIP's sigmoid loss, {c["steps"]} steps of batch {c["batch"]}, AdamW at peak lr {c["lr"]:g}
  (warm-up, cosine), left-right flips {"as mirror twins in every batch" if c.get("twins") else "on" if c["flip"] else "off"}, seed {c["seed"]}, {c["threads"]} torch
  threads, deterministic algorithms (torch {info["torch"]}). Took {info["seconds"]["total"] / 60:.1f} min
  ({info["seconds"]["corpus"] / 60:.1f} min for the frames{frames_note}; {info["seconds"]["cpu"] / 60:.1f} CPU minutes) on
  the machine that trained it ({info["seconds"]["host_cpus"]} CPUs, 5-minute load average
  {info["seconds"]["host_load_5min"]} at the end).
- Weights: `model.safetensors` sha256 `{info["model_safetensors_sha256"]}`.

## Held-out zero-shot retrieval (image -> text)

| question | accuracy | frames | always the most common answer |
|---|---|---|---|
| colour of the nearest sphere in view | {pct(m["colour"])} | {m["colour_frames"]} | {pct(m["colour_majority_baseline"])} |
| ... of those nearer than {cap.NEAR_M:g} m | {pct(m["colour_near"])} | {m["colour_near_frames"]} | |
| ... of those farther | {pct(m["colour_far"])} | {m["colour_far_frames"]} | |
| colour of the nearest, or no sphere in view | {pct(m["colour_or_none"])} | {m["colour_or_none_frames"]} | {pct(m["colour_or_none_majority_baseline"])} |
| side of the nearest sphere (left / ahead / right) | {pct(m["side"])} | {m["side_frames"]} | {pct(m["side_majority_baseline"])} |

Queries: {"; ".join(f"`{q}`" for q in m["queries"]["colour"])}; `{m["queries"]["none"]}`;
{"; ".join(f"`{q}`" for q in m["queries"]["side"])} (with the nearest sphere's colour).

{_side_sections(info)}## Reproduce

```
vlnav encoder pretrain --out DIR --captions {c["captions"]} --image-size {c["image_size"]} --patch-size {c["patch_size"]} \\
  --width {c["width"]} --layers {c["layers"]} --text-layers {c["text_layers"]} --frames {c["frames"]} \\
  --eval-frames {c["eval_frames"]} --steps {c["steps"]} --batch {c["batch"]} --lr {c["lr"]:g} --seed {c["seed"]} \\
  --threads {c["threads"]}{"" if c["flip"] else " --no-flip"}{" --twins" if c.get("twins") else ""} \\
  --side-margin {c.get("side_margin", 0.0):g} --side-choice {c.get("side_choice", 0.0):g} --side-labels {c.get("side_labels", "rule")}
```

The loss curve: `loss.csv`, `loss.png`. All settings and figures: `{MARKER_FILE}`.
"""
