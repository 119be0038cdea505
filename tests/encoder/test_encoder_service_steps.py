"""The service loop's steps without a bus: grouping by image size, row splitting, what counts as malformed."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from vlnav_testing import obs_batch

from vlnav.common.bus import Received
from vlnav.common.messages import MessageError, ObsBatch
from vlnav.services.encoder.backends import PreparedImages, load_encoder
from vlnav.services.encoder.batcher import Request
from vlnav.services.encoder.service import check_encodable, encode_and_answer, prepare, pull
from vlnav.services.encoder.stats import EncoderStats


def obs(seq: int, n: int, px: int, images: bool = True) -> ObsBatch:
    ids = np.arange(n, dtype=np.int64) + seq * 100
    rng = np.random.default_rng(seq)
    return obs_batch(
        f"w{seq % 2}",
        seq,
        ids,
        episodes=ids,
        episode_steps=ids,
        images=rng.integers(0, 256, (n, px, px, 3), dtype=np.uint8) if images else None,
    )


class Recorder:
    def __init__(self) -> None:
        self.sent: list[tuple[ObsBatch, np.ndarray, float]] = []

    def send(self, o: ObsBatch, emb: np.ndarray, queue_ms: float) -> None:
        self.sent.append((o, emb, queue_ms))


def test_mixed_image_sizes_become_separate_model_calls_and_rows_go_back_to_their_batch() -> None:
    batch = [Request(o, len(o.env_ids), 0) for o in (obs(0, 3, 64), obs(1, 2, 96), obs(2, 4, 64))]
    groups = prepare(batch)
    assert [len(g.requests) for g in groups] == [2, 1]
    assert [a.shape for a in groups[0].images] == [(3, 64, 64, 3), (4, 64, 64, 3)] and len(groups[0].texts) == 7
    encoder, answers, stats = load_encoder("tiny-siglip"), Recorder(), EncoderStats({})
    encode_and_answer(groups, encoder, answers, stats)
    assert [o.seq for o, _, _ in answers.sent] == [0, 2, 1]
    # The same with the images prepared ahead (as the decoder thread does), for one of the three batches.
    batch[1].prepared = encoder.prepare_images(batch[1].item.images)
    again = Recorder()
    encode_and_answer(prepare(batch), encoder, again, EncoderStats({}))
    for (_, a, _), (_, b, _) in zip(answers.sent, again.sent, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)
    for o, emb, wait_ms in answers.sent:
        np.testing.assert_allclose(emb, encoder.encode(o.images, o.instructions), atol=1e-5)
        assert wait_ms > 0
    snap = stats.snapshot()
    assert snap["batch_size_hist"] == {"2": 1, "7": 1} and snap["encoded_batches"] == 3 and snap["encoded_images"] == 9


@pytest.mark.parametrize(
    "kind, family, ok",
    [("joint", "siglip", False), ("image", "clip", False), ("text", "siglip", True), ("text", "vilt", False)],
)
def test_obs_without_images_is_malformed_unless_text_only(kind: str, family: str, ok: bool) -> None:
    encoder = SimpleNamespace(embedding_kind=kind, family=family)
    o = obs(0, 2, 64, images=False)
    if ok:
        check_encodable(o, encoder)  # type: ignore[arg-type]
    else:
        with pytest.raises(MessageError, match="images"):
            check_encodable(o, encoder)  # type: ignore[arg-type]


def test_batches_the_model_rejects_are_counted_and_skipped() -> None:
    class Picky:
        def encode(self, images, texts):  # noqa: ANN001, ANN201 - a stand-in for Encoder
            raise ValueError("image too small for this processor")

    answers, stats = Recorder(), EncoderStats({})
    encode_and_answer(prepare([Request(obs(0, 2, 64), 2, 0)]), Picky(), answers, stats)  # type: ignore[arg-type]
    assert answers.sent == [] and stats.snapshot()["malformed"] == 1
    assert "too small" in stats.snapshot()["last_malformed"]


def _payload(m: bytes | ObsBatch) -> bytes:
    return m if isinstance(m, bytes) else m.encode()


class ListInbox:
    """What pull() reads from an Inbox: received samples, in order."""

    def __init__(self, items: list[bytes | ObsBatch]) -> None:
        # A batch comes on its own worker's key (a payload must agree with its key); raw bytes on w0's.
        self._items = [
            Received(f"vlnav/r/obs/{'w0' if isinstance(m, bytes) else m.worker}/enc0", _payload(m), i)
            for i, m in enumerate(items)
        ]

    def get(self, timeout: float | None = None) -> Received | None:
        return self._items.pop(0) if self._items else None

    get_nowait = get


def test_pull_skips_batches_whose_images_the_model_cannot_take_and_returns_the_next() -> None:
    # Preprocessing runs in pull (the decoder thread): images the model refuses there (a processor's size
    # rules) are counted as malformed, and the good batch behind them comes out prepared.
    real = load_encoder("tiny-siglip")

    class PickyAbout64:
        embedding_kind, family = real.embedding_kind, real.family

        def prepare_images(self, images):  # noqa: ANN001, ANN201 - a stand-in for Encoder
            if images.shape[1] == 64:
                raise ValueError("64 px is too small for this processor")
            return real.prepare_images(images)

    stats = EncoderStats({})
    inbox = ListInbox([b"\x93not a message", obs(0, 2, 64), obs(1, 2, 96)])
    req = pull(inbox, 0.0, PickyAbout64(), stats)  # type: ignore[arg-type]
    assert req is not None and req.item.seq == 1 and isinstance(req.prepared, PreparedImages)
    snap = stats.snapshot()
    assert snap["malformed"] == 2 and "too small" in snap["last_malformed"]
    assert pull(inbox, 0.0, PickyAbout64(), stats) is None  # type: ignore[arg-type]
