"""Run by tests/encoder/test_determinism_isa.py in a process of its own, under one emulated ISA (set through
ATEN_CPU_CAPABILITY and ONEDNN_MAX_CPU_ISA before torch loads): every model call path gives a row the same
bits alone, in a call of 3, and in a full call; BC training gives the same weights twice.

Prints one JSON object: {"capability": ..., "checks": {name: "ok" | what differed}}.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable

import numpy as np

ROWS = 32
"""The deterministic mode's rows per call (the service's default --max-batch)."""
N = ROWS + 3
"""Rows of the full call: more than one fixed call, the last one padded."""

ENCODERS = [
    ("tiny-siglip", ("image", "text", "joint")),
    ("tiny-clip", ("image", "text", "joint")),
    ("tiny-vilt", ("joint",)),
    ("sim-siglip", ("image", "text", "joint")),
    ("so400m-random-L1", ("joint",)),
]
"""Every model path: the tiny families, the kept model, and the full-size architecture (one layer; its joint
kind runs both towers, and its load alone costs tens of seconds on a busy CPU)."""


def same_alone_in_three_and_full(fn: Callable[[slice], np.ndarray], n: int = N) -> str:
    """'ok' when rows 0, 0-2 and the last row give the bits they have in the call of all n rows."""
    full = fn(slice(0, n))
    for part in (slice(0, 1), slice(0, 3), slice(n - 1, n)):
        got = fn(part)
        if not np.array_equal(got, full[part]):
            return f"rows {part.start}..{part.stop - 1} differ by {float(np.abs(got - full[part]).max()):.1e}"
    return "ok"


def encoders() -> dict[str, str]:
    from vlnav.services.encoder.backends import load_encoder
    from vlnav.services.encoder.sources import deterministic_rows

    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (N, 96, 96, 3), dtype=np.uint8)
    colours, sides = ("red", "green", "blue", "yellow", "purple"), ("left", "right", "straight ahead")
    texts = [f"the target is the {colours[i % 5]} ball which is to your {sides[i % 3]}." for i in range(N)]
    out = {}
    for model, kinds in ENCODERS:
        for kind in kinds:
            enc = load_encoder(model, embedding_kind=kind, call_rows=deterministic_rows(model, ROWS))
            if enc.fallback:  # by construction the fixed calls hold: a fallback is a failure here
                out[f"{model}/{kind}"] = f"fell back: {enc.fallback}"
                continue
            n = N if enc.call_rows > 1 else 4  # one row per call: 4 calls show it

            def embed(rows: slice, enc=enc) -> np.ndarray:
                enc.clear_text_cache()  # the text cache must not hide the text tower's calls
                return enc.encode(images[rows], texts[rows])

            out[f"{model}/{kind}"] = same_alone_in_three_and_full(embed, n)
    return out


def policies() -> dict[str, str]:
    import torch

    from vlnav.common import task as task_mod
    from vlnav.common.env import VecEnv
    from vlnav.services.expert import PPOExpert, default_checkpoint
    from vlnav.services.learner import POLICY_CALL_ROWS, BCPolicy

    torch.manual_seed(0)
    student = BCPolicy(1152)
    x = np.random.default_rng(1).standard_normal((N, 1152)).astype(np.float32)
    out = {
        "student policy": same_alone_in_three_and_full(lambda rows: student.act(x[rows], call_rows=POLICY_CALL_ROWS))
    }
    task = task_mod.get_profile("paper")
    with VecEnv(task, N, obs_mode="state") as env:
        for i in range(N):
            env.reset(i, 3, i)
        env.step(np.tile([0.4, 0.9], (N, 1)))
        state = env.observe().state
    expert = PPOExpert(default_checkpoint("paper"), task)
    out["ppo expert"] = same_alone_in_three_and_full(lambda rows: expert.act(state[rows]))
    return out


def training() -> dict[str, str]:
    import hashlib

    from vlnav.services.bench.learner import synthetic
    from vlnav.services.learner import BCTrainConfig, train_bc

    X, Y, episodes = synthetic(1200, 64, seed=3, steps_per_episode=40)

    def weights() -> str:
        result = train_bc(X, Y, episodes, BCTrainConfig(epochs=3, batch_size=64, seed=1), progress=False)
        digest = hashlib.sha256()
        for name, tensor in sorted(result.model.state_dict().items()):
            digest.update(name.encode() + tensor.detach().cpu().numpy().tobytes())
        return digest.hexdigest()

    first, second = weights(), weights()
    return {"bc training": "ok" if first == second else f"weights differ ({first[:12]} vs {second[:12]})"}


if __name__ == "__main__":
    import torch

    checks = {**encoders(), **policies(), **training()}
    json.dump({"capability": torch.backends.cpu.get_cpu_capability(), "checks": checks}, sys.stdout)
