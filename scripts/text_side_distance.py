"""How far apart an encoder's text tower puts the task's instructions that differ only in the side word, and
those that differ only in the colour (docs/evaluation.md, the reference profile on sim-siglip).

    .venv/bin/python scripts/text_side_distance.py MODEL [MODEL ...]     # e.g. tiny-siglip sim-siglip

Prints, per model, the mean cosine distance (1 - cosine similarity) over pairs of the 15 instructions of the
reference profile's template (5 colours x left / right / ahead): same colour and another side, same side and
another colour. The text embeddings are the encoder's `--embedding-kind text` rows, what the text-only control
trains on.
"""

from __future__ import annotations

import itertools
import sys

import numpy as np


def distances(model: str) -> tuple[float, float]:
    from common.task import DIRECTIONS, get_profile, instruction
    from services.encoder.backends import load_encoder

    task = get_profile("reference")
    colours = task.sphere_names
    encoder = load_encoder(model, device="cpu", kind="text")
    keys = [(c, d) for c in colours for d in DIRECTIONS]
    rows = encoder.encode(None, [instruction(task, c, d) for c, d in keys])
    rows = rows / np.linalg.norm(rows, axis=1, keepdims=True)
    emb = dict(zip(keys, rows, strict=True))
    side = [1 - float(emb[(c, a)] @ emb[(c, b)]) for c in colours for a, b in itertools.combinations(DIRECTIONS, 2)]
    colour = [1 - float(emb[(a, d)] @ emb[(b, d)]) for d in DIRECTIONS for a, b in itertools.combinations(colours, 2)]
    return float(np.mean(side)), float(np.mean(colour))


def main(models: list[str]) -> int:
    if not models:
        print(__doc__.split("\n\n")[1].strip(), file=sys.stderr)
        return 2
    for model in models:
        side, colour = distances(model)
        print(
            f"{model}: only the side differs {side:.4f}, only the colour differs {colour:.4f} (ratio {side / colour:.2f})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
