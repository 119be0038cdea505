"""The image tower traced with torch.jit gives eager's embeddings exactly, at every batch size; a trace that
does not match falls back to eager."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from vlnav.services.encoder.backends import load_encoder

RNG = np.random.default_rng(7)
TEXTS = ["the target is the red ball which is to your left.", "go to the blue ball"]


@pytest.mark.parametrize("model", ["tiny-siglip", "tiny-clip"])
@pytest.mark.parametrize("kind", ["joint", "image"])
def test_traced_tower_gives_eagers_embeddings(model, kind):
    traced, eager = (
        load_encoder(model, embedding_kind=kind, graph="trace"),
        load_encoder(model, embedding_kind=kind, graph="eager"),
    )
    assert (traced.graph, eager.graph) == ("trace", "eager")
    for n in (1, 5, 32):  # the trace was recorded at 2
        images = RNG.integers(0, 256, (n, 256, 256, 3), dtype=np.uint8)
        texts = [TEXTS[i % 2] for i in range(n)]
        np.testing.assert_array_equal(traced.encode(images, texts), eager.encode(images, texts))
    prepared = [traced.prepare_images(images[:3]), traced.prepare_images(images[3:7])]  # the service's path
    np.testing.assert_array_equal(traced.encode(prepared, texts[:7]), eager.encode(images[:7], texts[:7]))


def test_auto_traces_siglip_and_clip_on_a_cpu_and_never_vilt():
    assert load_encoder("tiny-siglip").graph == "trace"
    assert load_encoder("tiny-vilt").graph == "eager"
    assert load_encoder("tiny-siglip", embedding_kind="text").graph == "eager"  # no image tower to run
    with pytest.raises(ValueError, match="not implemented for ViLT"):
        load_encoder("tiny-vilt", graph="trace")
    with pytest.raises(ValueError, match="'jit'"):
        load_encoder("tiny-siglip", graph="jit")


def test_a_trace_that_differs_from_eager_is_dropped(monkeypatch, caplog):
    real_trace = torch.jit.trace

    def off_by_a_bit(module, example, **kwargs):
        traced = real_trace(module, example, **kwargs)
        return lambda x: traced(x) + 1e-3

    monkeypatch.setattr(torch.jit, "trace", off_by_a_bit)
    with caplog.at_level(logging.WARNING):
        enc = load_encoder("tiny-siglip", graph="trace")
    assert enc.graph == "eager" and "tracing the image tower failed" in caplog.text
    monkeypatch.undo()
    images = RNG.integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)
    np.testing.assert_array_equal(
        enc.encode(images, TEXTS + TEXTS[:1]),
        load_encoder("tiny-siglip", graph="eager").encode(images, TEXTS + TEXTS[:1]),
    )
