"""vlnav encoder: VLM backends (SigLIP, CLIP, ViLT), dynamic batching, the encoder service.

In-process API: ``load_encoder(model, device="cpu", dtype=None, embedding_kind="joint") -> Encoder`` with
``.encode(images, texts) -> np.float32 [N, dim]``, ``.dim``, ``.model``, ``.embedding_kind``, ``.is_tiny``, ``.family``; and
``ModelUnavailableError`` when weights are not available locally.

The rest of the face (what the rest of vlnav imports, as ``from vlnav.services.encoder import load_encoder``):
``EncoderConfig``, ``GRAPHS``, ``PREPROCESS`` (the service's settings and their choices), ``open_encoder`` (an
encoder as the service opens it), where a model comes from (``model_source``, ``resolve_device``,
``deterministic_rows``, ``batching_text``, ``so400m_layers``, ``so400m_config``, ``SO400M_LAYERS``), the tiny
test encoders (``TINY_NAMES``, ``TINY_SPECS``, ``is_tiny_name``) and the kept checkpoints (``KEPT_NAMES``,
``kept_label``). Names are imported when first used, so importing this package loads no torch or numpy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from vlnav.common import faces

if TYPE_CHECKING:
    from vlnav.services.encoder.backends import Encoder, load_encoder
    from vlnav.services.encoder.config import GRAPHS, PREPROCESS, EncoderConfig
    from vlnav.services.encoder.kept import KEPT_NAMES
    from vlnav.services.encoder.kept import label as kept_label
    from vlnav.services.encoder.service import open_encoder
    from vlnav.services.encoder.sources import (
        SO400M_LAYERS,
        ModelUnavailableError,
        batching_text,
        deterministic_rows,
        resolve_device,
        so400m_config,
        so400m_layers,
    )
    from vlnav.services.encoder.sources import resolve as model_source
    from vlnav.services.encoder.tiny import TINY_NAMES, TINY_SPECS, is_tiny_name

__all__ = [
    "GRAPHS",
    "KEPT_NAMES",
    "PREPROCESS",
    "SO400M_LAYERS",
    "TINY_NAMES",
    "TINY_SPECS",
    "Encoder",
    "EncoderConfig",
    "ModelUnavailableError",
    "batching_text",
    "deterministic_rows",
    "is_tiny_name",
    "kept_label",
    "load_encoder",
    "open_encoder",
    "resolve_device",
    "model_source",
    "so400m_config",
    "so400m_layers",
]

_WHERE = {
    "Encoder": "backends",
    "load_encoder": "backends",
    "EncoderConfig": "config",
    "GRAPHS": "config",
    "PREPROCESS": "config",
    "KEPT_NAMES": "kept",
    "kept_label": "kept:label",
    "open_encoder": "service",
    "ModelUnavailableError": "sources",
    "SO400M_LAYERS": "sources",
    "batching_text": "sources",
    "deterministic_rows": "sources",
    "resolve_device": "sources",
    "model_source": "sources:resolve",
    "so400m_config": "sources",
    "so400m_layers": "sources",
    "TINY_NAMES": "tiny",
    "TINY_SPECS": "tiny",
    "is_tiny_name": "tiny",
}

__getattr__, __dir__ = faces.lazy(__name__, _WHERE)
