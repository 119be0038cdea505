"""Numeric drift fails here: today's tiny-siglip embeddings of a fixed frame and a seeded BC policy's outputs
must match the kept golden values (tests/artifacts/golden.py says how and when to rewrite them)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

_SPEC = importlib.util.spec_from_file_location("golden", Path(__file__).parents[1] / "artifacts" / "golden.py")
assert _SPEC is not None and _SPEC.loader is not None
golden = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(golden)


@pytest.fixture(scope="module")
def now() -> dict[str, np.ndarray]:
    return golden.compute()


@pytest.fixture(scope="module")
def kept() -> dict[str, np.ndarray]:
    with np.load(golden.PATH) as data:
        return {k: data[k] for k in data.files}


@pytest.mark.parametrize("name", ["emb_joint", "emb_image", "emb_text", "bc_out"])
def test_numbers_match_the_golden_ones(now, kept, name: str) -> None:
    assert now[name].shape == kept[name].shape and now[name].dtype == kept[name].dtype
    # Tight enough for a changed preprocessing or init to fail, loose enough for a BLAS's summation order.
    np.testing.assert_allclose(now[name], kept[name], rtol=1e-5, atol=1e-6)


def test_the_golden_values_are_not_degenerate(kept) -> None:
    for kind in ("joint", "image", "text"):
        emb = kept[f"emb_{kind}"]
        assert np.isfinite(emb).all() and abs(np.linalg.norm(emb) - 1.0) < 1e-4  # L2-normalised, as the paper's
    assert not np.allclose(kept["emb_image"], kept["emb_text"])
    assert kept["bc_out"].shape == (5, 2) and np.abs(kept["bc_out"]).max() <= 1.0 and kept["bc_out"].std() > 0
