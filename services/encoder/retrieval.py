"""`vlnav probe retrieval`: zero-shot image-to-text retrieval of a model on fresh frames of the arena.

The frames are drawn as the pretraining corpus draws them (services/encoder/corpus.py), from the probe's own
seed, rendered at the task's image size and handed to the encoder service's own code (``load_encoder``: its
resize, its towers), so the figures are what the service's embeddings hold. The questions are those of a
pretrained model's card (services/encoder/pretrain.py ``evaluate``): the colour of the nearest sphere in view,
the same with 'no sphere' as an answer, and the nearest sphere's side.

Beside them, the side metrics and the gates a model must pass before it is made the default
(services/encoder/side_metrics.py, docs/encoder.md "Side metrics").
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from vlnav.common.errors import UserError
from vlnav.common.task import get_profile
from vlnav.services.encoder.backends import load_encoder
from vlnav.services.encoder.captions import CAPTION_MODES
from vlnav.services.encoder.corpus import CorpusSpec, render
from vlnav.services.encoder.pretrain import MARKER_FILE, ImageText, evaluate, format_metrics
from vlnav.services.encoder.side_metrics import check_gates, format_gates, format_side_metrics, side_metrics
from vlnav.services.encoder.sources import ModelUnavailableError


def caption_mode(path: str | None) -> str:
    """The caption mode a model was pretrained with (its vlnav_pretrain.json), spatial for any other model."""
    if path is not None:
        marker = Path(path) / MARKER_FILE
        if marker.is_file():
            mode = json.loads(marker.read_text()).get("config", {}).get("captions")
            if mode in CAPTION_MODES:
                return str(mode)
    return "spatial"


def measure(model: str, frames: int, seed: int, captions: str = "auto") -> dict[str, Any]:
    from vlnav.services.encoder.sources import resolve

    try:
        source = resolve(model)
    except ModelUnavailableError:
        raise
    if source.family == "vilt":
        raise UserError(f"{model!r} is a ViLT model: it has no separate image and text embeddings to retrieve with")
    mode = caption_mode(source.path) if captions == "auto" else captions
    image_enc = load_encoder(model, device="cpu", embedding_kind="image")
    text_enc = load_encoder(model, device="cpu", embedding_kind="text")
    task_px = get_profile("paper").image_size_px
    corpus = render(CorpusSpec(frames=0, eval_frames=frames, image_size_px=task_px, seed=seed))
    held = corpus.part(True)
    # The facts count pixels of the rendered frame; the thresholds are in pixels of the model's input.
    held.pixels = held.pixels * (image_enc.image_size_px / task_px) ** 2
    features = ImageText(
        image=lambda imgs: np.concatenate([image_enc.encode(imgs[i : i + 64], None) for i in range(0, len(imgs), 64)]),
        text=lambda texts: text_enc.encode(None, texts),
    )
    metrics = evaluate(features, held, mode)
    side = side_metrics(features, held, seed)
    gates = check_gates(metrics, side)
    return {
        "model": model,
        "description": image_enc.description,
        "is_tiny": image_enc.is_tiny,
        "family": image_enc.family,
        "image_size_px": image_enc.image_size_px,
        "captions": mode,
        "frames": frames,
        "seed": seed,
        "profiles": list(corpus.profiles),
        **metrics,
        "side_metrics": side,
        "gates": gates,
    }


def run(model: str, frames: int, seed: int, captions: str = "auto", out: Path | None = None) -> str:
    """Measure and return a one-paragraph summary; write ``out/retrieval.json`` when ``out`` is given."""
    result = measure(model, frames, seed, captions)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "retrieval.json").write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    tiny = " (TINY: random weights)" if result["is_tiny"] else ""
    return (
        f"{result['description']}{tiny}, {result['captions']} queries, {frames} frames (seed {seed}, profiles "
        f"{', '.join(result['profiles'])}): {format_metrics(result)}\n\n{format_side_metrics(result['side_metrics'])}\n\n"
        f"{format_gates(result['gates'])}"
    )
