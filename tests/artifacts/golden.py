"""Golden numbers: the embedding of a fixed frame by tiny-siglip and a seeded BC policy's outputs on fixed
inputs, so that numeric drift (a preprocessing change, a torch or transformers upgrade, a changed init) fails a
test instead of silently moving every figure.

`python tests/artifacts/golden.py` rewrites golden.npz; do it only for a change that is meant to move the
numbers, and say so in the commit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

PATH = Path(__file__).with_name("golden.npz")
INSTRUCTION = "The target is the red ball which is to your left. Move toward the ball."


def frame() -> np.ndarray:
    """A fixed 256x256 RGB frame (smooth gradients and a disc, like a sphere on a floor): no renderer needed."""
    y, x = np.mgrid[0:256, 0:256].astype(np.float64)
    img = np.stack([x, y, 255 - (x + y) / 2], axis=-1)
    disc = (x - 170) ** 2 + (y - 110) ** 2 < 18**2
    img[disc] = (230, 30, 30)
    return img.clip(0, 255).astype(np.uint8)


def policy_inputs() -> np.ndarray:
    return np.random.default_rng(1234).standard_normal((5, 32)).astype(np.float32)


def compute() -> dict[str, np.ndarray]:
    import torch

    from vlnav.services.encoder import load_encoder
    from vlnav.services.learner import BCPolicy

    emb = {
        kind: load_encoder("tiny-siglip", device="cpu", embedding_kind=kind).encode(frame()[None], [INSTRUCTION])
        for kind in ("joint", "image", "text")
    }
    torch.manual_seed(0)
    policy = BCPolicy(32, standardize=False)
    return {**{f"emb_{k}": v for k, v in emb.items()}, "bc_in": policy_inputs(), "bc_out": policy.act(policy_inputs())}


if __name__ == "__main__":
    np.savez(PATH, **compute())
    print(f"wrote {PATH}")
