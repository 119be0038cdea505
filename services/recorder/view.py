"""Turns bus messages into Foxglove channels (:class:`View`); recorder/writer.py puts them in rotating MCAP files.

A :class:`View` writes into one ``foxglove.Context``: whatever sinks that context has (an MCAP file, a
WebSocket server) get the channels. Topics are grouped by lifetime, so that a viewer that seeks (and then
restores only the latest message of each topic) finds everything again. ``<w>`` is the worker id and
``<i>`` the env id, both taken from the bus key and the batch rows, never from other payload fields:

* ``/bus/obs/<w>``, ``/bus/emb/<w>``, ``/bus/act/<actor>/<w>``, ``/bus/episode/<w>``, ``/bus/policy``:
  every bus payload byte for byte in a ``vlnav.BusMessage`` protobuf (common/recording_schema.py).
* ``/arena`` (latched): foxglove.SceneUpdate, per env world its floor and its arena (walls, labelled spheres),
  two entities (scene.py ``arena_entities`` says why).
* ``/env/<w>/<i>/tf``: foxglove.FrameTransforms, the whole chain world -> ``<w>/<i>/world`` (the env's own
  world, offset on a grid) -> ``<w>/<i>/base_link`` -> ``<w>/<i>/camera`` (optical frame).
* ``/env/<w>/<i>/scene``: foxglove.SceneUpdate, that env's robot, target disc with its label and path,
  always all three together.
* ``/env/<w>/<i>/calibration`` (latched): foxglove.CameraCalibration of the ego camera.
* ``/env/<w>/<i>/camera``: foxglove.RawImage rgb8 (or CompressedImage png), frame ``<w>/<i>/camera``.
* ``/env/<w>/<i>/instruction`` (JSON, on change); ``/env/<w>/<i>/action/<actor>`` (JSON, every action).
* ``/episodes`` (JSON episode starts and ends), ``/log`` (foxglove.Log: instructions, episode ends and
  what was kept out), ``/rejected`` (JSON: each bus message kept out of the per-env channels, and why).

"Latched" channels are written when something new appears, again at the start of each file and of each chunk
(the recording closes chunks itself, every ``chunk_size_bytes`` of data and every ``flush_interval_s``), and
at least every :data:`LATCH_EVERY_NS` of log time (live viewers that join late).
"""

from __future__ import annotations

import collections
import io
import itertools
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlnav.common import keys, messages
from vlnav.common import recording_schema as schema
from vlnav.common.messages import ActBatch, EmbBatch, EpisodeEvent, MessageError, ObsBatch, PolicyUpdate
from vlnav.common.node import RateLimitedLog
from vlnav.services.recorder.config import ViewConfig
from vlnav.services.recorder.scene import (
    EnvTrack,
    arena_entities,
    camera_in_base_link,
    focal_length_px,
    log_record,
    path_entity,
    quat,
    robot_entity,
    stamp,
    target_entity,
    vec,
)
from vlnav.services.recorder.schemas import JSON_SCHEMAS

log = logging.getLogger(__name__)

WORLD = "world"
ENV_SPACING_M = 20.0
"""Distance between neighbouring env worlds (envs along x, workers along -y): far enough that a 3-D view
of one env's arena shows no other env."""
LATCH_EVERY_NS = 1_000_000_000
"""Latched channels are re-sent at least this often (log time), for seeks and for live viewers joining."""
SEQS_KEPT = 4096
"""Observation batches remembered per worker to check the action batches that answer them."""
HELD_ACTS = 256
"""Action and embedding batches that arrived before their observation batch, held until it comes (then
checked)."""


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    # Level 1: a third of the time of the default for a few percent more bytes.
    Image.fromarray(image).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


@dataclass
class _Batch:
    """What an action batch is checked against: the recorded observation batch it answers."""

    driver: str
    rows: dict[int, tuple[int, int]]
    """env_id -> (episode, episode_step)."""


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
        self.rejected: collections.Counter[str] = collections.Counter()
        """Bus messages kept out of the per-env channels, by reason."""
        self.episode_ends = 0
        """Distinct episode ends (a repeated end event counts once)."""
        self.latched = 0
        """How many times the latched channels were re-sent."""
        self.bytes_written = 0
        """About how many bytes went into the context so far (payloads, images, a guess for the rest)."""
        self._tracks: dict[tuple[str, int], EnvTrack] = {}
        self._workers: dict[str, int] = {}
        self._batches: dict[str, collections.OrderedDict[int, _Batch]] = {}
        self._max_seq: dict[str, int] = {}
        self._acts_seen: collections.OrderedDict[tuple[str, str, int], None] = collections.OrderedDict()
        self._actors: dict[str, bool] = {}
        """Actor -> whether it drove any batch: what the file's action channels hold (``actions_note``)."""
        self._held: collections.OrderedDict[tuple[str, int, int], tuple[str, ActBatch | EmbBatch, int]] = (
            collections.OrderedDict()
        )
        """(worker, seq, arrival number) -> (key, answer, receive time): each answer held, none in place of
        another (a forged one must not displace the real one), checked in arrival order."""
        self._arrivals = itertools.count()
        self._events_seen: set[tuple[str, int, int, str]] = set()
        self.rows: collections.Counter[tuple[str, str, int]] = collections.Counter()
        """(stream, worker, episode) -> rows written: ``obs``, ``emb`` and ``act/<actor>`` rows, each step of
        an episode once (what the drain barrier checks; resent and duplicate batches count once)."""
        self.episode_events: set[tuple[str, int, str]] = set()
        """(worker, episode, start|end) of every episode event written."""
        self.policy_version = -1
        """The newest policy version written (-1: none)."""
        self._embs_seen: collections.OrderedDict[tuple[str, int], None] = collections.OrderedDict()
        self.tasks: dict[str, dict[str, str | None]] = {}
        """Per sim worker: its task profile and instruction rule, as its episode events state them."""
        self._profiles_warned: set[str] = set()
        self._limited = RateLimitedLog(log)
        self._cam_cache: dict[str, Any] = {}
        self._arena_dirty = False
        self.use_context(context)

    def use_context(self, context: Any) -> None:
        """Write into a new context from now on (a new file): channels are declared again and the first
        message re-sends everything known (arena, calibrations, each env's scene and transforms), so each
        file opens on its own."""
        self._ctx = context
        self._channels: dict[str, Any] = {}
        self._fresh = True
        self._latch_due = True
        self._last_latch_ns = -(2**62)

    def latch_soon(self) -> None:
        """Re-send the latched channels with the next message (the recording has just closed a chunk)."""
        self._latch_due = True

    # --- entry point -----------------------------------------------------------------------------

    def handle(self, key: str, payload: bytes, recv_ns: int) -> None:
        """Record one bus sample: raw on its /bus channel, then decoded into the view channels."""
        topic = schema.bus_topic(key)
        self.received[topic] += 1
        self.bytes_written += len(payload) + 64
        if self._fresh and not self._tracks:
            self._fresh = False  # nothing known yet: what comes is written as it comes
        if self._tracks and (self._fresh or self._latch_due or recv_ns - self._last_latch_ns >= LATCH_EVERY_NS):
            self._latch(recv_ns)
        if self.cfg.raw_bus:
            self._log(topic, "bus", schema.encode(key, payload, recv_ns), recv_ns)
        try:
            run, kind, rest = keys.parse(key)
        except ValueError:
            return
        if kind in ("emb", "policy"):
            self._count_only(key, run, kind, rest, payload, recv_ns)
            return  # embeddings and policies have nothing to show beyond the raw channel
        if kind not in ("obs", "act", "episode"):
            return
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
            self._reject(key, "undecodable", str(exc), -1, recv_ns)
            return
        mismatch = _key_mismatch(run, kind, rest, msg)
        if mismatch:
            self._reject(key, "key_mismatch", mismatch, getattr(msg, "seq", -1), recv_ns)
            return
        worker = rest[-1] if kind == "act" else rest[0]
        if isinstance(msg, ObsBatch):
            self._obs(key, worker, msg, recv_ns)
        elif isinstance(msg, ActBatch):
            self._act(key, worker, rest[0], msg, recv_ns)
        elif isinstance(msg, EpisodeEvent):
            self._episode(key, worker, msg, recv_ns)

    def finish(self) -> None:
        """Before a file is closed: action batches still waiting for an observation batch never got one."""
        if self._held and self._tracks and self._latch_due:
            self._latch(next(iter(self._held.values()))[2])
        while self._held:
            _, (key, m, t) = self._held.popitem(last=False)
            self._reject(key, "unknown_batch", f"seq {m.seq} was never observed", m.seq, t)

    # --- per message kind ------------------------------------------------------------------------

    def _obs(self, key: str, worker: str, m: ObsBatch, t: int) -> None:
        batches = self._batches.setdefault(worker, collections.OrderedDict())
        if m.seq in batches:
            # The sim publishes a batch again when its answer is late: shown once, like the sim applies it once.
            self._reject(key, "resent", f"observation batch seq {m.seq} again", m.seq, t)
            return
        batches[m.seq] = _Batch(
            m.driver,
            {int(e): (int(ep), int(st)) for e, ep, st in zip(m.env_ids, m.episodes, m.episode_steps, strict=True)},
        )
        while len(batches) > SEQS_KEPT:
            batches.popitem(last=False)
        self._max_seq[worker] = max(self._max_seq.get(worker, -1), m.seq)
        for ep in m.episodes:
            self.rows[("obs", worker, int(ep))] += 1
        task = self._task(m.profile)
        if task is not None:
            self._show_obs(worker, m, task, t)
        for held_key in [k for k in self._held if k[0] == worker and k[1] == m.seq]:
            key2, answer, t2 = self._held.pop(held_key)
            if isinstance(answer, EmbBatch):
                self._emb(key2, worker, answer, t2)
            else:
                self._act(key2, worker, answer.actor, answer, t2)

    def _show_obs(self, worker: str, m: ObsBatch, task: Any, t: int) -> None:
        from foxglove.messages import CompressedImage, RawImage

        ts = stamp(m.t_ns)
        rows = [r for r, e in enumerate(m.env_ids) if int(e) < self.cfg.max_envs_viewed]
        tracks = [self._track(worker, int(m.env_ids[r]), task, t) for r in rows]
        if self._arena_dirty:
            self._log_arena(t)
        for row, track in zip(rows, tracks, strict=True):
            name = track.name
            s = m.state[row]
            track.pose = (
                (float(s[0]), float(s[1]), float(s[2])),
                (float(s[4]), float(s[5]), float(s[6]), float(s[3])),
            )
            track.pose_ns = m.t_ns
            self._log_tf(track, t)
            episode, target = int(m.episodes[row]), int(m.targets[row])
            scene_due = episode != track.episode or target != track.target
            if scene_due:
                track.episode, track.target, track.path, track.steps_since_path = episode, target, [], 0
            track.path.append((float(s[0]), float(s[1])))
            track.steps_since_path += 1
            if self.cfg.path_every_steps and track.steps_since_path >= self.cfg.path_every_steps:
                scene_due = True
            if scene_due:
                self._log_scene(track, t)
            if m.images is not None and self.cfg.images != "none":
                img = m.images[row]
                size = (int(img.shape[1]), int(img.shape[0]))
                if track.image_size != size:
                    track.image_size = size
                    self._log_calibration(track, t)
                if self._ctx is None:  # counting only (a resumed recording): no copy, no PNG to throw away
                    pass
                elif self.cfg.images == "raw":
                    msg = RawImage(
                        timestamp=ts,
                        frame_id=f"{name}/camera",
                        width=size[0],
                        height=size[1],
                        encoding="rgb8",
                        step=size[0] * 3,
                        data=img.tobytes(),
                    )
                    self._log(f"/env/{name}/camera", "raw_image", msg, t)
                else:
                    png = CompressedImage(timestamp=ts, frame_id=f"{name}/camera", data=_png(img), format="png")
                    self._log(f"/env/{name}/camera", "png_image", png, t)
                self.bytes_written += img.nbytes
            text = m.instructions[row]
            if text != track.instruction:
                track.instruction = text
                target_name = task.sphere_names[target] if 0 <= target < task.num_spheres else ""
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
                self._log("/log", "log", log_record(ts, name, text), t)

    def _answered(self, key: str, worker: str, m: ActBatch | EmbBatch, t: int) -> _Batch | None:
        """The observation batch that ``m`` answers, if it answers it whole (every env id of it, no other; for
        an embedding batch, each row's episode and step too); else None, with ``m`` held (its observation
        batch may still be on its way) or rejected. A refused answer never counts in place of the real one."""
        batches: Mapping[int, _Batch] = self._batches.get(worker, {})
        batch = batches.get(m.seq)
        if batch is None:
            if m.seq > self._max_seq.get(worker, -1):
                # Its observation batch may still be on its way (another route through the mesh): hold it.
                self._held[(worker, m.seq, next(self._arrivals))] = (key, m, t)
                while len(self._held) > HELD_ACTS:
                    _, (k, old, t_old) = self._held.popitem(last=False)
                    self._reject(k, "unknown_batch", f"seq {old.seq} was never observed", old.seq, t_old)
                return None
            self._reject(key, "unknown_batch", f"seq {m.seq} of {worker} was never observed (or long ago)", m.seq, t)
            return None
        ids = [int(e) for e in m.env_ids]
        if len(ids) != len(batch.rows) or set(ids) != set(batch.rows):
            self._reject(
                key, "env_ids_mismatch", f"env_ids {ids[:16]} for batch rows {list(batch.rows)[:16]}", m.seq, t
            )
            return None
        if isinstance(m, EmbBatch):
            rows = [(int(ep), int(st)) for ep, st in zip(m.episodes, m.episode_steps, strict=True)]
            if rows != [batch.rows[e] for e in ids]:
                self._reject(key, "rows_mismatch", f"episodes and steps {rows[:8]} are not batch {m.seq}'s", m.seq, t)
                return None
        return batch

    def _emb(self, key: str, worker: str, m: EmbBatch, t: int) -> None:
        """Count an embedding batch's rows for the drain barrier: nothing of it is shown beyond the raw channel."""
        seen = (worker, m.seq)
        if seen in self._embs_seen:  # a batch re-published to another replica is encoded twice
            return
        if self._answered(key, worker, m, t) is None:
            return
        self._embs_seen[seen] = None
        while len(self._embs_seen) > SEQS_KEPT * 4:
            self._embs_seen.popitem(last=False)
        for ep in m.episodes:
            self.rows[("emb", worker, int(ep))] += 1

    def _act(self, key: str, worker: str, actor: str, m: ActBatch, t: int) -> None:
        batch = self._answered(key, worker, m, t)
        if batch is None:
            return
        ids = [int(e) for e in m.env_ids]
        seen = (worker, actor, m.seq)
        if seen in self._acts_seen:
            self._reject(key, "duplicate", f"{actor} answered seq {m.seq} again", m.seq, t)
            return
        self._acts_seen[seen] = None
        while len(self._acts_seen) > SEQS_KEPT * 4:
            self._acts_seen.popitem(last=False)
        driving = actor == batch.driver
        self._actors[actor] = self._actors.get(actor, False) or driving
        stream = f"act/{actor}"
        for episode, _step in batch.rows.values():
            self.rows[(stream, worker, episode)] += 1
        for row, env in enumerate(ids):
            if env >= self.cfg.max_envs_viewed:
                continue
            episode, step = batch.rows[env]
            self._log(
                f"/env/{worker}/{env}/action/{actor}",
                "json:action",
                {
                    "left": float(m.actions[row, 0]),
                    "right": float(m.actions[row, 1]),
                    "seq": m.seq,
                    "episode": episode,
                    "episode_step": step,
                    "policy_version": m.policy_version,
                    "driving": driving,
                },
                t,
            )

    def _episode(self, key: str, worker: str, m: EpisodeEvent, t: int) -> None:
        seen = (worker, m.env_id, m.episode, m.event)
        if seen in self._events_seen:
            self._reject(key, f"duplicate_{m.event}", f"episode {m.episode} env {m.env_id} {m.event} again", -1, t)
            return
        self._events_seen.add(seen)
        self.episode_events.add((worker, m.episode, m.event))
        self.tasks[worker] = {"profile": m.profile, "instruction_update": m.instruction_update}
        body = {name: getattr(m, name) for name in messages.fields_of(EpisodeEvent)}
        self._log("/episodes", "json:episode", {k: v for k, v in body.items() if v is not None}, t)
        name = f"{worker}/{m.env_id}"
        if m.event == "end":
            self.episode_ends += 1
            text = (
                f"episode {m.episode} {m.outcome}: {m.steps} steps, return {m.ret:.2f}, "
                f"final distance {m.final_distance:.3f} m"
            )
            self._log("/log", "log", log_record(stamp(m.t_ns), name, text), t)
            return
        task = self._task(m.profile)
        if task is None or m.env_id >= self.cfg.max_envs_viewed:
            return
        # A start comes before the episode's first observation: the scene shows the new target (and, for an
        # env not seen yet, the robot at its start pose) from the first moment on.
        track = self._track(worker, m.env_id, task, t)
        if self._arena_dirty:
            self._log_arena(t)
        track.episode, track.target, track.path, track.steps_since_path = m.episode, m.target, [], 0
        if track.pose is None:
            from vlnav.common.arena import ROBOT_REST_Z_M

            x, y, yaw = m.start_pose
            track.pose = ((x, y, ROBOT_REST_Z_M), (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)))
            track.pose_ns = m.t_ns
            self._log_tf(track, t)
        self._log_scene(track, t)

    def _count_only(self, key: str, run: str, kind: str, rest: list[str], payload: bytes, t: int) -> None:
        """Embedding rows and policy versions, for the drain barrier only: nothing is shown of them, and one
        that does not decode (or contradicts its key, or answers no observation batch whole) is left
        uncounted, still recorded raw."""
        expect: type[EmbBatch] | type[PolicyUpdate] = EmbBatch if kind == "emb" else PolicyUpdate
        try:
            msg = messages.decode(payload, expect=expect)
        except MessageError:
            return
        if msg.run != run:
            return
        if isinstance(msg, PolicyUpdate):
            self.policy_version = max(self.policy_version, msg.version)
            return
        if not rest or msg.worker != rest[0]:
            return
        self._emb(key, rest[0], msg, t)

    def missing(self, episodes: Any, streams: Any, policy_version: int | None) -> list[str]:
        """What of a flush request (common/drain.py: FlushRequest) is not written yet, one line each."""
        out = []
        for worker, episode, steps in episodes:
            for event in ("start", "end"):
                if (worker, episode, event) not in self.episode_events:
                    out.append(f"{worker} episode {episode}: no {event} event")
            for stream in streams:
                n = self.rows[(stream, worker, episode)]
                if n < steps:
                    out.append(f"{worker} episode {episode}: {n}/{steps} {stream} rows")
        if policy_version is not None and self.policy_version < policy_version:
            out.append(f"policy version {policy_version} (newest written: {self.policy_version})")
        return out

    def unwritten(self, check: Any, streams: Any) -> dict[str, list[Any]]:
        """What of a worker's check (common/drain.py: Check) is not written: observation batches lacking
        themselves or any stream's answer (``seqs``), and episode events (``events``)."""
        w = check.worker
        batches: Mapping[int, _Batch] = self._batches.get(w, {})
        acts = [s.split("/", 1)[1] for s in streams if s.startswith("act/")]

        def whole(seq: int) -> bool:
            if seq not in batches or ("emb" in streams and (w, seq) not in self._embs_seen):
                return False
            return all((w, actor, seq) in self._acts_seen for actor in acts)

        return {
            "seqs": [s for s in range(check.first_seq, check.last_seq + 1) if not whole(s)],
            "events": [[ep, ev] for ep, ev in check.events if (w, ep, ev) not in self.episode_events],
        }

    def _reject(self, key: str, reason: str, detail: str, seq: int, t: int) -> None:
        """Keep a message out of the per-env channels; its raw copy stays on its /bus channel, marked here."""
        self.rejected[reason] += 1
        topic = schema.bus_topic(key)
        self._log(
            "/rejected",
            "json:rejected",
            {"key": key, "topic": topic, "reason": reason, "detail": detail, "seq": int(seq), "recv_ns": int(t)},
            t,
        )
        if reason != "resent":  # a late answer is routine; the rest say something is wrong
            from foxglove.messages import Log, LogLevel

            self._log(
                "/log",
                "log",
                Log(timestamp=stamp(t), level=LogLevel.Warning, message=f"{reason}: {detail}", name=key),
                t,
            )

    # --- scene -----------------------------------------------------------------------------------

    def _task(self, profile: str) -> Any:
        from vlnav.common import task as task_mod

        try:
            return task_mod.get_profile(profile)
        except ValueError:
            if profile not in self._profiles_warned:
                log.warning("unknown task profile %r: no 3-D scene for it", profile)
                self._profiles_warned.add(profile)
            return None

    def _track(self, worker: str, env: int, task: Any, t: int) -> EnvTrack:
        track = self._tracks.get((worker, env))
        if track is None:
            k = self._workers.setdefault(worker, len(self._workers))
            track = self._tracks[(worker, env)] = EnvTrack(
                f"{worker}/{env}", (env * ENV_SPACING_M, -k * ENV_SPACING_M), task
            )
            self._arena_dirty = True  # the latest /arena message must hold every env's arena
        return track

    def _latch(self, t: int) -> None:
        """Re-send the latched channels; in a fresh file, also each env's scene and last transforms."""
        fresh, self._fresh = self._fresh, False
        self._log_arena(t)
        for track in self._tracks.values():
            if track.image_size is not None and self.cfg.images != "none":
                self._log_calibration(track, t)
            if fresh:
                if track.pose is not None:
                    self._log_tf(track, t)
                self._log_scene(track, t)
        self.latched += 1

    def _log_arena(self, t: int) -> None:
        from foxglove.messages import SceneUpdate

        entities = [e for tr in self._tracks.values() for e in arena_entities(tr.task, tr.name, stamp(t))]
        self._log("/arena", "scene", SceneUpdate(entities=entities), t)
        self._arena_dirty = False
        self._latch_due = False
        self._last_latch_ns = t

    def _log_tf(self, track: EnvTrack, t: int) -> None:
        from foxglove.messages import FrameTransform, FrameTransforms

        assert track.pose is not None
        ts = stamp(track.pose_ns)
        name = track.name
        cam_t, cam_q = self._camera_mount(track.task)
        (x, y, z), q = track.pose
        ox, oy = track.origin
        tfs = FrameTransforms(
            transforms=[
                FrameTransform(
                    timestamp=ts,
                    parent_frame_id=WORLD,
                    child_frame_id=f"{name}/world",
                    translation=vec(ox, oy, 0.0),
                    rotation=quat(0.0, 0.0, 0.0, 1.0),
                ),
                FrameTransform(
                    timestamp=ts,
                    parent_frame_id=f"{name}/world",
                    child_frame_id=f"{name}/base_link",
                    translation=vec(x, y, z),
                    rotation=quat(*q),
                ),
                FrameTransform(
                    timestamp=ts,
                    parent_frame_id=f"{name}/base_link",
                    child_frame_id=f"{name}/camera",
                    translation=vec(*cam_t),
                    rotation=quat(*cam_q),
                ),
            ]
        )
        self._log(f"/env/{name}/tf", "tf", tfs, t)

    def _camera_mount(self, task: Any) -> Any:
        mount = self._cam_cache.get(task.name)
        if mount is None:
            mount = self._cam_cache[task.name] = camera_in_base_link(task.camera_tilt_deg)
        return mount

    def _log_calibration(self, track: EnvTrack, t: int) -> None:
        from foxglove.messages import CameraCalibration

        assert track.image_size is not None
        w, h = track.image_size
        f = focal_length_px(h, track.task.camera_fovy_deg)
        cx, cy = w / 2.0, h / 2.0
        msg = CameraCalibration(
            timestamp=stamp(t),
            frame_id=f"{track.name}/camera",
            width=w,
            height=h,
            distortion_model="plumb_bob",
            D=[0.0] * 5,
            K=[f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0],
            R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            P=[f, 0.0, cx, 0.0, 0.0, f, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        )
        self._log(f"/env/{track.name}/calibration", "calibration", msg, t)

    def _log_scene(self, track: EnvTrack, t: int) -> None:
        """The env's robot, target and path in one message: the latest one alone is the whole env."""
        from foxglove.messages import SceneUpdate

        ts = stamp(t)
        entities = [robot_entity(track.name, ts)]
        target = target_entity(track, ts)
        if target is not None:
            entities.append(target)
        if track.path:
            entities.append(path_entity(track, ts))
        self._log(f"/env/{track.name}/scene", "scene", SceneUpdate(entities=entities), t)
        track.steps_since_path = 0

    # --- channels --------------------------------------------------------------------------------

    def _log(self, topic: str, kind: str, msg: Any, t: int) -> None:
        if self._ctx is None:  # counting only: a resumed recording reading back the files already written
            return
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = self._declare(topic, kind)
        channel.log(msg, log_time=t)
        self.written[topic] += 1
        self.bytes_written += 200  # a view message (transforms, scene, JSON) without its image bytes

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
            "calibration": ch.CameraCalibrationChannel,
            "log": ch.LogChannel,
        }
        if kind in typed:
            return typed[kind](topic, context=ctx)
        return foxglove.Channel(topic, schema=JSON_SCHEMAS[kind], context=ctx)

    def forget_counts(self) -> None:
        """Zero what this process received and wrote (the per-file metadata counts), keeping what the drain
        barrier checks (rows, episode events, seen batches, policy version)."""
        for counter in (self.received, self.written, self.undecodable, self.rejected):
            counter.clear()
        self.latched = self.bytes_written = 0

    def camera_note(self) -> str:
        """What this recording holds of the ego camera, for a viewer whose camera panel is empty (issue 35)."""
        if not self._tracks:
            return "no env was recorded"
        if self.cfg.images == "none":
            return "none: recorded with --images none (no /env/<w>/<i>/camera or calibration channel)"
        seen = sum(1 for t in self._tracks.values() if t.image_size is not None)
        if not seen:
            return (
                "none: the sims ran in state mode (their observation batches carry the privileged state, no image), "
                "so there is no /env/<w>/<i>/camera or calibration channel; the 3-D panel, the instruction, the "
                "actions and the episodes are all there"
            )
        return f"the ego camera of {seen} of {len(self._tracks)} envs (/env/<w>/<i>/camera and calibration)"

    def actions_note(self) -> str:
        """Which actors' actions the file holds, so a layout series that names another actor reads as absent by
        design (a demonstration has no student, an evaluation no expert), not as lost data."""
        if not self._actors:
            return "none: no actor answered in this file"
        named = ", ".join(f"{a} ({'driving' if d else 'labelling only'})" for a, d in sorted(self._actors.items()))
        return f"{named} on /env/<w>/<i>/action/<actor>; no other actor answered in this file"

    def counts(self) -> dict[str, Any]:
        return {
            "received": dict(self.received),
            "written": dict(self.written),
            "undecodable": dict(self.undecodable),
            "rejected": dict(self.rejected),
            "episode_ends": self.episode_ends,
        }


def _key_mismatch(run: str, kind: str, rest: list[str], msg: Any) -> str:
    """Why ``msg``'s own run/worker/actor fields disagree with the key it came on ('' if they agree)."""
    want = {"run": run}
    if kind == "act" and len(rest) == 2:
        want.update(actor=rest[0], worker=rest[1])
    elif kind in ("obs", "episode") and rest:
        want["worker"] = rest[0]
    else:
        return f"a {kind} key needs its worker chunk, got {'/'.join(rest)!r}"
    wrong = [f"{k} {getattr(msg, k)!r} (key: {v!r})" for k, v in want.items() if getattr(msg, k, v) != v]
    return ("payload says " + ", ".join(wrong)) if wrong else ""
