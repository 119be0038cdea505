"""Bit-identical runs: the same small `vlnav pipeline` (controls on) run twice, once with two sim workers and
once with one, gives the same demonstrations, checkpoints and per-episode records (every service a real
process, the encoder in its deterministic mode), on an emulated AVX2 CPU. The second run is both the repeat and
the other worker count: a run that differed from itself would not match a run on another split of the
episodes (a third run, a plain repeat, was dropped for the suite's time). That a pipeline completes on the
baseline ISA (ATEN_CPU_CAPABILITY=default) is test_eval_pipeline's run: one pipeline less here."""

from __future__ import annotations

import json
import os
import subprocess

import pytest
from vlnav_testing import STEP_LIMIT

from vlnav.services.stack.launcher import vlnav_argv

SMALL = ("--train-episodes", "4", "--eval-episodes", "3", "--epochs", "2", "--bc-seeds", "1", *STEP_LIMIT)


def _has_avx2() -> bool:
    try:
        return " avx2 " in open("/proc/cpuinfo").read().replace("\n", " ")
    except OSError:
        return False


ISA = "avx2" if _has_avx2() else "default"
"""The repeated runs' ISA: AVX2, where the deterministic mode once failed (shared/notes/determinism.md)."""


def _pipeline(out, *extra):
    proc = subprocess.run(
        vlnav_argv("pipeline", *SMALL, "--out", str(out), *extra),
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, "MUJOCO_GL": "egl", "ATEN_CPU_CAPABILITY": ISA},
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads((out / "report.json").read_text())


def _results(doc):
    return {
        lab: [(r["seed"], r["episode"], r["outcome"], r["steps"], r["return"]) for r in recs]
        for lab, recs in doc["records"].items()
    }


@pytest.mark.slow
@pytest.mark.timeout(2700)
def test_a_pipeline_repeats_bit_for_bit_with_one_or_two_workers(tmp_path):
    first = _pipeline(tmp_path / "a", "--workers", "2")
    again = _pipeline(tmp_path / "b", "--workers", "1")
    assert first["meta"]["computed on"]["cpu_capability"] == ISA.upper()
    # By construction, not by fallback: 32-row calls hold on this CPU.
    assert first["meta"]["encoder batching"] == "deterministic: every model call of exactly 32 rows (padded)"
    prints = first["fingerprints"]
    # Four students (joint and three controls), each fingerprinted, and the demonstrations they learned from.
    assert len(prints["checkpoints"]) == 4 and len(prints["demonstrations"]) == 4
    assert len(prints["episode outcomes"]) == 5
    assert again["fingerprints"] == prints
    assert _results(again) == _results(first)
    # The fingerprint is of the weights: the files themselves are equal.
    for lab, t in first["extras"]["students"].items():
        b = again["extras"]["students"][lab]
        assert (tmp_path / "a").joinpath(*t["checkpoint"].split("/")[-2:], "model.safetensors").read_bytes() == (
            tmp_path / "b"
        ).joinpath(*b["checkpoint"].split("/")[-2:], "model.safetensors").read_bytes()
