"""Deterministic mode by construction, on every CPU torch can dispatch to here.

Each ISA runs in a process of its own with ATEN_CPU_CAPABILITY and ONEDNN_MAX_CPU_ISA set before torch loads
(tests/encoder/isa_determinism_probe.py): that is how this machine stands in for the CPUs it is not. AVX-512
runs only where the CPU has it. The layout test holds on any CPU: it checks what reaches the model, not the
rounding of one machine's kernels (shared/notes/determinism.md: an AVX2 CPU rounds a contiguous and a
channels-last input of the patch convolution differently).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vlnav.services.encoder.backends import load_encoder


def _cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    return set(line.split(":", 1)[-1].split())


ISAS = [
    pytest.param("default", "SSE41", id="default"),
    pytest.param("avx2", "AVX2", id="avx2", marks=pytest.mark.skipif("avx2" not in _cpu_flags(), reason="no AVX2")),
    pytest.param(
        "avx512",
        "AVX512_CORE",
        id="avx512",
        marks=pytest.mark.skipif("avx512f" not in _cpu_flags(), reason="this CPU has no AVX-512"),
    ),
]


@pytest.mark.slow
@pytest.mark.timeout(900)  # about 2 min alone; up to 9 min beside a pipeline on 2 cores
@pytest.mark.parametrize(("capability", "onednn"), ISAS)
def test_every_model_path_keeps_a_rows_bits_under_each_isa(capability: str, onednn: str) -> None:
    env = {**os.environ, "ATEN_CPU_CAPABILITY": capability, "ONEDNN_MAX_CPU_ISA": onednn}
    probe = Path(__file__).with_name("isa_determinism_probe.py")
    done = subprocess.run([sys.executable, str(probe)], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout)
    assert result["capability"] == capability.upper()
    failed = {name: why for name, why in result["checks"].items() if why != "ok"}
    assert not failed, failed
    assert len(result["checks"]) == 14  # 11 encoder paths, the student, the expert, BC training


def test_padded_and_full_calls_reach_the_model_in_one_layout() -> None:
    enc = load_encoder("tiny-siglip", embedding_kind="image", graph="eager", call_rows=8)
    seen: list[tuple[tuple[int, ...], tuple[int, ...]]] = []
    tower = enc._net.vision_model
    hook = tower.embeddings.patch_embedding.register_forward_pre_hook(
        lambda _m, args: seen.append((tuple(args[0].shape), tuple(args[0].stride())))
    )
    try:
        images = np.random.default_rng(0).integers(0, 256, (11, 64, 64, 3), dtype=np.uint8)
        enc.encode(images, None)  # one full call of 8 rows, one padded call of 3 + 5
        enc.encode(images[:1], None)  # one padded call of 1 + 7
    finally:
        hook.remove()
    assert len(seen) == 3 and len(set(seen)) == 1, seen


def test_a_failed_probe_falls_back_to_one_row_per_call_in_one_line(monkeypatch, caplog) -> None:
    from vlnav.services.encoder import backends

    real = backends.Encoder._row_dependence
    verdicts: list[int] = []

    def calls_of_eight_disagree(self: backends.Encoder) -> str | None:
        # The probe's verdict as an AVX2 CPU once gave it for padded calls; the real probe for one-row calls.
        verdicts.append(self.call_rows)
        return "a row's image embedding differs by up to 1.3e-07" if self.call_rows > 1 else real(self)

    monkeypatch.setattr(backends.Encoder, "_row_dependence", calls_of_eight_disagree)
    with caplog.at_level("WARNING", logger="vlnav.services.encoder.backends"):
        enc = load_encoder("tiny-siglip", embedding_kind="image", call_rows=8)
    assert verdicts == [8, 1] and enc.call_rows == 1
    assert enc.batching.startswith("deterministic, fallback: every model call of exactly 1 row (calls of 8 rows")
    lines = [r.getMessage() for r in caplog.records if "falling back" in r.getMessage()]
    assert len(lines) == 1 and "\n" not in lines[0]
    images = np.random.default_rng(0).integers(0, 256, (5, 64, 64, 3), dtype=np.uint8)
    full = enc.encode(images, None)
    assert np.array_equal(enc.encode(images[3:4], None), full[3:4])


def test_one_row_calls_is_the_fallback_chosen_up_front() -> None:
    from vlnav.services.encoder.config import EncoderConfig
    from vlnav.services.encoder.service import call_rows_of

    assert call_rows_of(EncoderConfig(deterministic=True, max_batch=16)) == 16
    assert call_rows_of(EncoderConfig(deterministic=True, max_batch=16, one_row_calls=True)) == 1
    assert call_rows_of(EncoderConfig(deterministic=False, one_row_calls=True)) == 0
