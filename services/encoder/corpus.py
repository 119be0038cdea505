"""The pretraining corpus: ego-camera frames rendered in the real MuJoCo arena, with what is in view.

Each frame is the robot's camera (common.arena's model, the task's camera, rendered at the task's image size
and resized to the model's input exactly as the encoder service resizes: torch bicubic with antialias on
uint8), stored with the privileged facts its captions are made from: for every sphere its visible pixels (a
segmentation render, so occlusion and the image border count), planar distance, bearing and the task's
direction word. Poses cover the whole arena: most face a sphere (at a bearing that puts it left, ahead, right
or half out of the frame) from a distance drawn over the arena's range, the rest look anywhere, so frames with
no sphere in view occur too. Training and held-out frames come from separate random streams of the seed.

A corpus is a function of its :class:`CorpusSpec`; it is rendered once and cached as an ``.npz`` named by the
spec's fingerprint, so recipe experiments reuse it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlnav.common import arena
from vlnav.common.task import Task, get_profile
from vlnav.common.task import direction as direction_word

log = logging.getLogger(__name__)

CORPUS_VERSION = 1
"""Bump when anything below changes what a corpus holds, so cached corpora are rendered again."""
SIDES = ("left", "ahead", "right")
"""Side index stored per sphere: the task's direction word of the sphere from the robot's pose."""
FACING_FRACTION = 0.8
"""Share of poses that face a chosen sphere (the rest look in a uniform direction anywhere)."""
FACING_SPREAD_DEG = 70.0
"""A facing pose turns away from its sphere by up to this much: beyond the 57.5 deg half field of view, so the
sphere is sometimes half out of the frame or out of view."""
CLEARANCE_M = 0.15
"""No pose closer than this to a sphere's centre (the camera would sit inside it)."""
WALL_MARGIN_M = 0.1


@dataclass(frozen=True)
class CorpusSpec:
    """What determines a corpus (its cache key)."""

    frames: int
    """Training frames."""
    eval_frames: int
    """Held-out frames (a separate random stream)."""
    image_size_px: int
    """Side of the stored images: the model's input."""
    seed: int
    profiles: tuple[str, ...] = ("paper", "reference")
    """Task profiles whose arenas the frames alternate between (they differ in sphere size)."""

    def fingerprint(self) -> str:
        blob = json.dumps({**dataclasses.asdict(self), "version": CORPUS_VERSION}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass
class Corpus:
    """Frames and facts, split into training and held-out parts (``part``)."""

    images: np.ndarray
    """uint8 [N, S, S, 3] at the model's input size."""
    pixels: np.ndarray
    """float32 [N, K]: visible pixels of each sphere, counted at the model's input size."""
    distance_m: np.ndarray
    """float32 [N, K]: planar distance robot -> sphere centre."""
    bearing_deg: np.ndarray
    """float32 [N, K]: bearing of the sphere from the heading, + = left."""
    side: np.ndarray
    """int8 [N, K]: index into SIDES by the task's direction rule."""
    profile: np.ndarray
    """int8 [N]: index into ``profiles``."""
    pose: np.ndarray
    """float32 [N, 3]: x, y, yaw."""
    heldout: np.ndarray
    """bool [N]."""
    colours: tuple[str, ...]
    profiles: tuple[str, ...]

    def part(self, heldout: bool) -> Corpus:
        rows = np.flatnonzero(self.heldout == heldout)
        arrays = {
            f.name: getattr(self, f.name)[rows]
            for f in dataclasses.fields(self)
            if f.name not in ("colours", "profiles")
        }
        return Corpus(**arrays, colours=self.colours, profiles=self.profiles)

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def save(self, path: Path) -> None:
        arrays = {
            f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("colours", "profiles")
        }
        tmp = path.with_name(path.name + f".tmp-{os.getpid()}.npz")
        np.savez(tmp, **arrays, colours=np.array(self.colours), profiles=np.array(self.profiles))
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path) -> Corpus:
        with np.load(path) as z:
            arrays = {f.name: z[f.name] for f in dataclasses.fields(cls) if f.name not in ("colours", "profiles")}
            return cls(
                **arrays,
                colours=tuple(str(c) for c in z["colours"]),
                profiles=tuple(str(p) for p in z["profiles"]),
            )


def corpus_dir() -> Path:
    from vlnav.services.encoder.tiny import model_cache_dir

    return model_cache_dir().parent / "corpora"


def load_or_render(spec: CorpusSpec, path: Path | None = None, progress: Callable[[str], None] | None = None) -> Corpus:
    """The corpus of ``spec`` from its cache file (``path`` or the default under the model cache's parent),
    rendered and written there first if it is missing."""
    path = path or corpus_dir() / f"corpus-{spec.fingerprint()}.npz"
    if path.exists():
        log.info("corpus from cache %s", path)
        return Corpus.load(path)
    corpus = render(spec, progress)
    path.parent.mkdir(parents=True, exist_ok=True)
    corpus.save(path)
    log.info("corpus written to %s", path)
    return corpus


# --- poses ---------------------------------------------------------------------------------------------------


def sample_poses(task: Task, n: int, rng: np.random.Generator) -> np.ndarray:
    """float64 [n, 3] robot poses (x, y, yaw) over the whole arena (see the module docstring)."""
    spheres = np.asarray(task.sphere_xy_m, dtype=np.float64)
    lim = task.arena_half_size_m - WALL_MARGIN_M
    out = np.empty((n, 3))
    for i in range(n):
        while True:
            if rng.random() < FACING_FRACTION:
                k = int(rng.integers(len(spheres)))
                # Distance uniform over the arena's range: near spheres are as common as far ones.
                dist = rng.uniform(CLEARANCE_M + 0.05, 2.0 * lim)
                theta = rng.uniform(-math.pi, math.pi)
                xy = spheres[k] + dist * np.array([math.cos(theta), math.sin(theta)])
                bearing = math.atan2(*(spheres[k] - xy)[::-1])
                yaw = bearing + math.radians(rng.uniform(-FACING_SPREAD_DEG, FACING_SPREAD_DEG))
            else:
                xy = rng.uniform(-lim, lim, size=2)
                yaw = rng.uniform(-math.pi, math.pi)
            if np.all(np.abs(xy) <= lim) and np.min(np.linalg.norm(spheres - xy, axis=1)) >= CLEARANCE_M:
                break
        out[i] = (xy[0], xy[1], math.atan2(math.sin(yaw), math.cos(yaw)))
    return out


# --- rendering -----------------------------------------------------------------------------------------------


class EgoCamera:
    """The arena of ``task`` with its robot placed by hand, rendered from the ego camera (RGB and segmentation)."""

    def __init__(self, task: Task) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco

        self._mujoco = mujoco
        self.task = task
        self.model = arena.build_model(task)
        self.data = mujoco.MjData(self.model)
        size = task.image_size_px
        self.model.vis.global_.offwidth = self.model.vis.global_.offheight = size
        self.renderer = mujoco.Renderer(self.model, size, size)
        self._root = self.model.jnt_qposadr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, "root")]
        self._cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, arena.EGO_CAMERA)
        self.sphere_geoms = np.array(
            [
                mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, arena.sphere_geom_name(i))
                for i in range(task.num_spheres)
            ]
        )

    def render(self, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """RGB uint8 [S, S, 3] at the task's size, and each sphere's visible pixel count there."""
        q = self._root
        self.data.qpos[q : q + 3] = (x, y, arena.ROBOT_REST_Z_M)
        self.data.qpos[q + 3 : q + 7] = (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))
        self._mujoco.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, camera=self._cam)
        rgb = self.renderer.render().copy()
        self.renderer.enable_segmentation_rendering()
        try:
            self.renderer.update_scene(self.data, camera=self._cam)
            seg = self.renderer.render()
        finally:
            self.renderer.disable_segmentation_rendering()
        geom_pixels = seg[..., 0][seg[..., 1] == int(self._mujoco.mjtObj.mjOBJ_GEOM)]
        counts = np.bincount(geom_pixels, minlength=self.model.ngeom)
        return rgb, counts[self.sphere_geoms].astype(np.float64)

    def close(self) -> None:
        self.renderer.close()


def resize(images: np.ndarray, size: int) -> np.ndarray:
    """[N, H, W, 3] uint8 -> [N, size, size, 3] uint8 the way the encoder's torch preprocessing resizes on a CPU."""
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2)
    if x.shape[2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bicubic", antialias=True, align_corners=False)
    return x.permute(0, 2, 3, 1).contiguous().numpy()


def facts(task: Task, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per sphere: planar distance, bearing (deg, + = left) and side index (task's direction rule)."""
    x, y, yaw = (float(v) for v in pose)
    spheres = np.asarray(task.sphere_xy_m, dtype=np.float64)
    d = spheres - (x, y)
    dist = np.linalg.norm(d, axis=1)
    bearing = np.degrees(np.arctan2(d[:, 1], d[:, 0]) - yaw)
    bearing = (bearing + 180.0) % 360.0 - 180.0
    side = np.array([SIDES.index(direction_word(task, (x, y), yaw, s)) for s in spheres], dtype=np.int8)
    return dist, bearing, side


def render(spec: CorpusSpec, progress: Callable[[str], None] | None = None) -> Corpus:
    """Render the training and held-out frames of ``spec``."""
    tasks = [get_profile(p) for p in spec.profiles]
    colours = tasks[0].sphere_names
    if any(t.sphere_names != colours for t in tasks):
        raise ValueError(f"profiles {spec.profiles} name their spheres differently")
    cams = [EgoCamera(t) for t in tasks]
    parts: list[dict[str, np.ndarray]] = []
    t0 = time.monotonic()
    done, total = 0, spec.frames + spec.eval_frames
    try:
        for heldout, n in ((False, spec.frames), (True, spec.eval_frames)):
            rng = np.random.default_rng([spec.seed, int(heldout), 0xC0])
            profile = np.arange(n) % len(tasks)
            poses = np.empty((n, 3))
            for p, task in enumerate(tasks):
                rows = np.flatnonzero(profile == p)
                poses[rows] = sample_poses(task, len(rows), rng)
            k = len(colours)
            out: dict[str, np.ndarray] = {
                "images": np.empty((n, spec.image_size_px, spec.image_size_px, 3), np.uint8),
                "pixels": np.empty((n, k), np.float32),
                "distance_m": np.empty((n, k), np.float32),
                "bearing_deg": np.empty((n, k), np.float32),
                "side": np.empty((n, k), np.int8),
                "profile": profile.astype(np.int8),
                "pose": poses.astype(np.float32),
                "heldout": np.full(n, heldout),
            }
            chunk = 64
            for start in range(0, n, chunk):
                stop = min(start + chunk, n)
                raw = []
                for i in range(start, stop):
                    cam = cams[profile[i]]
                    rgb, counts = cam.render(*poses[i])
                    raw.append(rgb)
                    scale = (spec.image_size_px / cam.task.image_size_px) ** 2
                    out["pixels"][i] = counts * scale
                    out["distance_m"][i], out["bearing_deg"][i], out["side"][i] = facts(cam.task, poses[i])
                out["images"][start:stop] = resize(np.stack(raw), spec.image_size_px)
                done += stop - start
                if progress is not None and (stop == n or (start // chunk) % 16 == 0):
                    rate = done / max(time.monotonic() - t0, 1e-9)
                    progress(f"render {done}/{total} frames ({rate:.0f}/s)")
            parts.append(out)
    finally:
        for cam in cams:
            cam.close()
    merged = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
    return Corpus(**merged, colours=tuple(colours), profiles=tuple(spec.profiles))


def describe(corpus: Corpus, min_pixels: float) -> dict[str, Any]:
    """Counts that say what the frames show (for the model card)."""
    visible = corpus.pixels >= min_pixels
    n_vis = visible.sum(axis=1)
    nearest = np.where(visible, corpus.distance_m, np.inf).argmin(axis=1)
    nearest_px = corpus.pixels[np.arange(len(corpus)), nearest][n_vis > 0]
    return {
        "frames": len(corpus),
        "no_sphere_in_view": float(np.mean(n_vis == 0)),
        "mean_spheres_in_view": float(n_vis.mean()),
        "median_nearest_pixels": float(np.median(nearest_px)) if len(nearest_px) else 0.0,
    }
