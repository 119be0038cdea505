"""The stack's failure of a stage, shared by the pipeline and its DAgger stages."""

from __future__ import annotations

from vlnav.common.errors import RuntimeFailure


class PipelineError(RuntimeFailure):
    """A stage failed; the message names the stage and points at the log of the service that failed."""
