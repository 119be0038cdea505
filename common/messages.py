"""Wire messages of the vlnav bus: typed dataclasses, msgpack on the wire, strict validation.

Every payload is a msgpack map ``{"v": SCHEMA_VERSION, "msg": <kind>, ...fields}``
(the envelope's kind is spelled ``msg`` because an embedding batch has a field named ``kind``). numpy arrays travel as
maps ``{"dtype": "<name>", "shape": [..], "data": <bin>}`` in C order, little-endian. ``encode`` packs arrays
straight from their buffers; ``decode`` views the received bytes with ``np.frombuffer`` (read-only arrays). Array
data of :data:`BIG_BIN` bytes or more (camera frames) is copied once on the way out and not at all on the way
in (:func:`_pack`, :func:`_unpack`): the bytes on the wire are exactly msgpack's, only the copies go.

Every decoder validates types, dtypes, shapes and sizes and raises :class:`MessageError` (and nothing else)
with a message that says what was wrong. Unknown extra fields are ignored so that newer peers can add some.
docs/protocol.md is the language-neutral description of the same rules.

The codec (array maps, field checks, msgpack without copies) is in vlnav.common.messages_codec; this module
holds the envelope, the message classes and decoding, and is where every caller imports all of them from.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar, overload

import numpy as np

from vlnav.common.messages_codec import (
    _UNPACK_ERRORS,
    ALLOWED_DTYPES,
    BIG_BIN,
    MAX_DIM,
    MessageError,
    _Arr,
    _check_field,
    _is_int,
    _pack,
    _unpack,
    _unpack_reason,
    pack_array,
    unpack_array,
)
from vlnav.common.vocab import OUTCOMES

__all__ = [
    "ALLOWED_DTYPES",
    "BIG_BIN",
    "FLOATS",
    "INT_IDS",
    "KINDS",
    "MAX_DIM",
    "MAX_ROWS",
    "MAX_SEQ",
    "SCHEMA_VERSION",
    "ActBatch",
    "EmbBatch",
    "EpisodeEvent",
    "Message",
    "MessageError",
    "ObsBatch",
    "PolicyUpdate",
    "check_key",
    "decode",
    "fields_of",
    "now_ns",
    "pack_array",
    "unpack_array",
]

SCHEMA_VERSION = 1
MAX_ROWS = 4096
"""Most rows (envs) one batch may carry; bounds what a malformed header can make a decoder allocate."""

MAX_SEQ = (1 << 63) - 1
"""Largest batch ``seq``: what an int64 holds (readers keep seqs in int64 arrays; msgpack carries up to 2**64-1,
and a larger seq would overflow them, so the decoder refuses it)."""


def now_ns() -> int:
    return time.time_ns()


class Message:
    """Base of every wire message: encode to msgpack bytes, decode with validation."""

    KIND: ClassVar[str]
    SPEC: ClassVar[dict[str, Any]]

    def encode(self) -> bytes:
        body: dict[str, Any] = {"v": SCHEMA_VERSION, "msg": self.KIND}
        for name, spec in self.SPEC.items():
            value = getattr(self, name)
            body[name] = pack_array(value) if isinstance(spec, _Arr) and value is not None else value
        return _pack(body)

    @classmethod
    def from_body(cls, body: dict[str, Any]) -> Message:
        values = {name: _check_field(cls.KIND, name, spec, body.get(name)) for name, spec in cls.SPEC.items()}
        msg = cls(**values)
        msg.validate()
        return msg

    def validate(self) -> None:
        """Cross-field checks; raise MessageError. Also called by the constructors of senders' tests."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for name, spec in self.SPEC.items():
            a, b = getattr(self, name), getattr(other, name)
            if isinstance(spec, _Arr):
                if (a is None) != (b is None):
                    return False
                if a is not None and (
                    a.dtype != b.dtype or a.shape != b.shape or not np.array_equal(a, b, equal_nan=True)
                ):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


def _check_rows(msg: ObsBatch | EmbBatch | ActBatch) -> None:
    """What every batch keeps (docs/protocol.md): 1..MAX_ROWS rows, one per env id, in each of its arrays and
    lists (all of a batch's are per row), distinct, non-negative env ids and a seq an int64 holds."""
    kind, env_ids = msg.KIND, msg.env_ids
    if not 0 <= msg.seq <= MAX_SEQ:
        raise MessageError(f"{kind}.seq: must be in 0..{MAX_SEQ} (2**63-1), got {msg.seq}")
    n = len(env_ids)
    if not 0 < n <= MAX_ROWS:
        raise MessageError(f"{kind}: batch must have 1..{MAX_ROWS} rows, got {n}")
    for name, spec in msg.SPEC.items():
        a = getattr(msg, name)
        if (isinstance(spec, _Arr) or spec == "str_list") and a is not None and len(a) != n:
            raise MessageError(f"{kind}.{name}: {len(a)} rows, expected {n} (one per env_id)")
    if len(np.unique(env_ids)) != len(env_ids):
        raise MessageError(f"{kind}.env_ids: duplicate env ids {env_ids.tolist()[:16]}")
    if (env_ids < 0).any():
        raise MessageError(f"{kind}.env_ids: negative env id")


def _finite(kind: str, name: str, a: np.ndarray) -> None:
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise MessageError(f"{kind}.{name}: contains NaN or infinity")


# --- the messages --------------------------------------------------------------------------------

INT_IDS = ("int32", "int64")
FLOATS = ("float16", "float32", "float64")


# Fields every batch of one worker step starts with, and the per-row ids of obs and emb batches (wire order).
_BATCH_HEAD: dict[str, Any] = {"run": "str", "worker": "str", "seq": "int"}
_ROW_IDS: dict[str, Any] = {
    "env_ids": _Arr(INT_IDS, 1),
    "episodes": _Arr(INT_IDS, 1),
    "episode_steps": _Arr(INT_IDS, 1),
}


def _carried(msg: Message, *specs: dict[str, Any]) -> dict[str, Any]:
    """What an answer copies from the batch it answers: the fields named by ``specs``."""
    return {name: getattr(msg, name) for spec in specs for name in spec}


@dataclass(eq=False)
class ObsBatch(Message):
    """One step of N envs of one sim worker: what the robot sees, plus privileged state for the expert."""

    run: str
    worker: str
    seq: int
    """Per-worker batch counter; an action batch answers exactly one (worker, seq)."""
    driver: str
    """Actor that must answer (expert, student, ...)."""
    profile: str
    env_ids: np.ndarray
    episodes: np.ndarray
    """Global episode index of each row: with the run's seed it fixes start pose and target."""
    episode_steps: np.ndarray
    targets: np.ndarray
    state: np.ndarray
    instructions: list[str]
    images: np.ndarray | None = None
    t_ns: int = field(default_factory=now_ns)

    KIND: ClassVar[str] = "obs"
    SPEC: ClassVar[dict[str, Any]] = {
        **_BATCH_HEAD,
        "driver": "str",
        "profile": "str",
        **_ROW_IDS,
        "targets": _Arr(("int8", "int32", "int64"), 1),
        "state": _Arr(("float32", "float64"), 2),
        "instructions": "str_list",
        "images": _Arr(("uint8",), 4, optional=True),
        "t_ns": "int",
    }

    @classmethod
    def from_observation(
        cls,
        obs: Any,
        run: str,
        worker: str,
        seq: int,
        driver: str,
        profile: str,
        episodes: np.ndarray,
        env_ids: np.ndarray | None = None,
    ) -> ObsBatch:
        """The batch a sim worker publishes for ``obs``, a ``common.env.Observation`` (``env_ids`` default:
        the observation's own)."""
        return cls(
            run=run,
            worker=worker,
            seq=seq,
            driver=driver,
            profile=profile,
            env_ids=obs.env_ids if env_ids is None else env_ids,
            episodes=episodes,
            episode_steps=obs.episode_steps.astype(np.int32),
            targets=obs.targets,
            state=obs.state,
            instructions=list(obs.instructions),
            images=obs.images,
        )

    def validate(self) -> None:
        _check_rows(self)
        _finite(self.KIND, "state", self.state)
        if self.images is not None and self.images.shape[3] != 3:
            raise MessageError(f"obs.images: expected [N,H,W,3] RGB, got shape {list(self.images.shape)}")
        if self.images is not None and not (8 <= self.images.shape[1] <= 2048 and 8 <= self.images.shape[2] <= 2048):
            raise MessageError(f"obs.images: image size {self.images.shape[1:3]} outside 8..2048")
        if any(len(s) > 1024 for s in self.instructions):
            raise MessageError("obs.instructions: an instruction is longer than 1024 characters")


@dataclass(eq=False)
class EmbBatch(Message):
    """Joint embeddings of one observation batch, same ids, from one encoder replica."""

    run: str
    worker: str
    seq: int
    encoder: str
    """Id of the replica that encoded it (exactly one per batch)."""
    model: str
    kind: str
    """joint | image | text: what the embedding is made of."""
    env_ids: np.ndarray
    episodes: np.ndarray
    episode_steps: np.ndarray
    emb: np.ndarray
    t_obs_ns: int
    """When the observation batch was published; latency accounting."""
    queue_ms: float = 0.0
    t_ns: int = field(default_factory=now_ns)

    KIND: ClassVar[str] = "emb"
    SPEC: ClassVar[dict[str, Any]] = {
        **_BATCH_HEAD,
        "encoder": "str",
        "model": "str",
        "kind": "str",
        **_ROW_IDS,
        "emb": _Arr(FLOATS, 2),
        "t_obs_ns": "int",
        "queue_ms": "float",
        "t_ns": "int",
    }

    @classmethod
    def answering(
        cls, obs: ObsBatch, emb: np.ndarray, *, encoder: str, model: str, kind: str, queue_ms: float = 0.0
    ) -> EmbBatch:
        """The embeddings ``emb`` of ``obs`` from replica ``encoder``: the batch's run, worker, seq and row ids,
        and its publication time as ``t_obs_ns``."""
        head = _carried(obs, _BATCH_HEAD, _ROW_IDS)
        return cls(**head, encoder=encoder, model=model, kind=kind, emb=emb, t_obs_ns=obs.t_ns, queue_ms=queue_ms)

    def validate(self) -> None:
        _check_rows(self)
        _finite(self.KIND, "emb", self.emb)
        if self.kind not in ("joint", "image", "text"):
            raise MessageError(f"emb.kind: expected joint|image|text, got {self.kind!r}")
        if not 0 < self.emb.shape[1] <= 65536:
            raise MessageError(f"emb.emb: embedding size {self.emb.shape[1]} outside 1..65536")


@dataclass(eq=False)
class ActBatch(Message):
    """An actor's answer to one observation (or embedding) batch: one wheel command pair per env."""

    run: str
    worker: str
    seq: int
    actor: str
    env_ids: np.ndarray
    actions: np.ndarray
    """float32 [N, 2], left and right wheel in [-1, 1]."""
    policy_version: int = 0
    t_ns: int = field(default_factory=now_ns)

    KIND: ClassVar[str] = "act"
    SPEC: ClassVar[dict[str, Any]] = {
        **_BATCH_HEAD,
        "actor": "str",
        "env_ids": _Arr(INT_IDS, 1),
        "actions": _Arr(("float32", "float64"), 2),
        "policy_version": "int",
        "t_ns": "int",
    }

    @classmethod
    def answering(cls, msg: ObsBatch | EmbBatch, actor: str, actions: np.ndarray, policy_version: int = 0) -> ActBatch:
        """Actor ``actor``'s answer to ``msg``: the batch's run, worker, seq and env ids, one action row each."""
        head = _carried(msg, _BATCH_HEAD)
        return cls(**head, actor=actor, env_ids=msg.env_ids, actions=actions, policy_version=policy_version)

    def validate(self) -> None:
        _check_rows(self)
        if self.actions.shape[1] != 2:
            raise MessageError(f"act.actions: expected [N, 2] wheel commands, got shape {list(self.actions.shape)}")
        _finite(self.KIND, "actions", self.actions)


@dataclass(eq=False)
class EpisodeEvent(Message):
    """Start or end of one episode in one env; an end carries the outcome and the episode's statistics."""

    run: str
    worker: str
    event: str
    """start | end"""
    episode: int
    seed: int
    env_id: int
    target: int
    target_name: str
    start_pose: list[float]
    driver: str
    profile: str
    outcome: str | None = None
    steps: int = 0
    """Policy steps, one per step (the authors' code counted three)."""
    ret: float = 0.0
    path_length: float = 0.0
    straight_line: float = 0.0
    final_distance: float = 0.0
    t_ns: int = field(default_factory=now_ns)
    instruction_update: str | None = None
    """When the episode's instruction was decided (the worker's task field, overrides included): "episode",
    "step" or a step count as text; None from senders that do not say."""

    KIND: ClassVar[str] = "episode"
    SPEC: ClassVar[dict[str, Any]] = {
        "run": "str",
        "worker": "str",
        "event": "str",
        "episode": "int",
        "seed": "int",
        "env_id": "int",
        "target": "int",
        "target_name": "str",
        "start_pose": "float_list",
        "driver": "str",
        "profile": "str",
        "outcome": "str?",
        "steps": "int",
        "ret": "float",
        "path_length": "float",
        "straight_line": "float",
        "final_distance": "float",
        "t_ns": "int",
        "instruction_update": "str?",
    }

    def validate(self) -> None:
        if self.event not in ("start", "end"):
            raise MessageError(f"episode.event: expected start|end, got {self.event!r}")
        if self.event == "end" and self.outcome not in OUTCOMES:
            raise MessageError(f"episode.outcome: an end event needs one of {OUTCOMES}, got {self.outcome!r}")
        if len(self.start_pose) != 3:
            raise MessageError(f"episode.start_pose: expected [x, y, yaw], got {self.start_pose!r}")
        if self.steps < 0 or self.episode < 0:
            raise MessageError("episode: steps and episode must be >= 0")
        update = self.instruction_update
        if update is not None and update not in ("episode", "step") and not (update.isdigit() and int(update) > 0):
            raise MessageError(f"episode.instruction_update: expected episode|step|K (K >= 1), got {update!r}")
        for name in ("ret", "path_length", "straight_line", "final_distance"):
            if not math.isfinite(getattr(self, name)):
                raise MessageError(f"episode.{name}: not finite")

    @classmethod
    def from_summary(
        cls,
        run: str,
        worker: str,
        event: str,
        summary: dict[str, Any],
        driver: str,
        profile: str,
        instruction_update: str | int | None = None,
    ) -> EpisodeEvent:
        """The start or end event of an episode from its env's ``episode_summary`` (common/env.py): a start
        carries the start and the straight-line distance, an end the outcome and the statistics too."""
        end = event == "end"
        return cls(
            run=run,
            worker=worker,
            event=event,
            episode=summary["episode"],
            seed=summary["seed"],
            env_id=summary["env_id"],
            target=summary["target"],
            target_name=summary["target_name"],
            start_pose=summary["start_pose"],
            driver=driver,
            profile=profile,
            outcome=summary["outcome"] if end else None,
            steps=summary["steps"] if end else 0,
            ret=summary["return"] if end else 0.0,
            path_length=summary["path_length"] if end else 0.0,
            straight_line=summary["straight_line"],
            final_distance=summary["final_distance"] if end else summary["straight_line"],
            instruction_update=None if instruction_update is None else str(instruction_update),
        )

    def to_record(self) -> dict[str, Any]:
        """The evaluator's episode record (services/evaluator/metrics.py)."""
        return {
            "episode": self.episode,
            "seed": self.seed,
            "env_id": self.env_id,
            "worker": self.worker,
            "target": self.target,
            "target_name": self.target_name,
            "start_pose": list(self.start_pose),
            "outcome": self.outcome,
            "steps": self.steps,
            "return": self.ret,
            "path_length": self.path_length,
            "straight_line": self.straight_line,
            "final_distance": self.final_distance,
            "driver": self.driver,
        }


@dataclass(eq=False)
class PolicyUpdate(Message):
    """A new student policy: safetensors weights and the checkpoint's JSON config."""

    run: str
    version: int
    meta: dict[str, Any]
    weights: bytes
    t_ns: int = field(default_factory=now_ns)

    KIND: ClassVar[str] = "policy"
    SPEC: ClassVar[dict[str, Any]] = {"run": "str", "version": "int", "meta": "dict", "weights": "bytes", "t_ns": "int"}

    def validate(self) -> None:
        if self.version < 0:
            raise MessageError(f"policy.version: must be >= 0, got {self.version}")
        if not self.weights:
            raise MessageError("policy.weights: empty")


KINDS: dict[str, type[Message]] = {cls.KIND: cls for cls in (ObsBatch, EmbBatch, ActBatch, EpisodeEvent, PolicyUpdate)}


_M = TypeVar("_M", bound=Message)


# The overloads let a caller that names the kind it expects use the fields of that kind: decode(p, expect=ObsBatch)
# is an ObsBatch (_decode refuses any other kind), not a bare Message.
@overload
def decode(payload: bytes | bytearray | memoryview, expect: type[_M], key: str | None = None) -> _M: ...
@overload
def decode(payload: bytes | bytearray | memoryview, expect: None = None, key: str | None = None) -> Message: ...
def decode(
    payload: bytes | bytearray | memoryview, expect: type[Message] | None = None, key: str | None = None
) -> Message:
    """Decode and validate one payload; ``expect`` restricts the kind; with ``key`` the payload must agree
    with the key it came on (:func:`check_key`). Raises only MessageError."""
    msg = _decode(payload, expect)
    if key is not None:
        check_key(msg, key)
    return msg


def check_key(msg: Message, key: str) -> None:
    """Raise MessageError unless the payload's run, worker and actor are those its key names: a payload must
    not claim to be something its key is not (an `act` on `act/expert/sim0` saying `actor: "student"`, an `obs`
    on `obs/sim0/...` saying `worker: "sim9"`)."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != "vlnav":
        raise MessageError(f"{msg.KIND}: not a vlnav key: {key!r}")
    run, topic, rest = parts[1], parts[2], parts[3:]
    claims: dict[str, str] = {"run": run}
    expected_topic = {"obs": "obs", "emb": "emb", "act": "act", "episode": "episode", "policy": "policy"}[msg.KIND]
    if topic != expected_topic:
        raise MessageError(f"{msg.KIND}: a {msg.KIND!r} message on a {topic!r} key ({key})")
    if msg.KIND in ("obs", "emb", "episode") and rest:
        claims["worker"] = rest[0]
    elif msg.KIND == "act" and len(rest) >= 2:
        claims["actor"], claims["worker"] = rest[0], rest[1]
    for name, from_key in claims.items():
        value = getattr(msg, name)
        if "*" not in from_key and value != from_key:
            raise MessageError(f"{msg.KIND}.{name}: the payload says {value!r}, its key {key} says {from_key!r}")


def _decode(payload: bytes | bytearray | memoryview, expect: type[Message] | None = None) -> Message:
    try:
        body = _unpack(bytes(payload))
    except _UNPACK_ERRORS as exc:
        raise MessageError(f"not msgpack: {_unpack_reason(exc)}") from None
    if not isinstance(body, dict):
        raise MessageError(f"top level must be a map, got {type(body).__name__}")
    version = body.get("v")
    if not _is_int(version):
        # True == 1 and 1.0 == 1 in Python: without this a bool or float version would pass as 1.
        raise MessageError(f"v: the schema version must be an integer, got {version!r} ({type(version).__name__})")
    if version != SCHEMA_VERSION:
        raise MessageError(f"schema version {version!r} not supported (this build speaks {SCHEMA_VERSION})")
    kind = body.get("msg")
    cls = KINDS.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise MessageError(f"unknown kind {kind!r}; known: {sorted(KINDS)}")
    if expect is not None and cls is not expect:
        raise MessageError(f"expected a {expect.KIND!r} message, got {kind!r}")
    try:
        return cls.from_body(body)
    except MessageError:
        raise
    except (TypeError, ValueError) as exc:  # numpy reshape/frombuffer corner cases become protocol errors
        raise MessageError(f"{kind}: {exc}") from None


def fields_of(cls: type[Message]) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
