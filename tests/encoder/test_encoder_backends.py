"""Backends: tiny checkpoints load through from_pretrained, embeddings follow the paper, offline fails fast."""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from vlnav.services.bench.pipeline import sample_frames
from vlnav.services.encoder import backends, sources, tiny
from vlnav.services.encoder.backends import load_encoder
from vlnav.services.encoder.sources import ModelUnavailableError

RNG = np.random.default_rng(1)
IMAGES = RNG.integers(0, 256, (4, 96, 96, 3), dtype=np.uint8)
TEXTS = [
    "the target is the red ball which is to your left.",
    "go to the blue ball",
    "the target is the red ball which is to your left.",
    "the target is the green ball which is straight ahead.",
]


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    """Four rendered 256x256 ego frames: what the encoder is fed in a run."""
    return sample_frames("paper", 4)[0]


@pytest.fixture(scope="module")
def encoders() -> dict[str, backends.Encoder]:
    return {name: load_encoder(name) for name in tiny.TINY_NAMES}


def test_tiny_build_is_deterministic(tmp_path: Path) -> None:
    a = tiny.ensure_tiny("tiny-clip", tmp_path / "a")
    b = tiny.ensure_tiny("tiny-clip", tmp_path / "b")
    digest = [hashlib.sha256((d / "model.safetensors").read_bytes()).hexdigest() for d in (a, b)]
    assert digest[0] == digest[1]
    assert tiny.ensure_tiny("tiny-clip", tmp_path / "a") == a  # cached: no rebuild


def test_tiny_models_load_through_from_pretrained(encoders: dict) -> None:
    dims = {name: enc.dim for name, enc in encoders.items()}
    assert dims == {"tiny-siglip": 64, "tiny-clip": 32, "tiny-vilt": 48}
    for name, enc in encoders.items():
        assert enc.is_tiny and enc.model == name and enc.family == tiny.TINY_SPECS[name].family
        out = enc.encode(IMAGES, TEXTS)
        assert out.shape == (4, enc.dim) and out.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)
        assert not np.allclose(out[0], out[1])  # different image and text give different embeddings


@pytest.mark.parametrize("name", ["tiny-siglip", "tiny-clip"])
def test_joint_is_l2_of_sum_of_l2_image_and_text(encoders: dict, frames: np.ndarray, name: str) -> None:
    # The reference preprocesses with the checkpoint's own processor; the encoder with its default (torch,
    # which gives the same pixels on rendered frames).
    enc = encoders[name]
    model, proc = enc._net, enc._processor
    pixels = proc.image_processor(images=list(frames), return_tensors="pt")
    tokens = proc.tokenizer(TEXTS, padding="max_length", truncation=True, return_tensors="pt")
    if name == "tiny-siglip":
        tokens.pop("attention_mask")
    with torch.inference_mode():
        img = model.get_image_features(**pixels).pooler_output
        txt = model.get_text_features(**tokens).pooler_output
    l2 = torch.nn.functional.normalize
    expected = l2(l2(img, dim=-1) + l2(txt, dim=-1), dim=-1).numpy()
    np.testing.assert_allclose(enc.encode(frames, TEXTS), expected, atol=1e-5)
    np.testing.assert_allclose(
        load_encoder(name, embedding_kind="image").encode(frames, None), l2(img, dim=-1).numpy(), atol=1e-5
    )
    np.testing.assert_allclose(
        load_encoder(name, embedding_kind="text").encode(None, TEXTS), l2(txt, dim=-1).numpy(), atol=1e-5
    )


def test_vilt_is_normalised_pooled_output(encoders: dict) -> None:
    enc = encoders["tiny-vilt"]
    inputs = enc._processor(images=list(IMAGES), text=TEXTS, padding="max_length", truncation=True, return_tensors="pt")
    with torch.inference_mode():
        pooled = enc._net(**inputs).pooler_output
    np.testing.assert_allclose(
        enc.encode(IMAGES, TEXTS), torch.nn.functional.normalize(pooled, dim=-1).numpy(), atol=1e-5
    )
    with pytest.raises(ValueError, match="only embedding_kind='joint'"):
        load_encoder("tiny-vilt", embedding_kind="image")


@pytest.mark.parametrize("name", tiny.TINY_NAMES)
def test_embedding_does_not_depend_on_batch_composition(encoders: dict, name: str) -> None:
    enc = encoders[name]
    alone = enc.encode(IMAGES[:1], TEXTS[:1])
    enc.clear_text_cache()  # recompute the text with a long neighbour in the same tokenizer call
    mixed = enc.encode(IMAGES[:2], [TEXTS[0], "go " * 30])
    np.testing.assert_allclose(alone[0], mixed[0], atol=1e-5)


def test_text_cache_computes_each_string_once(encoders: dict) -> None:
    enc = encoders["tiny-siglip"]
    enc.clear_text_cache()
    first = enc.encode(IMAGES, TEXTS)
    assert (enc.text_cache_misses, enc.text_cache_hits) == (3, 1)  # TEXTS holds 3 distinct strings
    again = enc.encode(IMAGES, TEXTS)
    assert (enc.text_cache_misses, enc.text_cache_hits) == (3, 5)
    np.testing.assert_array_equal(first, again)


@pytest.mark.parametrize("preprocess", ["processor", "torch"])
def test_images_as_a_list_of_arrays_equal_one_array(preprocess: str) -> None:
    enc = load_encoder("tiny-siglip", preprocess=preprocess)
    np.testing.assert_allclose(enc.encode([IMAGES[:1], IMAGES[1:]], TEXTS), enc.encode(IMAGES, TEXTS), atol=1e-6)
    with pytest.raises(ValueError, match="of one size"):
        enc.encode([IMAGES[:1], IMAGES[1:, :64]], TEXTS)


def test_bad_inputs_are_rejected(encoders: dict) -> None:
    enc = encoders["tiny-siglip"]
    with pytest.raises(ValueError, match="uint8"):
        enc.encode(IMAGES.astype(np.float32), TEXTS)
    with pytest.raises(ValueError, match="one instruction per image"):
        enc.encode(IMAGES, TEXTS[:2])


@pytest.mark.parametrize(
    "model, match",
    [
        ("google/siglip-so400m-patch14-384", "huggingface-cli download"),
        ("some-org/not-a-model", "not available locally"),
        ("tiny-bert", "built-in tiny models"),
        ("/nonexistent/checkpoint/dir", "does not exist"),
    ],
)
def test_unavailable_models_fail_fast_with_instructions(
    model: str, match: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(sources.ALLOW_DOWNLOAD_ENV, raising=False)
    t0 = time.monotonic()
    with pytest.raises(ModelUnavailableError, match=match):
        load_encoder(model)
    assert time.monotonic() - t0 < 2.0


def test_local_checkpoint_directory_loads(tmp_path: Path) -> None:
    path = tiny.ensure_tiny("tiny-siglip", tmp_path)
    enc = load_encoder(str(path))
    assert enc.family == "siglip" and not enc.is_tiny and enc.dim == 64
    np.testing.assert_allclose(enc.encode(IMAGES, TEXTS), load_encoder("tiny-siglip").encode(IMAGES, TEXTS), atol=1e-6)


def test_torch_preprocessing_matches_processor(encoders: dict, frames: np.ndarray) -> None:
    # On a CPU the torch path resizes in uint8 as PIL does: the same pixels, up to a rare one-level rounding
    # difference (random noise is the worst case for it; rendered frames come out identical).
    for name in ("tiny-siglip", "tiny-clip"):
        ref = load_encoder(name, preprocess="processor")
        fast = encoders[name]
        assert fast.preprocess == "torch"  # what auto picks on a CPU
        np.testing.assert_allclose(
            fast._pixels([frames])["pixel_values"], ref._pixels([frames])["pixel_values"], atol=1e-6
        )  # float rounding of rescale and normalise only
        a = fast._pixels([IMAGES])["pixel_values"]
        b = ref._pixels([IMAGES])["pixel_values"]
        assert a.shape == b.shape
        step = 1 / 255 / min(ref._processor.image_processor.image_std)  # one uint8 level, normalised
        assert (a - b).abs().max().item() <= step * 1.01
        assert ((a - b).abs() > 1e-6).float().mean().item() < 0.01
        cos = (fast.encode(IMAGES, TEXTS) * ref.encode(IMAGES, TEXTS)).sum(axis=1)
        assert cos.min() > 0.999


def test_so400m_architecture_config() -> None:
    cfg = sources.so400m_config()
    v, t = cfg.vision_config, cfg.text_config
    assert (v.hidden_size, v.num_hidden_layers, v.num_attention_heads, v.intermediate_size) == (1152, 27, 16, 4304)
    assert (v.patch_size, v.image_size) == (14, 384)
    assert (t.hidden_size, t.num_hidden_layers, t.num_attention_heads, t.intermediate_size) == (1152, 27, 16, 4304)
    assert (t.vocab_size, t.max_position_embeddings) == (32000, 64)


def test_random_siglip_builder_runs_a_shallow_so400m() -> None:
    # One layer per tower keeps this quick on a CPU; the full 27 layers run in `vlnav bench encoder
    # --model so400m-random --device cuda`.
    model, processor = sources.build_random_siglip(sources.so400m_config(num_layers=1), "cpu", torch.float32)
    source = sources.ModelSource(sources.SO400M_RANDOM, None, "siglip", False)
    enc = backends.Encoder(source, model, processor, "joint", "cpu", torch.float32)
    out = enc.encode(IMAGES[:2], TEXTS[:2])
    assert enc.dim == 1152 and out.shape == (2, 1152)
    assert processor.image_processor.size.height == 384


def test_so400m_depth_variants_resolve_offline() -> None:
    # so400m-random-L<n>: the So400M widths, input and embedding with its first n layers (tests, short runs).
    assert sources.so400m_layers("so400m-random") == 27
    assert sources.so400m_layers("so400m-random-L1") == 1
    assert sources.so400m_layers("tiny-siglip") == 0
    src = sources.resolve("so400m-random-L2")
    assert (src.path, src.family, src.is_tiny) == (None, "siglip", False)
    for bad in ("so400m-random-L0", "so400m-random-L28", "so400m-random-2", "so400m-random-Lx"):
        with pytest.raises(ModelUnavailableError, match="so400m-random-L<n>"):
            sources.resolve(bad)


def test_deterministic_rows_are_one_for_so400m_size_models() -> None:
    # Padding the 1-2 live rows of a short run to 32 would cost 16-32 full-size image calls per step on a CPU.
    assert sources.deterministic_rows("tiny-siglip", 32) == 32
    assert sources.deterministic_rows("sim-siglip", 32) == 32
    for name in ("so400m-random", "so400m-random-L1", sources.SO400M_HUB_ID):
        assert sources.deterministic_rows(name, 32) == sources.FULL_SIZE_CALL_ROWS == 1
        assert sources.deterministic_rows(name, 32, "cuda:0") == 32  # a padded row costs little on a GPU


@pytest.mark.slow
def test_shallow_so400m_loads_by_name_in_the_deterministic_mode() -> None:
    enc = load_encoder("so400m-random-L1", call_rows=sources.deterministic_rows("so400m-random-L1", 32))
    assert (enc.dim, enc.call_rows, enc.image_size_px) == (1152, 1, 384)
    one = enc.encode(IMAGES[:1], TEXTS[:1])
    np.testing.assert_array_equal(enc.encode(IMAGES[:3], TEXTS[:3])[:1], one)


@pytest.mark.parametrize("name", ["tiny-siglip", "tiny-clip"])
def test_prepared_images_encode_as_the_arrays_they_came_from(encoders: dict, frames: np.ndarray, name: str) -> None:
    # The service preprocesses on its decoder thread; what the model then gets must not change.
    enc = encoders[name]
    prepared = enc.prepare_images(frames[:3])
    assert isinstance(prepared, backends.PreparedImages) and len(prepared) == 3
    mixed = enc.encode([prepared, frames[3:]], TEXTS)
    np.testing.assert_allclose(mixed, enc.encode(frames, TEXTS), atol=1e-6)
    with pytest.raises(ValueError, match="one size"):
        enc.encode([prepared, IMAGES[:1]], TEXTS[:4])
    with pytest.raises(ValueError, match="uint8"):
        enc.prepare_images(frames.astype(np.float32))


def test_processor_preprocessing_leaves_images_for_the_model_call(frames: np.ndarray) -> None:
    enc = load_encoder("tiny-siglip", preprocess="processor")
    assert enc.prepare_images(frames) is frames
    torch_enc = load_encoder("tiny-siglip", preprocess="torch")
    with pytest.raises(ValueError, match="preprocess='torch'"):
        enc.encode([torch_enc.prepare_images(frames)], TEXTS)


def test_deterministic_mode_gives_a_row_the_same_bits_alone_in_three_and_in_a_full_call() -> None:
    from vlnav.services.encoder.backends import load_encoder

    rng = np.random.default_rng(11)
    images = rng.integers(0, 256, (40, 64, 64, 3), dtype=np.uint8)
    texts = [f"The target is the {c} ball which is to your left. Move toward the ball." for c in "abcd"] * 10
    for kind in ("joint", "image", "text"):
        enc = load_encoder("tiny-siglip", embedding_kind=kind, call_rows=32)
        full = enc.encode(images, texts)
        enc.clear_text_cache()
        alone = np.concatenate([enc.encode(images[i : i + 1], texts[i : i + 1]) for i in range(4)])
        enc.clear_text_cache()
        three = enc.encode(images[:3], texts[:3])
        assert np.array_equal(alone, full[:4]) and np.array_equal(three, full[:3]), kind
    # Without it, calls of other shapes round differently on this CPU (why the mode exists).
    dyn = load_encoder("tiny-siglip", embedding_kind="image")
    assert not np.array_equal(dyn.encode(images[:1], None), dyn.encode(images, None)[:1])
