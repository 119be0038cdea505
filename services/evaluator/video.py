"""Episode videos from recordings: the ego camera beside a top-down view with the path so far, the instruction
as a caption, one frame per recorded policy step, encoded as H.264 MP4 through PyAV (the optional extra
``video``: its wheels carry FFmpeg, so nothing else is installed).

* :func:`write_episode_video`: one episode (``vlnav video``).
* :func:`episode_videos`: the first K episodes of each policy's recordings (for a report's ``--videos K``).

Frames play at the task's policy rate (30 Hz: real time). The top-down view is drawn once by matplotlib
(services/evaluator/trajectories.py's arena); the path, the robot and the progress bar are stamped on it in
numpy, frame by frame, so a 1000-step episode costs no thousand matplotlib draws. A recording without camera
images (a state-mode run, such as the expert's evaluation) gets a grey ego panel that says so.
"""

from __future__ import annotations

import logging
import math
import os
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from vlnav.common import dataset
from vlnav.common.errors import UserError
from vlnav.common.messages import EpisodeEvent, ObsBatch
from vlnav.common.task import STATE_INDEX, Task, get_profile
from vlnav.services.evaluator import trajectories

log = logging.getLogger(__name__)

CAPTION_PX = 56
"""Height of the caption band above the two panels."""
_X, _Y = STATE_INDEX["robot_x_m"], STATE_INDEX["robot_y_m"]
_COS, _SIN = STATE_INDEX["yaw_cos"], STATE_INDEX["yaw_sin"]


def require_av() -> Any:
    """The ``av`` module (PyAV), or a UserError naming the extra that installs it."""
    try:
        import av
    except ImportError:
        raise UserError("episode videos need PyAV: pip install 'vlnav[video]' (or pip install av)") from None
    return av


# --- the pictures ----------------------------------------------------------------------------------------


def _rgb(color: str) -> np.ndarray:
    from matplotlib.colors import to_rgb

    return (np.asarray(to_rgb(color)) * 255).round().astype(np.uint8)


def _render(fig: Any) -> np.ndarray:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _stamp(img: np.ndarray, cx: float, cy: float, r: float, color: np.ndarray) -> None:
    """A filled disc of radius ``r`` px centred at column ``cx``, row ``cy``, clipped to the image."""
    h, w = img.shape[:2]
    x0, x1 = max(0, int(math.floor(cx - r))), min(w, int(math.ceil(cx + r)) + 1)
    y0, y1 = max(0, int(math.floor(cy - r))), min(h, int(math.ceil(cy + r)) + 1)
    if x0 >= x1 or y0 >= y1:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1]
    img[y0:y1, x0:x1][(xx - cx) ** 2 + (yy - cy) ** 2 <= r * r] = color


def _segment(img: np.ndarray, a: tuple[float, float], b: tuple[float, float], r: float, color: np.ndarray) -> None:
    n = max(1, int(math.hypot(b[0] - a[0], b[1] - a[1]) / 0.5))
    for t in np.linspace(0.0, 1.0, n + 1):
        _stamp(img, a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), r, color)


class TopView:
    """The arena from above at ``px`` x ``px`` pixels, with a trail that grows step by step."""

    def __init__(self, task: Task, px: int, trail_color: str, target: int | None = None) -> None:
        from matplotlib.figure import Figure
        from matplotlib.patches import Circle

        fig = Figure(figsize=(px / 100, px / 100), dpi=100)
        ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
        trajectories.draw_arena(ax, task)
        if target is not None and 0 <= target < task.num_spheres:  # the sphere the instruction names
            ring = max(task.success_radius_m, task.sphere_radius_m) + 0.035
            ax.add_patch(Circle(task.sphere_xy_m[target], ring, fill=False, edgecolor="black", lw=2.0, zorder=6))
        ax.set_axis_off()
        self.base = _render(fig)
        if self.base.shape[:2] != (px, px):  # float rounding of the figure size: crop or pad to the panel
            pad = np.full((px, px, 3), 255, np.uint8)
            h, w = min(px, self.base.shape[0]), min(px, self.base.shape[1])
            pad[:h, :w] = self.base[:h, :w]
            self.base = pad
        self._transform = ax.transData.transform
        self._px = px
        self.trail = self.base.copy()
        self._color = _rgb(trail_color)
        self._last: tuple[float, float] | None = None
        self._scale = px / (ax.get_xlim()[1] - ax.get_xlim()[0])  # px per metre

    def to_px(self, x: float, y: float) -> tuple[float, float]:
        """(column, row) of the arena point (x, y) metres."""
        dx, dy = self._transform((x, y))
        return float(dx), float(self._px - dy)

    def frame(self, x: float, y: float, yaw: float) -> np.ndarray:
        """The view with the path up to (x, y) and the robot there, heading ``yaw``."""
        p = self.to_px(x, y)
        if self._last is None:
            _stamp(self.trail, *p, 1.3, self._color)
        else:
            _segment(self.trail, self._last, p, 1.3, self._color)
        self._last = p
        img = self.trail.copy()
        body = 0.05 * self._scale  # the robot is about 10 cm across
        _stamp(img, *p, body, np.array([20, 20, 20], np.uint8))
        nose = (p[0] + 1.6 * body * math.cos(yaw), p[1] - 1.6 * body * math.sin(yaw))
        _segment(img, p, nose, max(1.0, body / 3), np.array([255, 255, 255], np.uint8))
        return img


SEP = "   "
"""What separates the parts of a caption's first line (episode, target, how it ended)."""
MIN_CAPTION_PT = 5.0
"""Smallest font a caption is set in to fit its band (about 7 px high: still legible in a video)."""


def _fit(width: int, height: int, lines: Sequence[tuple[str, float, str]]) -> list[tuple[str, float, str]]:
    """``lines`` (text, points, weight) set to fit a band of ``width`` x ``height`` px at 100 dpi: each wrapped
    at spaces to the width, all scaled down together until they fit the height too (at MIN_CAPTION_PT the last
    words may still be cut). A long run name or a narrow panel ran the caption off the frame's right edge."""
    from matplotlib.backends.backend_agg import RendererAgg
    from matplotlib.font_manager import FontProperties

    renderer = RendererAgg(width, height, 100)
    usable = width * 0.98  # the 1 % margin on the left, mirrored on the right

    def text_px(text: str, size: float, weight: str) -> float:
        prop = FontProperties(size=size, weight=weight)
        return float(renderer.get_text_width_height_descent(text, prop, ismath=False)[0])

    def wrap(text: str, size: float, weight: str, gap: str = SEP) -> list[str]:
        """Rows of ``text`` no wider than the band: broken at ``gap`` (the head's "   " between its parts
        first, so "out of bounds" stays whole), a part still too wide at its single spaces."""
        rows: list[str] = []
        for part in text.split(gap):
            pieces = wrap(part, size, weight, " ") if gap != " " and text_px(part, size, weight) > usable else [part]
            for piece in pieces:
                wider = f"{rows[-1]}{gap}{piece}" if rows else piece
                if rows and text_px(wider, size, weight) <= usable and piece is pieces[0]:
                    rows[-1] = wider
                else:
                    rows.append(piece)
        return rows

    scale = 1.0
    while True:
        out: list[tuple[str, float, str]] = []
        for text, size, weight in lines:
            size = max(MIN_CAPTION_PT, size * scale)
            out += [(row, size, weight) for row in wrap(text, size, weight)]
        line_px = sum(1.25 * size * 100 / 72 for _, size, _ in out)  # a line is about 1.25 em high
        if line_px <= height or all(size <= MIN_CAPTION_PT for _, size, _ in out):
            return out
        scale *= 0.9


def _text_band(width: int, height: int, lines: Sequence[tuple[str, float, str]], face: str = "#ffffff") -> np.ndarray:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width / 100, height / 100), dpi=100, facecolor=face)
    lines = _fit(width, height, lines)
    n = len(lines)
    for i, (text, size, weight) in enumerate(lines):
        fig.text(0.01, 1 - (i + 0.5) / n, text, ha="left", va="center", fontsize=size, fontweight=weight)
    img = _render(fig)
    out = np.full((height, width, 3), 255, np.uint8)
    h, w = min(height, img.shape[0]), min(width, img.shape[1])
    out[:h, :w] = img[:h, :w]
    return out


def _no_camera_panel(px: int) -> np.ndarray:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(px / 100, px / 100), dpi=100, facecolor="#5a5a5a")
    fig.text(
        0.5, 0.5, "no camera image recorded\n(a state-mode run)", ha="center", va="center", color="white", fontsize=11
    )
    img = _render(fig)
    out = np.full((px, px, 3), 90, np.uint8)
    h, w = min(px, img.shape[0]), min(px, img.shape[1])
    out[:h, :w] = img[:h, :w]
    return out


def _upscale(image: np.ndarray, px: int) -> np.ndarray:
    """Nearest-neighbour resize of an H x W x 3 image to px x px (pixels stay sharp: what the policy saw)."""
    rows = np.arange(px) * image.shape[0] // px
    cols = np.arange(px) * image.shape[1] // px
    return image[rows][:, cols]


# --- selecting episodes ------------------------------------------------------------------------------------


@dataclass
class _Target:
    """One episode to write and its open encoder."""

    run: str
    episode: int
    worker: str
    env_id: int
    target: int
    target_name: str
    outcome: str | None
    steps: int | None
    out: Path
    tmp: Path = field(init=False)
    container: Any = None
    stream: Any = None
    top: TopView | None = None
    captions: dict[str, np.ndarray] = field(default_factory=dict)
    frames: int = 0
    last_step: int = -1
    skipped: int = 0
    camera: bool = False

    def __post_init__(self) -> None:
        self.tmp = self.out.with_name(f".{self.out.name}.{uuid.uuid4().hex[:8]}.tmp.mp4")

    @classmethod
    def of(cls, key: tuple[str, int], head: EpisodeEvent, end: EpisodeEvent | None, out: Path) -> _Target:
        """Episode ``key`` (run, episode) as its first event ``head`` places it; outcome and steps from its
        ``end``, None while it has not ended."""
        return cls(
            run=key[0],
            episode=key[1],
            worker=head.worker,
            env_id=head.env_id,
            target=head.target,
            target_name=head.target_name,
            outcome=end.outcome if end else None,
            steps=end.steps if end else None,
            out=out,
        )


def _events(files: list[Path]) -> tuple[dict[tuple[str, int], EpisodeEvent], dict[tuple[str, int], EpisodeEvent]]:
    starts: dict[tuple[str, int], EpisodeEvent] = {}
    ends: dict[tuple[str, int], EpisodeEvent] = {}
    for m in trajectories._decoded(dataset.iter_bus(files, ("episode",))):
        if isinstance(m, EpisodeEvent):
            (starts if m.event == "start" else ends).setdefault((m.run, m.episode), m)
    return starts, ends


def _refuse_existing(out: Path, overwrite: bool) -> None:
    if (out.exists() or out.is_symlink()) and not overwrite:
        raise UserError(f"{out} exists: pass --overwrite to replace it")


def _check_panel(panel_px: int) -> None:
    if not isinstance(panel_px, int) or isinstance(panel_px, bool) or panel_px < 64 or panel_px % 2:
        raise UserError(f"the panel size must be an even number of pixels >= 64, got {panel_px!r}")


# --- writing -------------------------------------------------------------------------------------------


def _open(av: Any, target: _Target, width: int, height: int, fps: float) -> None:
    target.out.parent.mkdir(parents=True, exist_ok=True)
    container = av.open(str(target.tmp), mode="w", format="mp4")
    codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
    stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1000))
    stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
    if codec == "libx264":
        stream.options = {"crf": "23", "preset": "veryfast"}
    target.container, target.stream = container, stream


def _caption(target: _Target, instruction: str, width: int) -> np.ndarray:
    band = target.captions.get(instruction)
    if band is None:
        ended = f"ended: {target.outcome.replace('_', ' ')} after {target.steps} steps" if target.outcome else "no end"
        head = SEP.join(
            (
                f"episode {target.episode} ({target.run}, {target.worker} env {target.env_id})",
                f"target: {target.target_name or '?'}",
                ended,
            )
        )
        band = _text_band(width, CAPTION_PX - 6, [(head, 8.5, "bold"), (instruction, 9.5, "normal")])
        target.captions[instruction] = band
    return band


def _compose(target: _Target, obs: ObsBatch, row: int, px: int, no_camera: np.ndarray) -> np.ndarray:
    state = obs.state[row]
    x, y = float(state[_X]), float(state[_Y])
    yaw = math.atan2(float(state[_SIN]), float(state[_COS]))
    assert target.top is not None
    top = target.top.frame(x, y, yaw)
    if obs.images is not None:
        ego = _upscale(np.asarray(obs.images[row], dtype=np.uint8), px)
        target.camera = True
    else:
        ego = no_camera
    width = 2 * px
    caption = _caption(target, obs.instructions[row], width)
    bar = np.full((6, width, 3), 225, np.uint8)
    total = target.steps or 0
    done = int(round(width * (int(obs.episode_steps[row]) + 1) / total)) if total else 0
    bar[:, : min(width, done)] = (60, 60, 60)
    return np.ascontiguousarray(np.vstack([caption, bar, np.hstack([ego, top])]))


def _write(files: list[Path], targets: list[_Target], task: Task, px: int, fps: float) -> list[dict[str, Any]]:
    """One pass over the observation batches writing every target episode's frames."""
    av = require_av()
    by_key = {(t.run, t.episode): t for t in targets}
    no_camera = _no_camera_panel(px)
    width, height = 2 * px, px + CAPTION_PX
    try:
        for obs, row, target, step in dataset.episode_rows(files, by_key):
            if step <= target.last_step:  # out of order or repeated: a video runs forward
                target.skipped += 1
                continue
            if target.container is None:
                style = trajectories.OUTCOME_STYLE.get(target.outcome, trajectories.OUTCOME_STYLE[None])
                target.top = TopView(task, px, style["color"], target.target)
                _open(av, target, width, height, fps)
            frame = av.VideoFrame.from_ndarray(_compose(target, obs, row, px, no_camera), format="rgb24")
            for packet in target.stream.encode(frame):
                target.container.mux(packet)
            target.frames += 1
            target.last_step = step
        results = []
        for t in targets:
            if t.container is None:
                raise UserError(f"episode {t.episode} of run {t.run!r} has no observation batch in {files[0]}...")
            for packet in t.stream.encode():
                t.container.mux(packet)
            t.container.close()
            t.container = None
            os.replace(t.tmp, t.out)
            if t.steps is not None and t.frames != t.steps:
                log.warning(
                    "%s: %d frames for an episode of %d steps (%d observations missing from the recording)",
                    t.out,
                    t.frames,
                    t.steps,
                    t.steps - t.frames,
                )
            results.append(
                {
                    "file": str(t.out),
                    "run": t.run,
                    "worker": t.worker,
                    "env_id": t.env_id,
                    "episode": t.episode,
                    "target": t.target_name,
                    "outcome": t.outcome,
                    "steps": t.steps,
                    "frames": t.frames,
                    "fps": fps,
                    "size": [width, height],
                    "camera": t.camera,
                    "skipped_rows": t.skipped,
                }
            )
        return results
    finally:
        for t in targets:
            if t.container is not None:
                t.container.close()
            t.tmp.unlink(missing_ok=True)


def _task_for(task: Task | str | None, profile: str) -> Task:
    if task is None:
        return get_profile(profile)
    task = get_profile(task) if isinstance(task, str) else task
    if task.name != profile:
        raise UserError(f"the recording is of task profile {profile!r}, the video's task is {task.name!r}")
    return task


def write_episode_video(
    recordings: Iterable[str | Path],
    episode: int,
    out: str | Path,
    *,
    worker: str | None = None,
    run: str | None = None,
    task: Task | str | None = None,
    fps: float | None = None,
    panel_px: int = 360,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Write episode ``episode`` (its global index in the run) of the recordings as an MP4 at ``out``; returns
    what was written (file, frames, steps, outcome, ...). ``worker`` / ``run`` narrow the search; more than one
    match, or none, is a UserError that lists what there is."""
    out = Path(out)
    _check_panel(panel_px)
    if out.suffix.lower() != ".mp4":
        raise UserError(f"the video file must end in .mp4, got {str(out)!r}")
    _refuse_existing(out, overwrite)
    files = dataset.expand(recordings)
    starts, ends = _events(files)
    events = {**starts, **ends}
    found = [
        k
        for k, ev in sorted(events.items())
        if k[1] == episode and (worker is None or ev.worker == worker) and (run is None or k[0] == run)
    ]
    if not found:
        runs = sorted({k[0] for k in events})
        if run is not None and run not in runs:
            raise UserError(f"no run {run!r} in {files[0]}{' ...' if len(files) > 1 else ''}: it holds {runs}")
        have = sorted(
            {
                k[1]
                for k, ev in events.items()
                if (worker is None or ev.worker == worker) and (run is None or k[0] == run)
            }
        )
        where = f" of worker {worker}" if worker else ""
        raise UserError(f"no episode {episode}{where} in {files[0]}{' ...' if len(files) > 1 else ''}: {_ranges(have)}")
    if len(found) > 1:
        names = ", ".join(k[0] for k in found)
        raise UserError(f"episode {episode} is in several runs ({names}): name one with --run")
    key = found[0]
    start, end = starts.get(key), ends.get(key)
    head = start or end
    assert head is not None
    the_task = _task_for(task, head.profile)
    target = _Target.of(key, head, end, out)
    (result,) = _write(files, [target], the_task, panel_px, float(fps or the_task.policy_rate_hz))
    return result


def _ranges(values: Sequence[int]) -> str:
    if not values:
        return "it holds no episode events"
    parts, lo = [], values[0]
    for prev, cur in zip(values, [*values[1:], None], strict=True):
        if cur is None or cur != prev + 1:
            parts.append(f"{lo}" if lo == prev else f"{lo}-{prev}")
            lo = cur if cur is not None else lo
    return "episodes recorded: " + ", ".join(parts)


def episode_videos(
    recordings: Mapping[str, Sequence[str | Path]],
    out_dir: str | Path,
    k: int,
    *,
    task: Task | str | None = None,
    panel_px: int = 360,
    overwrite: bool = False,
) -> dict[str, list[Path]]:
    """``<label>-episode<N>.mp4`` in ``out_dir`` for the first ``k`` ended episodes (lowest run, episode) of
    each policy's recordings; returns {label: [MP4 paths]}."""
    if not isinstance(k, int) or isinstance(k, bool) or k < 0:
        raise UserError(f"the number of videos per policy must be a whole number >= 0, got {k!r}")
    _check_panel(panel_px)
    out_dir = Path(out_dir)
    written: dict[str, list[Path]] = {}
    for label, paths in recordings.items():
        if k == 0:
            written[label] = []
            continue
        files = dataset.expand(paths)
        starts, ends = _events(files)
        keys = sorted(ends)[:k]
        if not keys:
            log.warning("%s: no ended episode in its recordings, no video", label)
            written[label] = []
            continue
        the_task = _task_for(task, ends[keys[0]].profile)
        targets = []
        for key in keys:
            end = ends[key]
            out = out_dir / f"{trajectories.slug(label)}-episode{key[1]}.mp4"
            _refuse_existing(out, overwrite)
            targets.append(_Target.of(key, end, end, out))
        results = _write(files, targets, the_task, panel_px, float(the_task.policy_rate_hz))
        written[label] = [Path(r["file"]) for r in results]
    return written


def count_frames(path: str | Path) -> int:
    """Frames a video file decodes to (each one decoded, not the container's claim)."""
    av = require_av()
    with av.open(str(path)) as container:
        return sum(1 for _ in container.decode(video=0))
