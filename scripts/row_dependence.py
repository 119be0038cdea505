"""How much a row's embedding depends on the rows it is called with, under each emulated ISA.

    .venv/bin/python scripts/row_dependence.py [--models tiny-siglip,sim-siglip] [--json OUT]

For each ISA (ATEN_CPU_CAPABILITY=default with ONEDNN_MAX_CPU_ISA=SSE41, avx2 with AVX2, and avx512 with
AVX512_CORE where the CPU has it), in a process of its own, and each model (kind image, the path that once
broke): the largest difference of a probe row between a call of n rows and a call of 33 rows, with dynamic
batching and in the deterministic mode (calls of 32); and, at one call of 32 rows, between the model's input
as a channels-last view (what the preprocessing gives) and the same pixels contiguous: the layout effect of
shared/notes/determinism.md. The figures of docs/encoder.md's "Deterministic mode" come from this script.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ISAS = (("default", "SSE41", None), ("avx2", "AVX2", "avx2"), ("avx512", "AVX512_CORE", "avx512f"))
ROWS = (1, 3, 6, 17)
FULL = 33


def measure(models: list[str]) -> dict:
    import numpy as np
    import torch

    from vlnav.services.encoder import load_encoder

    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (FULL, 256, 256, 3), dtype=np.uint8)  # the camera's size
    out: dict = {"capability": torch.backends.cpu.get_cpu_capability(), "models": {}}
    for model in models:
        row: dict = {}
        for mode, call_rows in (("dynamic", 0), ("deterministic", 32)):
            enc = load_encoder(model, embedding_kind="image", call_rows=call_rows)
            full = enc.encode(images, None)
            row[mode] = {n: float(np.abs(enc.encode(images[:n], None) - full[:n]).max()) for n in ROWS}
            row[f"{mode} fallback"] = enc.fallback
        enc = load_encoder(model, embedding_kind="image", graph="eager")
        pixels = enc.prepare_images(images[:32]).pixels
        with torch.inference_mode():
            tower = enc._net.get_image_features
            # L2-normalised, as an image embedding is (Encoder.encode).
            a = torch.nn.functional.normalize(tower(pixel_values=pixels).pooler_output, dim=-1)
            b = torch.nn.functional.normalize(tower(pixel_values=pixels.contiguous()).pooler_output, dim=-1)
        row["channels_last vs contiguous, one call of 32"] = float((a - b).abs().max())
        row["input is channels_last"] = bool(pixels.is_contiguous(memory_format=torch.channels_last))
        out["models"][model] = row
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", default="tiny-siglip,sim-siglip")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--one", action="store_true", help=argparse.SUPPRESS)  # the per-ISA child
    args = parser.parse_args()
    models = args.models.split(",")
    if args.one:
        json.dump(measure(models), sys.stdout)
        return
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    results = []
    for capability, onednn, flag in ISAS:
        if flag is not None and f" {flag}" not in flags:
            print(f"{capability}: skipped (this CPU has no {flag})")
            continue
        env = {**os.environ, "ATEN_CPU_CAPABILITY": capability, "ONEDNN_MAX_CPU_ISA": onednn}
        done = subprocess.run(
            [sys.executable, __file__, "--one", "--models", args.models], env=env, capture_output=True, text=True
        )
        if done.returncode:
            sys.exit(f"{capability}: failed:\n{done.stderr[-2000:]}")
        result = json.loads(done.stdout)
        results.append(result)
        for model, row in result["models"].items():
            dyn = ", ".join(f"{n}: {v:.1e}" for n, v in row["dynamic"].items())
            det = ", ".join(f"{n}: {v:.1e}" for n, v in row["deterministic"].items())
            print(
                f"{result['capability']} {model}: vs a call of {FULL} rows, dynamic {{{dyn}}}; deterministic {{{det}}}"
            )
            print(
                f"  fallback: {row['deterministic fallback']}; channels-last input {row['input is channels_last']}, "
                f"channels-last vs contiguous at one call of 32: {row['channels_last vs contiguous, one call of 32']:.1e}"
            )
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
