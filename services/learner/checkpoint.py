"""BC policy checkpoints: a directory with ``model.safetensors`` and ``config.json``, saved atomically.

Layout::

    <checkpoint>/model.safetensors   weights and standardiser buffers (BCPolicy state_dict)
    <checkpoint>/config.json         format version, architecture, encoder id, embedding size and kind,
                                     task profile, prompt style, instruction rule, creation time, vlnav
                                     version, training data summary, policy version

The task facts (profile, prompt style, instruction rule) are what the training data showed
(services/learner/facts.py), so `vlnav evaluate` and `vlnav student` can take them from here.

Atomic replacement. A checkpoint is written complete into a hidden temporary directory next to its
destination (``.<name>.tmp-<random>``), every file and the directory are fsynced, and only then does it
take the destination name. When a checkpoint already exists there, the two directories are swapped in
one step with Linux ``renameat2(RENAME_EXCHANGE)`` and the old one (now under the temporary name) is
deleted: a reader sees either the old or the new checkpoint, never a partial one, and a crash at any
point leaves one of the two complete at the destination. Where the exchange is not available (other
systems, some file systems) the old directory is renamed aside (``.<name>.old-<random>``) and the new
one renamed into place; a crash between those two renames leaves no checkpoint at the destination but
the previous one intact aside, and ``load_checkpoint`` then names it in its error. Versioned
sub-directories with a pointer file would have avoided that window too, but would make a checkpoint
something other than a plain directory with two files that a person can copy or inspect.

Policy updates on the bus use ``policy_to_bytes``: one safetensors blob whose header metadata carries
the same config JSON (key ``vlnav_config``), so any safetensors reader can open it.
"""

from __future__ import annotations

import ctypes
import errno
import json
import logging
import os
import shutil
import struct
import sys
import uuid
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeGuard

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from vlnav.common.errors import UserError
from vlnav.common.vocab import EMBEDDING_KINDS
from vlnav.services.learner.facts import check_instruction_update, upgrade_checkpoint_config
from vlnav.services.learner.model import MAX_CONTEXT, BCPolicy

if TYPE_CHECKING:
    from vlnav.common.messages import PolicyUpdate

logger = logging.getLogger(__name__)

FORMAT_NAME = "vlnav.bc_policy"
FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
BYTES_METADATA_KEY = "vlnav_config"

# Fields the caller supplies in ``meta`` (name -> type); the architecture fields come from the model.
META_FIELDS: dict[str, type] = {
    "model": str,
    "embedding_kind": str,
    "profile": str,
    "prompt_style": str,
    "vlnav_version": str,
    "training_data": dict,
    "policy_version": int,
}
# Optional caller fields: created_utc defaults to now; extra is free-form JSON for what has no field yet.
OPTIONAL_META_FIELDS: dict[str, type] = {"created_utc": str, "extra": dict}
# Optional and absent from checkpoints written before it was recorded: 'episode', 'step' or an int K.
INSTRUCTION_UPDATE = "instruction_update"
ARCHITECTURE_FIELDS = ("embedding_dim", "hidden_sizes", "output_dim", "standardize", "context")
_FORMAT_FIELDS = ("format", "format_version")


class CheckpointError(UserError):
    """A checkpoint (directory or bytes) is missing, incomplete, corrupt or inconsistent (a ValueError too)."""


class CheckpointMismatchError(CheckpointError):
    """A checkpoint was trained for another encoder or embedding size than the stream it would act on."""


# --- public API ----------------------------------------------------------------------------------


def save_checkpoint(
    path: Path, model: BCPolicy, meta: dict[str, Any], extra_files: dict[str, bytes] | None = None
) -> Path:
    """Write ``model`` and ``meta`` as a checkpoint directory at ``path``, atomically; returns ``path``.

    ``meta`` must hold the fields of ``META_FIELDS`` (and may hold those of ``OPTIONAL_META_FIELDS``,
    or the architecture fields if they agree with the model, as in a dict from ``load_checkpoint``).
    An existing checkpoint at ``path`` is replaced; any other existing file or non-empty directory there
    is refused. ``extra_files`` (plain names -> contents, e.g. the loss curves) are written into the
    checkpoint directory in the same atomic step; readers ignore them.

    Raises:
        CheckpointError: invalid ``meta``, or ``path`` holds something that is not a checkpoint.
        OSError: the file system failed (the previous checkpoint, if any, is left in place).
    """
    path = Path(path)
    config = _build_config(model, meta)
    weights = _encode_weights(model)
    config_bytes = _dump_json(config, indent=2).encode() + b"\n"
    _refuse_non_checkpoint(path)

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:12]}"
    tmp.mkdir()
    try:
        _write_file(tmp / WEIGHTS_FILE, weights)
        _write_file(tmp / CONFIG_FILE, config_bytes)
        for name, data in (extra_files or {}).items():
            if Path(name).name != name or name in (WEIGHTS_FILE, CONFIG_FILE) or name.startswith("."):
                raise CheckpointError(f"extra file name must be a plain new file name, got {name!r}")
            _write_file(tmp / name, data)
        _fsync_dir(tmp)
        _move_into_place(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_dir(path.parent)
    logger.info("saved checkpoint %s (policy version %d)", path, config["policy_version"])
    return path


def check_destination(path: Path) -> None:
    """Refuse, before any training, a destination that ``save_checkpoint`` would refuse at the end.

    Raises:
        CheckpointError: ``path`` is a file or a non-empty directory that is not a checkpoint.
    """
    _refuse_non_checkpoint(Path(path))


def load_checkpoint(path: Path) -> tuple[BCPolicy, dict[str, Any]]:
    """Load a checkpoint directory: the policy (CPU, eval mode) and its full config dict.

    Raises:
        CheckpointError: the path or a file is missing, the JSON or safetensors is corrupt, or the
            weights do not match the architecture in the config.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist{_interrupted_save_hint(path)}")
    if not path.is_dir():
        raise CheckpointError(f"checkpoint {path} is not a directory (pass the directory holding {CONFIG_FILE})")
    config_path = path / CONFIG_FILE
    weights_path = path / WEIGHTS_FILE
    for p in (config_path, weights_path):
        if not p.is_file():
            raise CheckpointError(f"checkpoint {path} is incomplete: {p.name} is missing")
    try:
        config = json.loads(config_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{config_path} is not valid JSON: {exc}") from None
    config = _validate_config(_upgraded(config), source=str(config_path))
    model = _build_model(config, weights_path.read_bytes(), source=str(weights_path))
    return model, config


def check_compatible(meta: dict[str, Any], model: str, dim: int, embedding_kind: str | None = None) -> None:
    """Refuse a checkpoint whose encoder, embedding size (or kind, when given) differ from the stream's.

    Raises:
        CheckpointMismatchError: naming the checkpoint's and the stream's values.
    """
    problems = []
    if meta.get("model") != model:
        problems.append(f"encoder model: checkpoint {meta.get('model')!r}, stream {model!r}")
    if meta.get("embedding_dim") != dim:
        problems.append(f"embedding size: checkpoint {meta.get('embedding_dim')!r}, stream {dim!r}")
    if embedding_kind is not None and meta.get("embedding_kind") != embedding_kind:
        problems.append(f"embedding kind: checkpoint {meta.get('embedding_kind')!r}, stream {embedding_kind!r}")
    if problems:
        raise CheckpointMismatchError("policy does not fit the embedding stream: " + "; ".join(problems))


def policy_to_bytes(model: BCPolicy, meta: dict[str, Any]) -> bytes:
    """One safetensors blob with the weights and the config JSON in its header metadata."""
    config = _build_config(model, meta)
    return _encode_weights(model, metadata={BYTES_METADATA_KEY: _dump_json(config)})


def policy_from_bytes(data: bytes) -> tuple[BCPolicy, dict[str, Any]]:
    """Inverse of ``policy_to_bytes``: the policy (CPU, eval mode) and its config dict.

    Raises:
        CheckpointError: the bytes are not such a blob or are inconsistent.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CheckpointError(f"policy bytes must be bytes, got {type(data).__name__}")
    data = bytes(data)
    header = _safetensors_header(data)
    raw = (header.get("__metadata__") or {}).get(BYTES_METADATA_KEY)
    if raw is None:
        raise CheckpointError(f"policy bytes carry no {BYTES_METADATA_KEY!r} metadata: not a vlnav policy blob")
    try:
        config = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"policy bytes: config metadata is not valid JSON: {exc}") from None
    config = _validate_config(_upgraded(config), source="policy bytes")
    return _build_model(config, data, source="policy bytes"), config


# --- config ----------------------------------------------------------------------------------------


def _build_config(model: BCPolicy, meta: dict[str, Any]) -> dict[str, Any]:
    if not isinstance(model, BCPolicy):
        raise CheckpointError(f"model must be a BCPolicy, got {type(model).__name__}")
    if not isinstance(meta, dict):
        raise CheckpointError(f"meta must be a dict, got {type(meta).__name__}")
    arch = model.architecture()
    known = set(META_FIELDS) | set(OPTIONAL_META_FIELDS) | set(ARCHITECTURE_FIELDS) | set(_FORMAT_FIELDS)
    known.add(INSTRUCTION_UPDATE)
    unknown = sorted(set(meta) - known)
    if unknown:
        raise CheckpointError(f"meta has unknown fields {unknown}; put free-form data under 'extra'")
    for name in ARCHITECTURE_FIELDS:
        if name in meta and meta[name] != arch[name]:
            raise CheckpointError(f"meta[{name!r}] = {meta[name]!r} but the model has {arch[name]!r}")
    config = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, **arch}
    for name in META_FIELDS:
        if name not in meta:
            raise CheckpointError(f"meta is missing {name!r} (required: {sorted(META_FIELDS)})")
        config[name] = meta[name]
    config["created_utc"] = meta.get("created_utc") or datetime.now(UTC).isoformat(timespec="seconds")
    config["extra"] = meta.get("extra", {})
    if meta.get(INSTRUCTION_UPDATE) is not None:
        config[INSTRUCTION_UPDATE] = meta[INSTRUCTION_UPDATE]
    return _validate_config(config, source="meta")


def _upgraded(config: object) -> object:
    """A config read back (a file, or policy bytes recorded on disk), its old keys renamed (facts.py)."""
    return upgrade_checkpoint_config(config) if isinstance(config, dict) else config


def _validate_config(config: object, source: str) -> dict[str, Any]:
    if not isinstance(config, dict):
        raise CheckpointError(f"{source}: config must be a JSON object, got {type(config).__name__}")
    if config.get("format") != FORMAT_NAME:
        raise CheckpointError(f"{source}: format is {config.get('format')!r}, expected {FORMAT_NAME!r}")
    version = config.get("format_version")
    if not _is_int(version) or version < 1:
        raise CheckpointError(f"{source}: format_version must be a positive int, got {version!r}")
    if version > FORMAT_VERSION:
        raise CheckpointError(
            f"{source}: format_version {version} is newer than this vlnav reads ({FORMAT_VERSION}); upgrade vlnav"
        )
    for name, typ in {**META_FIELDS, **OPTIONAL_META_FIELDS}.items():
        value = config.get(name)
        ok = _is_int(value) if typ is int else isinstance(value, typ)
        if not ok:
            raise CheckpointError(f"{source}: {name} must be {typ.__name__}, got {value!r}")
    if not config["model"]:
        raise CheckpointError(f"{source}: model (the encoder) is empty")
    if config["embedding_kind"] not in EMBEDDING_KINDS:
        raise CheckpointError(
            f"{source}: embedding_kind must be one of {EMBEDDING_KINDS}, got {config['embedding_kind']!r}"
        )
    if config.get(INSTRUCTION_UPDATE) is not None:
        try:
            check_instruction_update(config[INSTRUCTION_UPDATE], source)
        except UserError as exc:
            raise CheckpointError(str(exc)) from None
    if config["policy_version"] < 0:
        raise CheckpointError(f"{source}: policy_version must be >= 0, got {config['policy_version']!r}")
    for name in ("embedding_dim", "output_dim"):
        if not _is_int(config.get(name)) or config[name] < 1:
            raise CheckpointError(f"{source}: {name} must be a positive int, got {config.get(name)!r}")
    hidden = config.get("hidden_sizes")
    if not isinstance(hidden, list) or not all(_is_int(h) and h > 0 for h in hidden):
        raise CheckpointError(f"{source}: hidden_sizes must be a list of positive ints, got {hidden!r}")
    context = config.get("context", 1)
    if not _is_int(context) or not 1 <= context <= MAX_CONTEXT:
        raise CheckpointError(f"{source}: context must be an int in [1, {MAX_CONTEXT}], got {context!r}")
    if not isinstance(config.get("standardize"), bool):
        raise CheckpointError(f"{source}: standardize must be true or false, got {config.get('standardize')!r}")
    _dump_json(config)  # refuse what another language could not read back (NaN, inf, non-JSON types)
    return config


def _dump_json(obj: dict[str, Any], indent: int | None = None) -> str:
    try:
        return json.dumps(obj, indent=indent, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint config is not strict JSON: {exc}") from None


def _is_int(value: object) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)


# --- weights ---------------------------------------------------------------------------------------


def _encode_weights(model: BCPolicy, metadata: dict[str, str] | None = None) -> bytes:
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    return st_save(tensors, metadata=metadata)


def _build_model(config: dict[str, Any], weights: bytes, source: str) -> BCPolicy:
    try:
        tensors = st_load(weights)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{source}: not a readable safetensors file: {exc}") from None
    model = BCPolicy(
        config["embedding_dim"],
        tuple(config["hidden_sizes"]),
        config["output_dim"],
        config["standardize"],
        context=config.get("context", 1),  # checkpoints from before students had memory: 1
    )
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    if set(expected) != set(got):
        missing = sorted(set(expected) - set(got))
        extra = sorted(set(got) - set(expected))
        raise CheckpointError(f"{source}: tensors do not match the config: missing {missing}, unexpected {extra}")
    for name, shape in expected.items():
        if got[name] != shape:
            raise CheckpointError(
                f"{source}: tensor {name!r} has shape {list(got[name])}, the config "
                f"(embedding_dim {config['embedding_dim']}, hidden_sizes {config['hidden_sizes']}) needs {list(shape)}"
            )
        if not torch.isfinite(tensors[name]).all():
            raise CheckpointError(f"{source}: tensor {name!r} contains NaN or inf")
    model.load_state_dict({k: v.to(torch.float32) for k, v in tensors.items()})
    model.eval()
    return model


def _safetensors_header(data: bytes) -> dict[str, Any]:
    # safetensors layout: u64 little-endian header length, then that many bytes of JSON.
    if len(data) < 8:
        raise CheckpointError(f"policy bytes: {len(data)} bytes is too short for a safetensors blob")
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8:
        raise CheckpointError(f"policy bytes: header length {n} exceeds the {len(data)} bytes received")
    try:
        header = json.loads(data[8 : 8 + n])
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"policy bytes: safetensors header is not JSON: {exc}") from None
    if not isinstance(header, dict):
        raise CheckpointError("policy bytes: safetensors header is not a JSON object")
    return header


# --- atomic file system operations -----------------------------------------------------------------


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    # Makes the directory entries (new files, renames) durable; not possible on Windows.
    if not hasattr(os, "O_DIRECTORY"):
        return
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _refuse_non_checkpoint(path: Path) -> None:
    if not path.exists() and not path.is_symlink():
        return
    if not path.is_dir():
        raise CheckpointError(f"refusing to replace {path}: it exists and is not a checkpoint directory")
    if any(path.iterdir()) and not (path / CONFIG_FILE).is_file():
        raise CheckpointError(f"refusing to replace {path}: a non-empty directory without {CONFIG_FILE}")


def _move_into_place(tmp: Path, path: Path) -> None:
    if not path.exists():
        os.rename(tmp, path)
        return
    if _rename_exchange(tmp, path):
        shutil.rmtree(tmp)  # tmp now holds the previous checkpoint
        return
    aside = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:12]}"
    os.rename(path, aside)
    try:
        os.rename(tmp, path)
    except BaseException:
        os.rename(aside, path)
        raise
    shutil.rmtree(aside, ignore_errors=True)


_AT_FDCWD = -100
_RENAME_EXCHANGE = 2
_renameat2: Callable[..., int] | Literal[False] | None = None
"""renameat2 from libc, looked up at first use; False where libc has none."""


def _rename_exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically; False where the system or file system cannot."""
    global _renameat2
    if not sys.platform.startswith("linux"):
        return False
    if _renameat2 is None:
        try:
            fn = ctypes.CDLL(None, use_errno=True).renameat2
        except AttributeError:  # glibc older than 2.28, or musl without it
            _renameat2 = False
            return False
        fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
        fn.restype = ctypes.c_int
        _renameat2 = fn
    if _renameat2 is False:
        return False
    if _renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP):
        logger.debug("renameat2(RENAME_EXCHANGE) unsupported here (%s); renaming aside", os.strerror(err))
        return False
    raise OSError(err, f"renameat2 exchange of {a} and {b} failed: {os.strerror(err)}")


def _interrupted_save_hint(path: Path) -> str:
    leftovers = sorted(path.parent.glob(f".{path.name}.old-*")) if path.parent.is_dir() else []
    if leftovers:
        return f" (an interrupted save left the previous checkpoint at {leftovers[-1]})"
    return ""


# --- policy updates on the bus ---------------------------------------------------------------------


def to_policy_update(run: str, model: BCPolicy, meta: dict[str, Any]) -> PolicyUpdate:
    """A ``PolicyUpdate`` message carrying ``model`` (one safetensors blob) and its full config as ``meta``."""
    from vlnav.common.messages import PolicyUpdate

    config = _build_config(model, meta)
    weights = _encode_weights(model, metadata={BYTES_METADATA_KEY: _dump_json(config)})
    return PolicyUpdate(run=run, version=config["policy_version"], meta=config, weights=weights)


def from_policy_update(msg: PolicyUpdate) -> tuple[BCPolicy, dict[str, Any]]:
    """The policy and config of a ``PolicyUpdate``; the blob's own config is authoritative.

    Raises:
        CheckpointError: the weights are not a vlnav policy blob, or the message's version disagrees
            with the blob's.
    """
    model, config = policy_from_bytes(msg.weights)
    if config["policy_version"] != msg.version:
        raise CheckpointError(
            f"policy update says version {msg.version} but its weights carry version {config['policy_version']}"
        )
    return model, config
