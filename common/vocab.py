"""vlnav's vocabulary, defined once: each concept has one spelling in options, fields and JSON keys.

The enums are ``StrEnum``s, so a member equals its text (``EmbeddingKind.JOINT == "joint"``) and a value read
from the wire or a file compares as is. ``normalize`` maps the other spellings users type (``colour-only``)
onto the one the project writes.

Names, spelt one way in options, config fields, JSON keys (checkpoint config.json, report.json meta,
pipeline.json, bench JSON) and public parameters:

* ``model``: the encoder model id (a tiny name, so400m-random-L<n>, a hub id or a directory). Where a torch
  module is in the same scope, the module takes another name (``net``, ``policy``), not the id.
* ``profile``: the task profile (common/task.py).
* ``embedding_kind``: what an embedding describes (:class:`EmbeddingKind`). ``kind`` alone is a message's
  (or a bus key's, or a service's) kind, with one exception kept for the peers on the bus: the wire field
  ``EmbBatch.kind`` (common/messages.py, docs/protocol.md) is the embedding kind.

Older spellings (``encoder_model_id``, ``task_profile``, ``encoder_model``; ``--encoder-model``,
``--task-profile``, ``--kind``) are read where files written before still are: the option aliases at the CLI,
and one mapping per file kind (services/learner/facts.py ``OLD_CHECKPOINT_KEYS``,
services/evaluator/report/checks.py ``OLD_META_KEYS``).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from typing import Any


class Outcome(enum.StrEnum):
    """How an episode ended, in the order reports list them."""

    SUCCESS = "success"
    WRONG_SPHERE = "wrong_sphere"
    OUT_OF_BOUNDS = "out_of_bounds"
    TIMEOUT = "timeout"


class EmbeddingKind(enum.StrEnum):
    """What an embedding describes: image and instruction together (the paper's), or one of them alone."""

    JOINT = "joint"
    IMAGE = "image"
    TEXT = "text"


class ObsMode(enum.StrEnum):
    """What a sim worker sends: rendered images routed to an encoder, or privileged state only."""

    PIXELS = "pixels"
    STATE = "state"


class PromptStyle(enum.StrEnum):
    """The instruction's wording: colour and direction (the paper's), or colour only (a control)."""

    SPATIAL = "spatial"
    COLOR_ONLY = "color-only"


OUTCOMES = tuple(o.value for o in Outcome)
EMBEDDING_KINDS = tuple(k.value for k in EmbeddingKind)
OBS_MODES = tuple(m.value for m in ObsMode)
PROMPT_STYLES = tuple(s.value for s in PromptStyle)

ALIASES = {"colour-only": "color-only", "colour_only": "color-only", "color_only": "color-only"}
"""Other spellings accepted where users type a value."""


def normalize(value: str) -> str:
    """The project's spelling of a value a user typed."""
    return ALIASES.get(value, value)


def respelled(doc: Mapping[str, Any], old_keys: Mapping[str, str]) -> dict[str, Any]:
    """``doc`` (a JSON object read back) with each old key of ``old_keys`` renamed to the one written now; a
    document holding both keeps the new one's value."""
    out = dict(doc)
    for old, new in old_keys.items():
        if old in out:
            value = out.pop(old)
            out.setdefault(new, value)
    return out
