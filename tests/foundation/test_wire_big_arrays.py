"""Big arrays (camera frames) are packed with one copy and read in place, yet the bytes on the wire are
msgpack's own and the decoded message is what a plain msgpack decode gives, whatever the payload holds."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from vlnav_testing import obs_batch

from vlnav.common import messages, messages_codec
from vlnav.common.messages import MessageError, ObsBatch, decode


def _obs(
    n: int = 4,
    px: int = 128,
    instructions: list[str] | None = None,
    images: np.ndarray | None = None,
    state: np.ndarray | None = None,
    seq: int = 3,
) -> ObsBatch:
    rng = np.random.default_rng(seq)
    return obs_batch(
        "w0",
        seq,
        np.arange(n, dtype=np.int64),
        episode_steps=np.arange(n, dtype=np.int32),
        state=state if state is not None else rng.standard_normal((n, 12)).astype(np.float32),
        instructions=instructions or [f"go to the ball {i}" for i in range(n)],
        images=images if images is not None else rng.integers(0, 256, (n, px, px, 3), np.uint8),
    )


def _plain_msgpack(msg: messages.Message) -> bytes:
    """What encode wrote before big arrays got their own path: msgpack.packb of the whole body."""
    body = {"v": messages.SCHEMA_VERSION, "msg": msg.KIND}
    for name, spec in msg.SPEC.items():
        value = getattr(msg, name)
        body[name] = (
            messages.pack_array(value) if isinstance(spec, messages_codec._Arr) and value is not None else value
        )
    return msgpack.packb(body, use_bin_type=True)


@pytest.mark.parametrize("n,px", [(1, 8), (1, 148), (2, 256), (16, 256)])
def test_encode_writes_msgpacks_own_bytes(n, px):
    msg = _obs(n, px)
    assert msg.encode() == _plain_msgpack(msg)


def test_big_images_are_viewed_in_the_payload_not_copied():
    msg = _obs(8, 256)
    payload = msg.encode()
    back = decode(payload)
    assert back == msg
    assert np.shares_memory(back.images, np.frombuffer(payload, np.uint8))
    assert not back.images.flags.writeable
    small = _obs(2, 16)  # under BIG_BIN: msgpack's own copy, as before
    assert small.images.nbytes < messages.BIG_BIN and decode(small.encode()) == small


def test_text_that_looks_like_a_bin32_header_is_just_text():
    tricky = ["\u00a4data\u0186" * 50, "data\u00c6\u0000\u0001\u0000\u0000 then more", "\u00a4data"]
    msg = _obs(3, 200, instructions=tricky)
    payload = msg.encode()
    assert b"\xa4data\xc6" in payload.split(b"images")[0]  # the lookalike really is in the text
    assert decode(payload) == msg and payload == _plain_msgpack(msg)


def test_pixels_that_hold_a_header_lookalike_are_skipped_not_searched():
    images = np.zeros((2, 200, 200, 3), np.uint8)
    fake = b"\xa4data\xc6" + (70_000).to_bytes(4, "big")
    flat = images.reshape(-1)
    for at in (0, 1000, 100_000):
        flat[at : at + len(fake)] = np.frombuffer(fake, np.uint8)
    msg = _obs(2, images=images)
    assert decode(msg.encode()) == msg


def test_a_lookalike_inside_a_small_array_falls_back_to_the_plain_decode():
    # state's bytes (a bin8/bin16, never skipped) hold a fake header whose length reaches into the frames.
    fake = b"\xa4data\xc6" + (70_000).to_bytes(4, "big")
    raw = bytearray(np.zeros((4, 12), np.float32).tobytes())
    raw[8 : 8 + len(fake)] = fake
    state = np.frombuffer(bytes(raw), np.float32).reshape(4, 12).copy()
    state[~np.isfinite(state)] = 0.0  # keep it a valid message: only the header bytes matter here
    raw = bytearray(state.tobytes())
    assert fake in raw
    msg = _obs(4, 256, state=state)
    payload = msg.encode()
    assert (
        messages_codec._big_bins(payload)[0][1] - messages_codec._big_bins(payload)[0][0] == 70_005
    )  # the fake is found
    assert decode(payload) == msg


def test_a_stand_in_already_in_the_payload_is_refused_as_plain_msgpack_would():
    msg = _obs(2, 256)
    body = msgpack.unpackb(msg.encode(), raw=False)
    body["state"]["data"] = msgpack.ExtType(127, (0).to_bytes(4, "big"))
    with pytest.raises(MessageError, match="state: data must be binary"):
        decode(msgpack.packb(body, use_bin_type=True))


def test_a_stand_in_after_the_real_frames_is_refused_too():
    # One real big bin (the frames, cut out as stand-in 0) and, after it, a forged stand-in 1 in a later
    # array's data: more stand-ins than bins cut out.
    body = msgpack.unpackb(_obs(2, 256).encode(), raw=False)
    body["zz_extra"] = {"dtype": "uint8", "shape": [4], "data": msgpack.ExtType(127, (1).to_bytes(4, "big"))}
    payload = msgpack.packb(body, use_bin_type=True)
    assert len(messages_codec._big_bins(payload)) == 1
    assert decode(payload) == decode(_plain_payload_of(body))  # the extra field is ignored, as unknown fields are


def _plain_payload_of(body: dict) -> bytes:
    return msgpack.packb({k: v for k, v in body.items() if k != "zz_extra"}, use_bin_type=True)


@pytest.mark.parametrize("cut", [10, 5000, 100_000, -7, -1])
def test_truncated_big_payloads_still_give_a_message_error(cut):
    payload = _obs(4, 256).encode()
    with pytest.raises(MessageError):
        decode(payload[:cut])


def test_a_wrong_length_in_the_frames_header_is_a_message_error():
    payload = bytearray(_obs(4, 256).encode())
    at = payload.index(b"\xa4data\xc6", payload.index(b"images"))
    n = int.from_bytes(payload[at + 6 : at + 10], "big")
    payload[at + 6 : at + 10] = (n - 3).to_bytes(4, "big")
    with pytest.raises(MessageError):
        decode(bytes(payload))


def _plain_decode(payload: bytes) -> ObsBatch | None:
    """decode() with the in-place path switched off: msgpack.unpackb of the whole payload."""
    saved = messages_codec._big_bins
    messages_codec._big_bins = lambda payload: []
    try:
        return decode(payload, ObsBatch)
    except MessageError:
        return None
    finally:
        messages_codec._big_bins = saved


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_mutated_big_payloads_decode_as_plain_msgpack_does(data):
    payload = bytearray(_obs(2, 190, seq=data.draw(st.integers(0, 5))).encode())
    head = payload.index(b"images") + 64  # mutations where they change the structure, not only pixels
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.one_of(st.integers(0, head), st.integers(0, len(payload) - 1)))
        payload[i] = data.draw(st.integers(0, 255))
    payload = bytes(payload)
    plain = _plain_decode(payload)
    try:
        ours = decode(payload, ObsBatch)
    except MessageError:
        ours = None
    assert (ours is None) == (plain is None)
    if ours is not None:
        assert ours == plain
