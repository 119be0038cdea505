"""`vlnav video`: one recorded episode as an MP4 (ego camera beside the top-down view, the instruction as a
caption; services/evaluator/video.py)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import typer

from vlnav.common.cli import Command, Invocation
from vlnav.common.config import opt, paths_in


@dataclass(frozen=True, kw_only=True)
class VideoConfig:
    """Write one recorded episode as an MP4: the ego camera beside a top-down view with the path so far."""

    recordings: tuple[Path, ...] = field(metadata=opt(positional=True))
    """MCAP recordings, or directories of them, read together."""
    episode: int
    """The episode's index in its run (what the episode events and the report's records call episode)."""
    out: Path
    """The .mp4 file to write."""
    worker: str = ""
    """Only an episode of this sim worker (e.g. sim0); empty: any."""
    # Not named `run`: that field would read VLNAV_RUN, and a shell's run name would hide the recording's episodes.
    run_name: str = field(default="", metadata=opt(flag="--run"))
    """Only an episode of this bus run (a recording that holds several); empty: any."""
    fps: float = 0.0
    """Frames per second; 0 plays at the task's policy rate (real time)."""
    panel_px: int = 360
    """Side of each of the two panels in pixels (even); the frame is twice as wide."""
    overwrite: bool = False
    """Replace an existing output file (refused otherwise)."""

    def __post_init__(self) -> None:
        paths_in(self, "recordings", "name at least one recording (or a directory of them)")
        if self.episode < 0:
            raise ValueError(f"--episode must be >= 0, got {self.episode}")
        if self.out.suffix.lower() != ".mp4":
            raise ValueError(f"--out must end in .mp4, got {str(self.out)!r}")
        if not (self.fps == 0 or 0 < self.fps <= 240):
            raise ValueError(f"--fps must be 0 (the task's rate) or in (0, 240], got {self.fps}")
        if self.panel_px < 64 or self.panel_px % 2:
            raise ValueError(f"--panel-px must be an even number >= 64, got {self.panel_px}")


def video(cfg: VideoConfig, inv: Invocation) -> None:
    """Write one recorded episode as an MP4: the ego camera beside a top-down view with the path so far."""
    from vlnav.services.evaluator import write_episode_video

    result = write_episode_video(
        cfg.recordings,
        cfg.episode,
        cfg.out,
        worker=cfg.worker or None,
        run=cfg.run_name or None,
        fps=cfg.fps or None,
        panel_px=cfg.panel_px,
        overwrite=cfg.overwrite,
    )
    typer.echo(json.dumps(result, indent=1))


COMMANDS = (Command("video", VideoConfig, video, bus=False),)
