"""Turns bus messages into Foxglove channels (:class:`View`) and into rotating MCAP files (:class:`Recording`).

A :class:`View` writes into one ``foxglove.Context``: whatever sinks that context has (an MCAP file, a
WebSocket server) get the channels. Topics (``<w>`` worker id, ``<i>`` env id):

* ``/bus/obs/<w>``, ``/bus/emb/<w>``, ``/bus/act/<actor>/<w>``, ``/bus/episode/<w>``, ``/bus/policy``:
  every bus payload byte for byte in a ``vlnav.BusMessage`` protobuf (common/recording_schema.py).
* ``/env/<w>/<i>/camera``: foxglove.RawImage rgb8 (or CompressedImage png), frame ``<w>/<i>/camera``.
* ``/tf``: foxglove.FrameTransforms, world -> ``<w>/<i>/base_link`` -> ``<w>/<i>/camera`` (optical frame:
  x right, y down, z forward) from each observation's privileged state.
* ``/scene``: foxglove.SceneUpdate: floor, walls and spheres of the task profile, each robot's body, a
  translucent disc of the success radius around each env's target, and each robot's path.
* ``/env/<w>/<i>/instruction`` (JSON, on change) and ``/instructions`` (foxglove.Log, on change).
* ``/env/<w>/<i>/action/<actor>``: JSON ``{left, right, seq, policy_version}`` to plot.
* ``/episodes``: JSON episode start/end events (outcome, return, path length...).
"""

from __future__ import annotations

import collections
import io
import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common import messages
from common import recording_schema as schema
from common.closing import Closing
from common.errors import UserError
from common.messages import ActBatch, EpisodeEvent, MessageError, ObsBatch
from common.node import RateLimitedLog
from services.recorder.config import RecorderConfig, ViewConfig

log = logging.getLogger(__name__)

WORLD = "world"


class RecordingExists(UserError, FileExistsError):
    """The file a recording would start exists: recordings are never overwritten."""


ACTION_SCHEMA = {
    "type": "object",
    "title": "vlnav.Action",
    "properties": {
        "left": {"type": "number"},
        "right": {"type": "number"},
        "seq": {"type": "integer"},
        "episode_step": {"type": "integer"},
        "policy_version": {"type": "integer"},
    },
}
INSTRUCTION_SCHEMA = {
    "type": "object",
    "title": "vlnav.Instruction",
    "properties": {
        "text": {"type": "string"},
        "episode": {"type": "integer"},
        "episode_step": {"type": "integer"},
        "target": {"type": "integer"},
        "target_name": {"type": "string"},
    },
}
EPISODE_SCHEMA = {
    "type": "object",
    "title": "vlnav.EpisodeEvent",
    "properties": {name: {} for name in messages.fields_of(EpisodeEvent)},
}


def camera_in_base_link(tilt_deg: float) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """Translation (m) and rotation (x, y, z, w) of the ego camera's optical frame in base_link.

    Mirrors common/arena.py: the camera sits at (0.042, 0, 0.05) and looks along the robot's +x pitched
    down by the tilt. Optical convention (what Foxglove projects images with): x right, y down, z forward.
    """
    t = math.radians(tilt_deg)
    x_opt = np.array([0.0, -1.0, 0.0])  # image right = robot's right
    y_opt = -np.array([math.sin(t), 0.0, math.cos(t)])  # image down
    z_opt = np.cross(x_opt, y_opt)  # viewing direction
    return (0.042, 0.0, 0.05), _quat_from_matrix(np.stack([x_opt, y_opt, z_opt], axis=1))


def _quat_from_matrix(m: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a proper rotation matrix (Shepperd's method, branch on the largest diagonal term)."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return (float(x), float(y), float(z), float(w))


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    # Level 1: a third of the time of the default for a few percent more bytes.
    Image.fromarray(image).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


@dataclass
class _EnvTrack:
    """What the view remembers about one env between observation batches."""

    episode: int = -1
    target: int = -1
    instruction: str = ""
    path: list[tuple[float, float]] = field(default_factory=list)
    steps_since_path: int = 0
    static_sent: bool = False


class View:
    """Writes the channels above for each bus message handed to :meth:`handle`, into ``context``."""

    def __init__(self, context: Any, run: str, cfg: ViewConfig = ViewConfig()) -> None:
        self.run = run
        self.cfg = cfg
        self.received: collections.Counter[str] = collections.Counter()
        """Bus messages handed in, by bus topic (/bus/obs/<w>, ...)."""
        self.written: collections.Counter[str] = collections.Counter()
        """MCAP messages logged, by channel topic."""
        self.undecodable: collections.Counter[str] = collections.Counter()
        self.episode_ends = 0
        self._tracks: dict[tuple[str, int], _EnvTrack] = {}
        self._profiles_warned: set[str] = set()
        self._limited = RateLimitedLog(log)
        self.use_context(context)

    def use_context(self, context: Any) -> None:
        """Write into a new context from now on (a new file): channels and static scene are declared again."""
        self._ctx = context
        self._channels: dict[str, Any] = {}
        self._scene_profiles: set[str] = set()
        for track in self._tracks.values():
            track.static_sent = False

    # --- entry point -----------------------------------------------------------------------------

    def handle(self, key: str, payload: bytes, recv_ns: int) -> None:
        """Record one bus sample: raw on its /bus channel, then decoded into the view channels."""
        topic = schema.bus_topic(key)
        self.received[topic] += 1
        if self.cfg.raw_bus:
            self._log(topic, "bus", schema.encode(key, payload, recv_ns), recv_ns)
        kind = topic.split("/")[2]
        if kind not in ("obs", "act", "episode"):
            return  # embeddings and policies have nothing to show beyond the raw channel
        try:
            msg = messages.decode(payload)
        except MessageError as exc:
            self.undecodable[topic] += 1
            self._limited(
                f"undecodable {topic}",
                logging.WARNING,
                "undecodable payload on %s (recorded raw, not shown): %s",
                key,
                exc,
            )
            return
        if isinstance(msg, ObsBatch):
            self._obs(msg, recv_ns)
        elif isinstance(msg, ActBatch):
            self._act(msg, recv_ns)
        elif isinstance(msg, EpisodeEvent):
            self._episode(msg, recv_ns)

    # --- per message kind ------------------------------------------------------------------------

    def _obs(self, m: ObsBatch, t: int) -> None:
        from foxglove.messages import CompressedImage, FrameTransform, FrameTransforms, Quaternion, RawImage, Vector3

        task = self._task(m.profile)
        if task is not None and m.profile not in self._scene_profiles:
            self._log("/scene", "scene", self._arena_scene(task, t), t)
            self._scene_profiles.add(m.profile)
        ts = _stamp(m.t_ns)
        cam_t, cam_q = camera_in_base_link(task.camera_tilt_deg if task is not None else 0.0)
        transforms, scene_entities = [], []
        for row in range(min(len(m.env_ids), self.cfg.max_envs_viewed)):
            env = int(m.env_ids[row])
            name = f"{m.worker}/{env}"
            track = self._tracks.setdefault((m.worker, env), _EnvTrack())
            s = m.state[row]
            base = f"{name}/base_link"
            transforms.append(
                FrameTransform(
                    timestamp=ts,
                    parent_frame_id=WORLD,
                    child_frame_id=base,
                    translation=Vector3(x=float(s[0]), y=float(s[1]), z=float(s[2])),
                    rotation=Quaternion(x=float(s[4]), y=float(s[5]), z=float(s[6]), w=float(s[3])),
                )
            )
            transforms.append(
                FrameTransform(
                    timestamp=ts,
                    parent_frame_id=base,
                    child_frame_id=f"{name}/camera",
                    translation=Vector3(x=cam_t[0], y=cam_t[1], z=cam_t[2]),
                    rotation=Quaternion(x=cam_q[0], y=cam_q[1], z=cam_q[2], w=cam_q[3]),
                )
            )
            if m.images is not None and self.cfg.images != "none":
                img = m.images[row]
                if self.cfg.images == "raw":
                    msg = RawImage(
                        timestamp=ts,
                        frame_id=f"{name}/camera",
                        width=img.shape[1],
                        height=img.shape[0],
                        encoding="rgb8",
                        step=img.shape[1] * 3,
                        data=img.tobytes(),
                    )
                    self._log(f"/env/{name}/camera", "raw_image", msg, t)
                else:
                    msg = CompressedImage(timestamp=ts, frame_id=f"{name}/camera", data=_png(img), format="png")
                    self._log(f"/env/{name}/camera", "png_image", msg, t)
            episode, target = int(m.episodes[row]), int(m.targets[row])
            new_episode = episode != track.episode
            if new_episode:
                track.episode, track.path, track.steps_since_path = episode, [], 0
            if task is not None and (new_episode or target != track.target or not track.static_sent):
                track.target = target
                scene_entities += self._env_entities(task, name, target, ts, with_robot=not track.static_sent)
                track.static_sent = True
            track.path.append((float(s[0]), float(s[1])))
            track.steps_since_path += 1
            if self.cfg.path_every_steps and track.steps_since_path >= self.cfg.path_every_steps:
                scene_entities.append(self._path_entity(name, track, task, ts))
                track.steps_since_path = 0
            text = m.instructions[row]
            if text != track.instruction:
                track.instruction = text
                target_name = task.sphere_names[target] if task is not None and target < task.num_spheres else ""
                self._log(
                    f"/env/{name}/instruction",
                    "json:instruction",
                    {
                        "text": text,
                        "episode": episode,
                        "episode_step": int(m.episode_steps[row]),
                        "target": target,
                        "target_name": target_name,
                    },
                    t,
                )
                self._log("/instructions", "log", _log_record(ts, name, text), t)
        if transforms:
            self._log("/tf", "tf", FrameTransforms(transforms=transforms), t)
        if scene_entities:
            from foxglove.messages import SceneUpdate

            self._log("/scene", "scene", SceneUpdate(entities=scene_entities), t)

    def _act(self, m: ActBatch, t: int) -> None:
        for row in range(min(len(m.env_ids), self.cfg.max_envs_viewed)):
            env = int(m.env_ids[row])
            self._log(
                f"/env/{m.worker}/{env}/action/{m.actor}",
                "json:action",
                {
                    "left": float(m.actions[row, 0]),
                    "right": float(m.actions[row, 1]),
                    "seq": m.seq,
                    "policy_version": m.policy_version,
                },
                t,
            )

    def _episode(self, m: EpisodeEvent, t: int) -> None:
        body = {name: getattr(m, name) for name in messages.fields_of(EpisodeEvent)}
        self._log("/episodes", "json:episode", body, t)
        if m.event == "end":
            self.episode_ends += 1
            text = (
                f"episode {m.episode} {m.outcome}: {m.steps} steps, return {m.ret:.2f}, "
                f"final distance {m.final_distance:.3f} m"
            )
            self._log("/instructions", "log", _log_record(_stamp(m.t_ns), f"{m.worker}/{m.env_id}", text), t)

    # --- scene -----------------------------------------------------------------------------------

    def _task(self, profile: str) -> Any:
        from common import task as task_mod

        try:
            return task_mod.get_profile(profile)
        except ValueError:
            if profile not in self._profiles_warned:
                log.warning("unknown task profile %r: no 3-D scene for it", profile)
                self._profiles_warned.add(profile)
            return None

    def _arena_scene(self, task: Any, t: int) -> Any:
        from foxglove.messages import CubePrimitive, SceneEntity, SceneUpdate, SpherePrimitive, TextPrimitive

        from common.arena import WALL_HEIGHT_M, WALL_THICKNESS_M

        h, th, wh = task.arena_half_size_m, WALL_THICKNESS_M, WALL_HEIGHT_M
        grey, wall = _color(0.5, 0.5, 0.5, 1.0), _color(0.85, 0.85, 0.8, 0.6)
        cubes = [CubePrimitive(pose=_pose(0, 0, -0.005), size=_vec(2 * h + 1.0, 2 * h + 1.0, 0.01), color=grey)]
        for x, y, sx, sy in (
            (0, h + th / 2, 2 * h + 2 * th, th),
            (0, -h - th / 2, 2 * h + 2 * th, th),
            (h + th / 2, 0, th, 2 * h),
            (-h - th / 2, 0, th, 2 * h),
        ):
            cubes.append(CubePrimitive(pose=_pose(x, y, wh / 2), size=_vec(sx, sy, wh), color=wall))
        d = 2 * task.sphere_radius_m
        spheres = [
            SpherePrimitive(pose=_pose(x, y, task.sphere_radius_m), size=_vec(d, d, d), color=_color(*rgba))
            for (x, y), rgba in zip(task.sphere_xy_m, task.sphere_rgba, strict=True)
        ]
        texts = [
            TextPrimitive(
                pose=_pose(x, y, 3 * task.sphere_radius_m),
                billboard=True,
                font_size=14.0,
                scale_invariant=True,
                color=_color(1, 1, 1, 1),
                text=f"{i}: {name}",
            )
            for i, ((x, y), name) in enumerate(zip(task.sphere_xy_m, task.sphere_names, strict=True))
        ]
        arena = SceneEntity(
            timestamp=_stamp(t), frame_id=WORLD, id=f"arena/{task.name}", cubes=cubes, spheres=spheres, texts=texts
        )
        return SceneUpdate(entities=[arena])

    def _env_entities(self, task: Any, name: str, target: int, ts: Any, with_robot: bool) -> list[Any]:
        from foxglove.messages import CubePrimitive, CylinderPrimitive, SceneEntity, TextPrimitive

        out = []
        if with_robot:
            out.append(
                SceneEntity(
                    timestamp=ts,
                    frame_id=f"{name}/base_link",
                    id=f"{name}/robot",
                    frame_locked=True,
                    cubes=[
                        CubePrimitive(
                            pose=_pose(-0.035, 0, 0.015),
                            size=_vec(0.15, 0.08, 0.05),
                            color=_color(0.15, 0.15, 0.15, 1.0),
                        ),
                        CubePrimitive(
                            pose=_pose(0.042, 0, 0.05), size=_vec(0.02, 0.03, 0.02), color=_color(0.1, 0.4, 0.1, 1.0)
                        ),
                    ],
                )
            )
        if 0 <= target < task.num_spheres:
            x, y = task.sphere_xy_m[target]
            r, g, b, _ = task.sphere_rgba[target]
            radius = task.success_radius_m
            out.append(
                SceneEntity(
                    timestamp=ts,
                    frame_id=WORLD,
                    id=f"{name}/target",
                    cylinders=[
                        CylinderPrimitive(
                            pose=_pose(x, y, 0.002),
                            size=_vec(2 * radius, 2 * radius, 0.004),
                            bottom_scale=1.0,
                            top_scale=1.0,
                            color=_color(r, g, b, 0.3),
                        )
                    ],
                    texts=[
                        TextPrimitive(
                            pose=_pose(x, y, 0.2),
                            billboard=True,
                            font_size=12.0,
                            scale_invariant=True,
                            color=_color(r, g, b, 1.0),
                            text=f"{name} target: {task.sphere_names[target]}",
                        )
                    ],
                )
            )
        return out

    def _path_entity(self, name: str, track: _EnvTrack, task: Any, ts: Any) -> Any:
        from foxglove.messages import LinePrimitive, LinePrimitiveLineType, Point3, SceneEntity

        r, g, b = (
            task.sphere_rgba[track.target][:3]
            if task is not None and 0 <= track.target < task.num_spheres
            else (1.0, 1.0, 1.0)
        )
        points = [Point3(x=x, y=y, z=0.01) for x, y in track.path]
        return SceneEntity(
            timestamp=ts,
            frame_id=WORLD,
            id=f"{name}/path",
            lines=[
                LinePrimitive(
                    type=LinePrimitiveLineType.LineStrip,
                    thickness=2.0,
                    scale_invariant=True,
                    points=points,
                    color=_color(r, g, b, 1.0),
                )
            ],
        )

    # --- channels --------------------------------------------------------------------------------

    def _log(self, topic: str, kind: str, msg: Any, t: int) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = self._declare(topic, kind)
        channel.log(msg, log_time=t)
        self.written[topic] += 1

    def _declare(self, topic: str, kind: str) -> Any:
        import foxglove
        from foxglove import channels as ch

        ctx = self._ctx
        if kind == "bus":
            return foxglove.Channel(
                topic,
                message_encoding="protobuf",
                context=ctx,
                schema=foxglove.Schema(name=schema.SCHEMA_NAME, encoding="protobuf", data=schema.file_descriptor_set()),
            )
        typed = {
            "raw_image": ch.RawImageChannel,
            "png_image": ch.CompressedImageChannel,
            "tf": ch.FrameTransformsChannel,
            "scene": ch.SceneUpdateChannel,
            "log": ch.LogChannel,
        }
        if kind in typed:
            return typed[kind](topic, context=ctx)
        json_schema = {
            "json:action": ACTION_SCHEMA,
            "json:instruction": INSTRUCTION_SCHEMA,
            "json:episode": EPISODE_SCHEMA,
        }[kind]
        return foxglove.Channel(topic, schema=json_schema, context=ctx)

    def counts(self) -> dict[str, Any]:
        return {
            "received": dict(self.received),
            "written": dict(self.written),
            "undecodable": dict(self.undecodable),
            "episode_ends": self.episode_ends,
        }


def _stamp(t_ns: int) -> Any:
    from foxglove.messages import Timestamp

    return Timestamp(sec=int(t_ns // 1_000_000_000), nsec=int(t_ns % 1_000_000_000))


def _vec(x: float, y: float, z: float) -> Any:
    from foxglove.messages import Vector3

    return Vector3(x=float(x), y=float(y), z=float(z))


def _pose(x: float, y: float, z: float) -> Any:
    from foxglove.messages import Pose, Quaternion

    return Pose(position=_vec(x, y, z), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def _color(r: float, g: float, b: float, a: float) -> Any:
    from foxglove.messages import Color

    return Color(r=float(r), g=float(g), b=float(b), a=float(a))


def _log_record(ts: Any, name: str, text: str) -> Any:
    from foxglove.messages import Log, LogLevel

    return Log(timestamp=ts, level=LogLevel.Info, message=text, name=name)


# --- files ---------------------------------------------------------------------------------------


def file_name(run: str, index: int) -> str:
    return f"{run}_{index:03d}.mcap"


class Recording(Closing):
    """A run recorded into ``<out_dir>/<run>_000.mcap``, ``_001``, ...: a new file (with its own
    foxglove.Context) when the current one reaches ``max_file_bytes`` or ``max_file_episodes`` episode ends.

    Use as a context manager; :meth:`close` finishes the file (summary, indexes, the counts as metadata).
    """

    def __init__(self, cfg: RecorderConfig, first_path: str | Path | None = None) -> None:
        self.cfg = cfg
        self._first_path = Path(first_path) if first_path is not None else None
        self.out_dir = Path(cfg.out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.files: list[Path] = []
        self.bytes_in = 0
        self._writer: Any = None
        self._episodes_at_open = 0
        self._last_flush = time.monotonic()
        self._unflushed = False
        self._since_size_check = 0
        self.view = View(None, cfg.run, cfg)
        self._open(0)

    def _open(self, index: int) -> None:
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        import foxglove

        path = self.out_dir / file_name(self.cfg.run, index)
        if index == 0 and self._first_path is not None:
            path = self._first_path
        if path.exists():
            raise RecordingExists(f"{path} exists; recordings are never overwritten (choose another --out or --run)")
        compression = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}[self.cfg.compression]
        options = MCAPWriteOptions(
            compression=compression,
            chunk_size=self.cfg.chunk_size_bytes,
            profile="vlnav",
            compression_level=self.cfg.compression_level,
            compression_threads=self.cfg.compression_threads,
        )
        ctx = foxglove.Context()
        self._writer = foxglove.open_mcap(str(path), context=ctx, writer_options=options)
        self.view.use_context(ctx)
        self.files.append(path)
        self._episodes_at_open = self.view.episode_ends
        log.info("recording run %s into %s", self.cfg.run, path)

    def write(self, key: str, payload: bytes, recv_ns: int) -> None:
        self.view.handle(key, payload, recv_ns)
        self.bytes_in += len(payload)
        self._unflushed = True
        self.tick()
        self._since_size_check += 1
        if self._rotation_due():
            self._finish()
            self._open(len(self.files))

    def tick(self) -> None:
        """Close the open chunk if it is older than flush_interval_s; call it when idle too, so that what
        arrived last is on disk (readable after a SIGKILL) even if nothing more comes."""
        now = time.monotonic()
        if self._unflushed and self.cfg.flush_interval_s and now - self._last_flush >= self.cfg.flush_interval_s:
            self._writer.flush()
            self._unflushed = False
            self._last_flush = now

    def _rotation_due(self) -> bool:
        cfg = self.cfg
        if cfg.max_file_episodes and self.view.episode_ends - self._episodes_at_open >= cfg.max_file_episodes:
            return True
        if cfg.max_file_bytes and self._since_size_check >= 32:
            self._since_size_check = 0
            return os.path.getsize(self.files[-1]) >= cfg.max_file_bytes
        return False

    def _finish(self) -> None:
        counts = self.view.counts()
        self._writer.write_metadata(
            "vlnav.recording",
            {
                "run": self.cfg.run,
                "file_index": str(len(self.files) - 1),
                "counts_total": json.dumps(counts),
                "config": json.dumps(asdict(self.cfg)),
            },
        )
        self._writer.close()
        self._writer = None
        log.info("finished %s (%.1f MB)", self.files[-1], os.path.getsize(self.files[-1]) / 1e6)

    def close(self) -> None:
        if self._writer is not None:
            self._finish()
