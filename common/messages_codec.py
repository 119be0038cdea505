"""The wire codec under vlnav.common.messages: numpy arrays as ``{dtype, shape, data}`` maps, the checks of one
field against its spec, and msgpack with big array data copied once on the way out and not at all on the way
in. Imported through :mod:`vlnav.common.messages`, the messages' public face (docs/protocol.md).
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from vlnav.common.errors import UserError

MAX_DIM = 1 << 31
"""Largest size of one array dimension (zenoh's own default limit drops any message over 1 GiB)."""

ALLOWED_DTYPES = {"uint8", "int8", "int32", "int64", "float16", "float32", "float64", "bool"}

BIG_BIN = 1 << 16
"""Array data from this size on is a msgpack bin32, packed and read in place (see :func:`_pack`)."""


class MessageError(UserError):
    """A payload that is not a valid vlnav message; the text says which field and why (a ValueError too)."""


# --- array codec ---------------------------------------------------------------------------------


def pack_array(a: np.ndarray) -> dict[str, Any]:
    a = np.asarray(a)
    if a.dtype.name not in ALLOWED_DTYPES:
        raise MessageError(f"dtype {a.dtype.name!r} cannot travel; allowed: {sorted(ALLOWED_DTYPES)}")
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    a = np.ascontiguousarray(a)
    # A flat byte view, no copy (memoryview.cast refuses shapes with a zero in them).
    data = memoryview(a.reshape(-1).view(np.uint8))  # type: ignore[arg-type]
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": data}


def unpack_array(obj: Any, name: str) -> np.ndarray:
    if not isinstance(obj, dict):
        raise MessageError(f"{name}: expected an array map {{dtype, shape, data}}, got {type(obj).__name__}")
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise MessageError(f"{name}: dtype must be one of {sorted(ALLOWED_DTYPES)}, got {dtype!r}")
    if not isinstance(shape, list) or not all(_is_int(s) and s >= 0 for s in shape) or len(shape) > 8:
        raise MessageError(f"{name}: shape must be a list of at most 8 non-negative ints, got {shape!r}")
    if any(s > MAX_DIM for s in shape):
        raise MessageError(f"{name}: shape {shape} has a dimension over {MAX_DIM} (2**31), the most one may hold")
    if not isinstance(data, (bytes, memoryview)):  # memoryview: a view into the payload, from _unpack
        raise MessageError(f"{name}: data must be binary, got {type(data).__name__}")
    dt = np.dtype(dtype).newbyteorder("<") if np.dtype(dtype).itemsize > 1 else np.dtype(dtype)
    expected = math.prod(shape) * dt.itemsize
    if len(data) != expected:
        raise MessageError(f"{name}: {len(data)} data bytes for shape {shape} of {dtype} (expected {expected})")
    arr = np.frombuffer(data, dtype=dt).reshape(shape)
    if dtype == "bool" and arr.size and not np.isin(arr.view(np.uint8), (0, 1)).all():
        raise MessageError(f"{name}: bool array holds bytes other than 0 and 1")
    return arr


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


# --- field specs ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Arr:
    dtypes: tuple[str, ...]
    ndim: int
    optional: bool = False


_SCALARS = {
    "str": (str,),
    "int": (int,),
    "float": (float, int),
    "bool": (bool,),
    "bytes": (bytes,),
    "dict": (dict,),
    "str_list": (list,),
    "float_list": (list,),
}


def _check_field(cls_kind: str, name: str, spec: Any, value: Any) -> Any:
    where = f"{cls_kind}.{name}"
    if isinstance(spec, _Arr):
        if value is None and spec.optional:
            return None
        arr = unpack_array(value, where)
        if arr.dtype.name not in spec.dtypes:
            raise MessageError(f"{where}: dtype must be one of {list(spec.dtypes)}, got {arr.dtype.name}")
        if arr.ndim != spec.ndim:
            raise MessageError(f"{where}: expected {spec.ndim} dimensions, got shape {list(arr.shape)}")
        return arr
    optional = spec.endswith("?")
    base = spec.rstrip("?")
    if value is None:
        if optional:
            return None
        raise MessageError(f"{where}: missing")
    if base == "int" and not _is_int(value):
        raise MessageError(f"{where}: expected an integer, got {value!r}"[:200])
    if base == "float":
        if isinstance(value, bool) or not isinstance(value, (float, int)):
            raise MessageError(f"{where}: expected a number, got {value!r}"[:200])
        return float(value)
    if not isinstance(value, _SCALARS[base]):
        raise MessageError(f"{where}: expected {base}, got {type(value).__name__}")
    if base == "str_list" and not all(isinstance(s, str) for s in typing.cast(list[Any], value)):
        raise MessageError(f"{where}: expected a list of strings")
    if base == "float_list":
        items = typing.cast(list[Any], value)
        if not all(isinstance(s, (int, float)) and not isinstance(s, bool) for s in items):
            raise MessageError(f"{where}: expected a list of numbers")
        return [float(s) for s in items]
    return value


_UNPACK_ERRORS = (ValueError, TypeError, OverflowError, msgpack.exceptions.UnpackException)

_SILENT_UNPACK_ERRORS = {
    msgpack.exceptions.StackError: "nested deeper than msgpack's limit",
    msgpack.exceptions.FormatError: "a byte that starts no msgpack value",
}
"""msgpack errors that carry no message of their own, and what they mean."""


def _unpack_reason(exc: BaseException) -> str:
    """Why a payload did not unpack, never empty (a log line must say something)."""
    for kind, reason in _SILENT_UNPACK_ERRORS.items():
        if isinstance(exc, kind):
            return reason
    return str(exc) or type(exc).__name__


# --- big arrays without copies -------------------------------------------------------------------------
#
# msgpack.packb copies a 3 MB batch of frames into its buffer and then into the bytes it returns, and unpackb
# copies the frames out of the payload again. On the encoder's decoder thread that copy holds the GIL and
# stalls the model thread (whose every torch op retakes the GIL): the model call of 32 tiny-model images went
# from 8 to 13 ms with a thread decoding obs batches beside it. So big array data is written as a bin32
# straight after the header msgpack makes for the rest, and read by cutting it out of the payload before
# unpacking the (small) rest, then viewing it in place.

_DATA_BIN32 = b"\xa4data\xc6"
"""The "data" key of an array map followed by a bin32 header (what msgpack writes for data >= 64 KiB)."""
_IN_PLACE_EXT = 127
"""msgpack ext type of the stand-in for a cut-out bin in the rest (the protocol itself never uses ext types)."""


def _pack(body: dict[str, Any]) -> bytes:
    """``msgpack.packb(body, use_bin_type=True)``, byte for byte, with big array data copied only once."""
    if not any(_is_big_array(v) for v in body.values()):
        return msgpack.packb(body, use_bin_type=True)
    n = len(body)
    parts: list[Any] = [bytes([0x80 | n]) if n < 16 else b"\xde" + n.to_bytes(2, "big")]
    for name, value in body.items():
        parts.append(msgpack.packb(name))
        if _is_big_array(value):
            data = value["data"]
            # The map as packb writes it with an empty bin (c4 00) for data, less that bin: then bin32 + bytes.
            parts.append(msgpack.packb({**value, "data": b""}, use_bin_type=True)[:-2])
            parts += [b"\xc6" + data.nbytes.to_bytes(4, "big"), data]
        else:
            parts.append(msgpack.packb(value, use_bin_type=True))
    return b"".join(parts)


def _is_big_array(value: Any) -> bool:
    if not isinstance(value, dict) or list(value) != ["dtype", "shape", "data"]:
        return False
    data = value["data"]
    return isinstance(data, memoryview) and BIG_BIN <= data.nbytes < 1 << 32


def _unpack(payload: bytes) -> Any:
    """``msgpack.unpackb(payload)`` with array data of bin32 size as memoryviews into ``payload``.

    The bins are found by their "data" key and length, skipping each found bin's bytes (frames are never
    searched). Each is replaced by a stand-in ext value, the rest is unpacked, and every stand-in must then
    sit as the "data" of a top-level array map; anything else (a lookalike inside other bytes, a stand-in
    already in the payload) falls back to unpacking the whole payload, so the result is always unpackb's.
    Valid UTF-8 text cannot hold a lookalike: after the c6 byte it has a continuation byte, making a length
    of 2 GiB or more, which no payload reaches."""
    regions = _big_bins(payload) if len(payload) > BIG_BIN else []
    if regions:
        pieces, pos = [], 0
        for k, (header, end) in enumerate(regions):
            pieces += [payload[pos:header], msgpack.ExtType(_IN_PLACE_EXT, k.to_bytes(4, "big"))]
            pos = end
        pieces.append(payload[pos:])
        rest = b"".join(p if isinstance(p, bytes) else msgpack.packb(p) for p in pieces)
        try:
            body = msgpack.unpackb(rest, raw=False, strict_map_key=True, use_list=True)
        except _UNPACK_ERRORS:
            body = None
        if isinstance(body, dict) and _put_back(body, payload, regions):
            return body
    return msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)


def _big_bins(payload: bytes) -> list[tuple[int, int]]:
    """(start of the bin32 header, end of its bytes) of each big array's data, in payload order."""
    found, pos, size = [], 0, len(payload)
    while (i := payload.find(_DATA_BIN32, pos)) >= 0:
        header = i + len(_DATA_BIN32) - 1
        n = int.from_bytes(payload[header + 1 : header + 5], "big")
        end = header + 5 + n
        if n >= BIG_BIN and end <= size:
            found.append((header, end))
            pos = end
        else:
            pos = i + 1
    return found


def _put_back(body: dict[str, Any], payload: bytes, regions: list[tuple[int, int]]) -> bool:
    """Replace each stand-in by a view of its bin; False unless every stand-in is exactly where one belongs."""
    view = memoryview(payload)
    placed = 0
    for value in body.values():
        data = value.get("data") if isinstance(value, dict) else None
        if isinstance(data, msgpack.ExtType) and data.code == _IN_PLACE_EXT:
            k = int.from_bytes(data.data, "big")
            if k != placed or k >= len(regions):  # out of order, or one more than was cut out
                return False
            header, end = regions[k]
            value["data"] = view[header + 5 : end]
            placed += 1
    return placed == len(regions)
