"""The compact /bus/... channels: one bus payload per MCAP message, wrapped in a tiny protobuf.

Bus payloads are msgpack, which Foxglove cannot decode ("Unsupported encoding msgpack"). Wrapping them in a
protobuf message whose schema (a FileDescriptorSet, built here in code) travels in the file keeps every
channel decodable by Foxglove and by ``mcap-protobuf-support``, while the dataset reader, replay and
re-encoding get the exact bytes that were published back from the ``payload`` field.

    message vlnav.BusMessage { string key = 1; bytes payload = 2; int64 recv_ns = 3; }
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

SCHEMA_NAME = "vlnav.BusMessage"
BUS_PREFIX = "/bus/"


@lru_cache(maxsize=1)
def file_descriptor_set() -> bytes:
    """Serialized google.protobuf.FileDescriptorSet that defines vlnav.BusMessage."""
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet()
    f = fds.file.add()
    f.name = "vlnav/bus_message.proto"
    f.package = "vlnav"
    f.syntax = "proto3"
    m = f.message_type.add()
    m.name = "BusMessage"
    T = descriptor_pb2.FieldDescriptorProto
    for number, (name, ftype) in enumerate(
        (("key", T.TYPE_STRING), ("payload", T.TYPE_BYTES), ("recv_ns", T.TYPE_INT64)), start=1
    ):
        fld = m.field.add()
        fld.name, fld.number, fld.type, fld.label = name, number, ftype, T.LABEL_OPTIONAL
    return fds.SerializeToString()


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def encode(key: str, payload: bytes, recv_ns: int) -> bytes:
    """Protobuf wire bytes of BusMessage, written by hand: the payload (up to megabytes of images) is copied
    once, where building a google.protobuf message would copy it twice more."""
    kb = key.encode()
    return b"".join(
        (
            b"\x0a",
            _varint(len(kb)),
            kb,
            b"\x12",
            _varint(len(payload)),
            payload,
            b"\x18",
            _varint(recv_ns & 0xFFFFFFFFFFFFFFFF),
        )
    )


@lru_cache(maxsize=1)
def message_class() -> Any:
    """The google.protobuf class of vlnav.BusMessage, built from :func:`file_descriptor_set`."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set())
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(SCHEMA_NAME))


def decode(data: bytes) -> tuple[str, bytes, int]:
    """(key, payload, recv_ns) of one BusMessage; google.protobuf.message.DecodeError on bad bytes."""
    msg = message_class().FromString(data)
    return msg.key, msg.payload, msg.recv_ns


def bus_topic(key: str) -> str:
    """MCAP topic of a bus key: vlnav/<run>/obs/<worker>/<route> -> /bus/obs/<worker> (the route, which
    encoder replica was asked to encode, changes on failover and stays in the message's key field)."""
    parts = key.split("/")
    kind = parts[2] if len(parts) > 2 else "other"
    rest = parts[3:]
    if kind == "obs":
        rest = rest[:1]
    return BUS_PREFIX + "/".join([kind, *rest])
