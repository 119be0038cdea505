"""Where the robots went: episodes read back from recordings and drawn from above.

* :func:`read_episodes`: every episode of some recordings as an :class:`Episode` (its path from the privileged
  state of the observation batches, its start pose, target and outcome from the episode events).
* :func:`plot_trajectories`: one top-down PNG: walls, the termination box, the spheres in their colours with
  their success radius, every episode's path coloured and dashed by outcome, the start poses as arrows.
* :func:`trajectory_figures`: one such PNG per policy; :func:`trajectory_grid`: every policy side by side.

A path is the robot's (x, y) at each observation of the episode, so it stops one policy step (a centimetre or
so) before the pose that ended the episode: the end pose itself is never observed.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vlnav.common import dataset, messages
from vlnav.common.errors import UserError
from vlnav.common.messages import EpisodeEvent, MessageError, ObsBatch
from vlnav.common.task import STATE_INDEX, Task, get_profile
from vlnav.common.vocab import OUTCOMES

log = logging.getLogger(__name__)

_DPI = 120
_X, _Y = STATE_INDEX["robot_x_m"], STATE_INDEX["robot_y_m"]
_COS, _SIN = STATE_INDEX["yaw_cos"], STATE_INDEX["yaw_sin"]

# Colours and dashes no sphere has (the spheres are red, green, blue, yellow and pink), so a path ending at a
# sphere is never mistaken for it; the dash tells the outcome apart in greyscale too.
OUTCOME_STYLE: dict[str | None, dict[str, Any]] = {
    "success": {"color": "#1d1d1d", "ls": "-", "end": "o"},
    "wrong_sphere": {"color": "#8e44ad", "ls": "-.", "end": "X"},
    "out_of_bounds": {"color": "#d35400", "ls": "--", "end": "X"},
    "timeout": {"color": "#7f8c8d", "ls": ":", "end": "s"},
    None: {"color": "#a0522d", "ls": (0, (1, 3)), "end": "."},
}
OUTCOME_NAMES: dict[str | None, str] = {None: "no end recorded", **{o: o.replace("_", " ") for o in OUTCOMES}}


@dataclass
class Episode:
    """One recorded episode of one env."""

    run: str
    worker: str
    env_id: int
    episode: int
    """Global episode index of the run (with the seed it fixes the start pose and target)."""
    driver: str
    profile: str
    target: int
    target_name: str
    start_pose: tuple[float, float, float] | None
    """(x, y, yaw) from the start event; None when it was not recorded."""
    outcome: str | None
    """From the end event; None when the recording has none (a recording cut short)."""
    steps: int | None
    """Policy steps the end event counts; None without an end event."""
    episode_steps: np.ndarray
    """int [T] episode step of each observation, increasing."""
    xy: np.ndarray
    """float [T, 2] robot position at each observation, metres."""
    yaw: np.ndarray
    """float [T] heading at each observation, radians."""
    instructions: list[str] = field(default_factory=list)
    """The instruction at each observation."""

    @property
    def key(self) -> tuple[str, int]:
        return (self.run, self.episode)

    @property
    def complete(self) -> bool:
        """Whether every step from 0 to the end was observed."""
        n = len(self.episode_steps)
        return self.steps is not None and n == self.steps and (n == 0 or int(self.episode_steps[-1]) == n - 1)


def _decoded(records: Iterable[dataset.BusRecord]) -> Iterable[messages.Message]:
    bad = 0
    for rec in records:
        try:
            yield messages.decode(rec.payload)
        except MessageError as exc:
            bad += 1
            if bad == 1:
                log.warning("%s: skipping an undecodable payload on %s: %s", rec.file, rec.key, exc)


def read_episodes(paths: Iterable[str | Path], driver: str | None = None) -> list[Episode]:
    """Every episode of the recordings (files or directories of them), sorted by (run, episode); with
    ``driver``, only the episodes that actor drove. Episodes that span files are joined."""
    files = dataset.expand(paths)
    starts: dict[tuple[str, int], EpisodeEvent] = {}
    ends: dict[tuple[str, int], EpisodeEvent] = {}
    for m in _decoded(dataset.iter_bus(files, ("episode",))):
        if isinstance(m, EpisodeEvent):
            (starts if m.event == "start" else ends).setdefault((m.run, m.episode), m)
    rows: dict[tuple[str, int], list[tuple[int, float, float, float, str]]] = {}
    heads: dict[tuple[str, int], tuple[str, int, str, str, int]] = {}
    for obs in dataset.iter_observations(files):
        assert isinstance(obs, ObsBatch)
        if driver is not None and obs.driver != driver:
            continue
        state = np.asarray(obs.state, dtype=np.float64)
        for i, ep in enumerate(obs.episodes):
            key = (obs.run, int(ep))
            yaw = math.atan2(state[i, _SIN], state[i, _COS])
            rows.setdefault(key, []).append(
                (int(obs.episode_steps[i]), state[i, _X], state[i, _Y], yaw, obs.instructions[i])
            )
            heads.setdefault(key, (obs.worker, int(obs.env_ids[i]), obs.driver, obs.profile, int(obs.targets[i])))
    keys = set(rows) | {k for k, ev in starts.items() if driver is None or ev.driver == driver}
    out = []
    for key in sorted(keys):
        start, end = starts.get(key), ends.get(key)
        event = start or end
        steps_rows = sorted({r[0]: r for r in rows.get(key, [])}.values())  # one row per step
        if key in heads:
            worker, env_id, drv, profile, target = heads[key]
        else:
            assert event is not None
            worker, env_id, drv, profile, target = event.worker, event.env_id, event.driver, event.profile, event.target
        pose = (
            tuple(float(v) for v in start.start_pose[:3]) if start is not None and len(start.start_pose) >= 3 else None
        )
        out.append(
            Episode(
                run=key[0],
                worker=worker,
                env_id=env_id,
                episode=key[1],
                driver=drv,
                profile=profile,
                target=target,
                target_name=event.target_name if event is not None else "",
                start_pose=pose,  # type: ignore[arg-type]
                outcome=end.outcome if end is not None else None,
                steps=end.steps if end is not None else None,
                episode_steps=np.array([r[0] for r in steps_rows], dtype=np.int64),
                xy=np.array([[r[1], r[2]] for r in steps_rows], dtype=np.float64).reshape(-1, 2),
                yaw=np.array([r[3] for r in steps_rows], dtype=np.float64),
                instructions=[r[4] for r in steps_rows],
            )
        )
    return out


def _episodes_of(paths_or_episodes: Iterable[Any]) -> list[Episode]:
    items = list(paths_or_episodes)
    if items and all(isinstance(e, Episode) for e in items):
        return items
    if any(isinstance(e, Episode) for e in items):
        raise TypeError("pass either recordings (paths) or Episodes, not both")
    return read_episodes(items)


def _task_of(task: Task | str | None, episodes: Sequence[Episode]) -> Task:
    """The task to draw: the one given (a profile name or a Task), else the recordings' profile; a UserError
    when the recordings are of another profile than the task given."""
    profiles = sorted({e.profile for e in episodes})
    if task is None:
        if len(profiles) > 1:
            raise UserError(f"the recordings mix task profiles {profiles}: name the task to draw")
        return get_profile(profiles[0] if profiles else "paper")
    if isinstance(task, str):
        task = get_profile(task)
    other = [p for p in profiles if p != task.name]
    if other:
        raise UserError(f"the recordings are of task profile {other[0]!r}, the plot's task is {task.name!r}")
    return task


# --- drawing -------------------------------------------------------------------------------------------


def draw_arena(ax: Any, task: Task, *, labels: bool = True) -> None:
    """The arena seen from above on ``ax`` (x right, y up, metres): floor and walls, the termination box, the
    spheres in their colours with their success radius."""
    from matplotlib.patches import Circle, Rectangle

    h = task.arena_half_size_m
    ax.add_patch(Rectangle((-h, -h), 2 * h, 2 * h, facecolor="#f5f2ea", edgecolor="#4d4d4d", lw=3.0, zorder=0))
    (x0, x1), (y0, y1) = task.out_of_bounds_x_m, task.out_of_bounds_y_m
    ax.add_patch(
        Rectangle(
            (x0, y0),
            x1 - x0,
            y1 - y0,
            fill=False,
            edgecolor="#9a9a9a",
            lw=0.9,
            ls=(0, (6, 3)),
            zorder=1,
            label="termination box" if labels else None,
        )
    )
    for i, (name, rgba, (sx, sy)) in enumerate(zip(task.sphere_names, task.sphere_rgba, task.sphere_xy_m, strict=True)):
        ax.add_patch(
            Circle(
                (sx, sy),
                task.success_radius_m,
                fill=False,
                edgecolor=rgba,
                lw=1.0,
                ls="--",
                zorder=2,
                label=f"success radius ({task.success_radius_m:g} m)" if labels and i == 0 else None,
            )
        )
        ax.add_patch(Circle((sx, sy), task.sphere_radius_m, facecolor=rgba, edgecolor="black", lw=0.6, zorder=5))
        if labels:
            # Above the sphere: paths come in from the west, so a label beside it would sit on their ends.
            ax.text(
                sx,
                sy + max(task.success_radius_m, task.sphere_radius_m) + 0.02,
                name,
                ha="center",
                va="bottom",
                fontsize=7,
                color="#333333",
                zorder=6,
            )
    margin = 0.08
    ax.set_xlim(-h - margin, h + margin)
    ax.set_ylim(-h - margin, h + margin)
    ax.set_aspect("equal")


def _draw_episodes(ax: Any, episodes: Sequence[Episode]) -> dict[str | None, int]:
    """Paths, end markers and start arrows; returns the count of each outcome drawn."""
    counts: dict[str | None, int] = {}
    starts = []
    for ep in episodes:
        style = OUTCOME_STYLE.get(ep.outcome, OUTCOME_STYLE[None])
        counts[ep.outcome] = counts.get(ep.outcome, 0) + 1
        if len(ep.xy):
            ax.plot(ep.xy[:, 0], ep.xy[:, 1], color=style["color"], ls=style["ls"], lw=1.1, alpha=0.85, zorder=3)
            ax.plot(*ep.xy[-1], marker=style["end"], ms=5, color=style["color"], mec="white", mew=0.5, zorder=4)
        if ep.start_pose is not None:
            starts.append(ep.start_pose)
        elif len(ep.xy):
            starts.append((ep.xy[0, 0], ep.xy[0, 1], ep.yaw[0]))
    if starts:
        s = np.asarray(starts, dtype=np.float64)
        ax.scatter(s[:, 0], s[:, 1], s=10, color="black", zorder=7)
        ax.quiver(
            s[:, 0],
            s[:, 1],
            np.cos(s[:, 2]),
            np.sin(s[:, 2]),
            angles="xy",
            scale_units="xy",
            scale=1 / 0.12,  # 12 cm arrows
            width=0.004,
            color="black",
            zorder=7,
        )
    return counts


def _legend(ax: Any, counts: Mapping[str | None, int], task: Task, fontsize: float = 8) -> None:
    from matplotlib.artist import Artist
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles: list[Artist] = []
    for outcome in (*OUTCOMES, None):
        if outcome not in counts and outcome is not None:
            counts = {**counts, outcome: 0}
        if outcome is None and not counts.get(None):
            continue
        st = OUTCOME_STYLE[outcome]
        handles.append(
            Line2D(
                [],
                [],
                color=st["color"],
                ls=st["ls"],
                marker=st["end"],
                ms=5,
                lw=1.4,
                label=f"{OUTCOME_NAMES[outcome]} ({counts.get(outcome, 0)})",
            )
        )
    handles.append(
        Line2D([], [], color="black", marker=r"$\rightarrow$", ms=10, lw=0, label="start pose (arrow: heading)")
    )
    handles.append(
        Line2D([], [], color="#777777", ls="--", lw=1.0, label=f"success radius {task.success_radius_m:g} m")
    )
    handles.append(Patch(facecolor="none", edgecolor="#9a9a9a", ls="--", label="termination box"))
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=fontsize, frameon=False)


def _figure(width_in: float, height_in: float) -> Any:
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), layout="constrained")


def plot_trajectories(
    paths_or_episodes: Iterable[Any], out_png: str | Path, title: str, task: Task | str | None = None
) -> Path:
    """One top-down PNG of every episode of some recordings (or of :class:`Episode`s already read): each path
    coloured by its outcome, start poses as arrows, the arena drawn from ``task`` (a Task or profile name;
    default the recordings' profile, which must match the one given)."""
    episodes = _episodes_of(paths_or_episodes)
    task = _task_of(task, episodes)
    fig = _figure(8.2, 6.0)
    ax = fig.subplots()
    draw_arena(ax, task)
    counts = _draw_episodes(ax, episodes)
    _legend(ax, counts, task)
    ax.set_xlabel("x (m): the spheres' wall is east")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{title}\n{len(episodes)} episodes, {_outcome_line(counts)}", fontsize=10)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=_DPI)
    log.debug("wrote %s (%d episodes)", out_png, len(episodes))
    return out_png


def _outcome_line(counts: Mapping[str | None, int]) -> str:
    parts = [f"{counts[o]} {OUTCOME_NAMES[o]}" for o in (*OUTCOMES, None) if counts.get(o)]
    return ", ".join(parts) if parts else "none recorded"


def slug(label: str) -> str:
    """A file-name part for a policy label."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", label).strip("-").lower() or "policy"


def trajectory_figures(
    recordings: Mapping[str, Sequence[Any]], out_dir: str | Path, task: Task | str | None = None
) -> dict[str, Path]:
    """``trajectories-<label>.png`` in ``out_dir`` for each policy label, from its recordings (paths) or its
    Episodes; returns {label: PNG path}."""
    out_dir = Path(out_dir)
    paths: dict[str, Path] = {}
    used: set[str] = set()
    for label, items in recordings.items():
        name = slug(label)
        while name in used:  # two labels that differ only in punctuation still get two files
            name += "_"
        used.add(name)
        paths[label] = plot_trajectories(items, out_dir / f"trajectories-{name}.png", label, task)
    return paths


def trajectory_grid(
    recordings: Mapping[str, Sequence[Any]],
    out_png: str | Path,
    task: Task | str | None = None,
    title: str = "Where each policy went",
    columns: int = 3,
) -> Path:
    """Every policy's episodes in one PNG, one panel each (same arena, same scale), one legend."""
    fig = grid_figure(recordings, task, title, columns)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=_DPI)
    return out_png


def grid_figure(
    recordings: Mapping[str, Sequence[Any]],
    task: Task | str | None = None,
    title: str = "Where each policy went",
    columns: int = 3,
) -> Any:
    """The matplotlib Figure of :func:`trajectory_grid`."""
    if not recordings:
        raise ValueError("trajectory_grid needs at least one policy")
    episodes = {label: _episodes_of(items) for label, items in recordings.items()}
    task = _task_of(task, [e for eps in episodes.values() for e in eps])
    cols = max(1, min(columns, len(episodes)))
    rows = math.ceil(len(episodes) / cols)
    fig = _figure(3.6 * cols + 2.2, 3.7 * rows + 0.6)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    total: dict[str | None, int] = {}
    for i, (ax, (label, eps)) in enumerate(zip(axes, episodes.items(), strict=False)):
        draw_arena(ax, task, labels=False)
        # Metres on the outer axes only: the panels share one arena and one scale.
        if i % cols == 0:
            ax.set_ylabel("y (m)", fontsize=8)
        if i + cols >= len(episodes):  # nothing below it: the bottom of its column
            ax.set_xlabel("x (m)", fontsize=8)
        counts = _draw_episodes(ax, eps)
        for k, v in counts.items():
            total[k] = total.get(k, 0) + v
        ax.set_title(f"{label}\n{_outcome_line(counts)}", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[len(episodes) :]:
        ax.set_visible(False)
    _legend(axes[cols - 1], total, task, fontsize=7)
    fig.suptitle(title, fontsize=11)
    return fig
