"""vlnav evaluator service: collects episode records, sums them up, writes reports, plots and videos.

The face (what the rest of vlnav imports, as ``from vlnav.services.evaluator import summarize``):
``EpisodeCollector``, ``EvaluationError``, ``Progress`` and ``progress_of`` (collecting a run's episodes off
the bus), ``summarize`` and ``across_seeds`` (metrics), the report writers ``write_report``,
``write_comparison``, ``write_spatial_probe`` with ``ReportInputError``, ``read_bc_history`` and
``upgrade_meta`` (a report.json's meta read back, its old keys renamed), and the
pictures: ``plot_dagger_curve``, ``trajectory_grid``, ``episode_videos``, ``write_episode_video``. Names are
imported when first used, so importing this package loads no numpy, matplotlib or zenoh.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from vlnav.common import faces

if TYPE_CHECKING:
    from vlnav.services.evaluator.metrics import across_seeds, summarize
    from vlnav.services.evaluator.plots import plot_dagger_curve
    from vlnav.services.evaluator.report import (
        ReportInputError,
        read_bc_history,
        upgrade_meta,
        write_comparison,
        write_report,
        write_spatial_probe,
    )
    from vlnav.services.evaluator.service import EpisodeCollector, EvaluationError, Progress, progress_of
    from vlnav.services.evaluator.trajectories import trajectory_grid
    from vlnav.services.evaluator.video import episode_videos, write_episode_video

__all__ = [
    "EpisodeCollector",
    "EvaluationError",
    "Progress",
    "ReportInputError",
    "across_seeds",
    "episode_videos",
    "plot_dagger_curve",
    "progress_of",
    "read_bc_history",
    "summarize",
    "trajectory_grid",
    "upgrade_meta",
    "write_comparison",
    "write_episode_video",
    "write_report",
    "write_spatial_probe",
]

_WHERE = {
    "across_seeds": "metrics",
    "summarize": "metrics",
    "plot_dagger_curve": "plots",
    "ReportInputError": "report",
    "read_bc_history": "report",
    "upgrade_meta": "report",
    "write_comparison": "report",
    "write_report": "report",
    "write_spatial_probe": "report",
    "EpisodeCollector": "service",
    "EvaluationError": "service",
    "Progress": "service",
    "progress_of": "service",
    "trajectory_grid": "trajectories",
    "episode_videos": "video",
    "write_episode_video": "video",
}

__getattr__, __dir__ = faces.lazy(__name__, _WHERE)
