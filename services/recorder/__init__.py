"""vlnav recorder service: writes a run's messages to MCAP files (and streams them to Foxglove).

The face (what the rest of vlnav imports, as ``from vlnav.services.recorder import Recording``):
``RecorderConfig`` with its choices ``IMAGE_MODES`` and ``PRIORITIES``, and ``Recording`` (an MCAP file being
written, without a bus). Names are imported when first used, so importing this package loads no numpy or zenoh.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from vlnav.common import faces

if TYPE_CHECKING:
    from vlnav.services.recorder.config import IMAGE_MODES, PRIORITIES, RecorderConfig
    from vlnav.services.recorder.writer import Recording

__all__ = ["IMAGE_MODES", "PRIORITIES", "RecorderConfig", "Recording"]

_WHERE = {
    "IMAGE_MODES": "config",
    "PRIORITIES": "config",
    "RecorderConfig": "config",
    "Recording": "writer",
}

__getattr__, __dir__ = faces.lazy(__name__, _WHERE)
