"""`vlnav probe spatial`: the paper's Table 1, spatial sensitivity of joint image-text embeddings.

The image is cut into an even 3x3 grid. Each configuration draws a reference image with one coloured sphere
in some cell and two partners with the same sphere and the same instruction: one with the sphere elsewhere in
the same cell, one in a different cell. Background, lighting and camera stay fixed (a MuJoCo scene with the
arena's floor and light), so only the sphere's position changes. The probe reports the cosine distance of
the joint embeddings (reference vs partner), mean and std for same and different cells, and the relative
difference (different - same) / same as the paper's text computes it.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common import arena
from common.errors import RuntimeFailure, UserError
from common.task import Task, get_profile, instruction

log = logging.getLogger(__name__)

GRID = 3
CAMERA_HEIGHT_M = 1.0
"""The probe camera stands higher than the robot's so that spheres in the bottom row can rest above the floor."""
DEPTH_RANGE_M = (0.3, 0.8)
"""Distance of the sphere along the view axis; near enough to cover a good part of a cell at 115 deg fovy."""
BATCH = 32


class ProbeError(RuntimeFailure):
    """The probe could not run (rendering failed); the message says why."""


@dataclass(frozen=True)
class Placement:
    """A sphere position chosen so that its centre projects into one grid cell."""

    cell: int
    """Row-major cell index 0..8 (0 = top left)."""
    u_px: float
    v_px: float
    xyz_m: tuple[float, float, float]


def scene_mjcf(task: Task) -> str:
    """One camera, the arena's floor and light, one movable (mocap) sphere."""
    t = math.radians(task.camera_tilt_deg)
    size = task.image_size_px
    return f"""<mujoco model="vlnav_probe">
  <visual>
    <global offwidth="{size}" offheight="{size}"/>
    <quality offsamples="{task.render_msaa_samples}"/>
{arena.HEADLIGHT_XML}
  </visual>
  <asset>
{arena.LOOK_ASSETS_XML}
  </asset>
  <worldbody>
{arena.sun_xml(False)}
    <geom name="floor" type="plane" size="5 5 0.05" material="floor"/>
    <camera name="probe" pos="0 0 {CAMERA_HEIGHT_M}" xyaxes="0 -1 0 {math.sin(t):.6f} 0 {math.cos(t):.6f}"
            fovy="{task.camera_fovy_deg}"/>
    <body name="ball" mocap="true" pos="1 0 {CAMERA_HEIGHT_M}">
      <geom name="ball" type="sphere" size="{task.sphere_radius_m}" contype="0" conaffinity="0" rgba="1 0 0 1"/>
    </body>
  </worldbody>
</mujoco>"""


def camera_axes(task: Task) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World directions of image right, image up and the view axis of the probe camera."""
    t = math.radians(task.camera_tilt_deg)
    right = np.array([0.0, -1.0, 0.0])
    up = np.array([math.sin(t), 0.0, math.cos(t)])
    forward = -np.cross(right, up)
    return right, up, forward


def place(task: Task, cell: int, rng: np.random.Generator) -> Placement:
    """A random sphere position whose centre projects inside ``cell`` (with a margin of the sphere's size),
    above the floor, at a depth drawn from DEPTH_RANGE_M."""
    size = task.image_size_px
    cell_px = size / GRID
    row, col = divmod(cell, GRID)
    right, up, forward = camera_axes(task)
    tan_half = math.tan(math.radians(task.camera_fovy_deg) / 2.0)
    for _ in range(1000):
        depth = rng.uniform(*DEPTH_RANGE_M)
        radius_px = task.sphere_radius_m / (depth * tan_half) * (size / 2.0)
        margin = min(radius_px, cell_px / 2.0 - 1.0)
        u = rng.uniform(col * cell_px + margin, (col + 1) * cell_px - margin)
        v = rng.uniform(row * cell_px + margin, (row + 1) * cell_px - margin)
        x_n = (u - size / 2.0) / (size / 2.0) * tan_half
        y_n = -(v - size / 2.0) / (size / 2.0) * tan_half
        xyz = np.array([0.0, 0.0, CAMERA_HEIGHT_M]) + depth * (forward + x_n * right + y_n * up)
        if xyz[2] >= task.sphere_radius_m:
            return Placement(cell, float(u), float(v), (float(xyz[0]), float(xyz[1]), float(xyz[2])))
    raise ProbeError(f"no sphere position above the floor projects into cell {cell}")


def direction_word(cell: int) -> str:
    """The spatial instruction's word for a cell's column."""
    return ("left", "ahead", "right")[cell % GRID]


class Scene:
    """The probe scene and an offscreen renderer (segmentation too, for tests)."""

    def __init__(self, task: Task) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco

        self._mujoco = mujoco
        self.task = task
        self.model = mujoco.MjModel.from_xml_string(scene_mjcf(task))
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, task.image_size_px, task.image_size_px)
        self._geom = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "ball")

    def render(self, p: Placement, rgba: tuple[float, ...], segmentation: bool = False) -> np.ndarray:
        self.data.mocap_pos[0] = p.xyz_m
        self.model.geom_rgba[self._geom] = rgba
        self._mujoco.mj_forward(self.model, self.data)
        if segmentation:
            self.renderer.enable_segmentation_rendering()
        self.renderer.update_scene(self.data, camera="probe")
        img = self.renderer.render().copy()
        if segmentation:
            self.renderer.disable_segmentation_rendering()
            return img[..., 0] == self._geom  # mask of the sphere's pixels
        return img

    def close(self) -> None:
        self.renderer.close()


def make_configs(task: Task, n: int, seed: int) -> list[dict[str, Any]]:
    """n configurations: sphere colour, reference, same-cell and different-cell placements, instruction."""
    rng = np.random.default_rng([seed, 0x5EA])
    out = []
    for i in range(n):
        color = int(rng.integers(task.num_spheres))
        cell = i % (GRID * GRID)  # every cell equally often as the reference
        other = int(rng.choice([c for c in range(GRID * GRID) if c != cell]))
        text = instruction(task.with_overrides(prompt_style="spatial"), task.sphere_names[color], direction_word(cell))
        out.append(
            {
                "color": color,
                "ref": place(task, cell, rng),
                "same": place(task, cell, rng),
                "diff": place(task, other, rng),
                "text": text,
            }
        )
    return out


def cosine_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return 1.0 - np.sum(a * b, axis=1)


def measure(encoder, task: Task, n_configs: int, seed: int) -> dict[str, Any]:
    """Run the probe with an encoder that has ``encode(images, texts)`` (joint kind)."""
    configs = make_configs(task, n_configs, seed)
    scene = Scene(task)
    try:
        images = {
            role: np.stack([scene.render(c[role], task.sphere_rgba[c["color"]]) for c in configs])
            for role in ("ref", "same", "diff")
        }
    finally:
        scene.close()
    texts = [c["text"] for c in configs]
    emb = {
        role: np.concatenate(
            [encoder.encode(images[role][i : i + BATCH], texts[i : i + BATCH]) for i in range(0, n_configs, BATCH)]
        )
        for role in images
    }
    same = cosine_distance(emb["ref"], emb["same"])
    diff = cosine_distance(emb["ref"], emb["diff"])
    per_cell = {}
    for cell in range(GRID * GRID):
        rows = [i for i, c in enumerate(configs) if c["ref"].cell == cell]
        if rows:
            per_cell[f"r{cell // GRID}c{cell % GRID}"] = {
                "n": len(rows),
                "same_mean": float(same[rows].mean()),
                "diff_mean": float(diff[rows].mean()),
            }
    same_mean, diff_mean = float(same.mean()), float(diff.mean())
    return {
        "same_mean": same_mean,
        "same_std": float(same.std(ddof=1)) if n_configs > 1 else 0.0,
        "diff_mean": diff_mean,
        "diff_std": float(diff.std(ddof=1)) if n_configs > 1 else 0.0,
        "relative_difference": (diff_mean - same_mean) / same_mean if same_mean > 0 else None,
        "n_configs": n_configs,
        "n_images": 3 * n_configs,
        "per_cell": per_cell,
        "same_lower_fraction": float(np.mean(same < diff)),
        "images": images,
    }


def run_probe(model: str, n_configs: int, seed: int, out: Path, profile: str = "paper") -> dict[str, Path]:
    """Load ``model``, measure, write spatial_probe.{md,json,png} and a contact sheet of example images."""
    from services.encoder.backends import ModelUnavailableError, load_encoder
    from services.evaluator import report

    if n_configs < 2:
        raise UserError(f"--configs must be at least 2 (a std needs two), got {n_configs}")
    task = get_profile(profile)
    try:
        encoder = load_encoder(model, kind="joint")
    except (ModelUnavailableError, ValueError, OSError) as exc:
        raise UserError(f"cannot load encoder {model!r}: {exc}") from None
    res = measure(encoder, task, n_configs, seed)
    images = res.pop("images")
    result = {
        "model": encoder.model_id,
        "is_tiny": bool(encoder.is_tiny),
        "family": encoder.family,
        "profile": profile,
        "seed": seed,
        "camera_height_m": CAMERA_HEIGHT_M,
        "depth_range_m": list(DEPTH_RANGE_M),
        **res,
    }
    paths = report.write_spatial_probe(out, result)
    paths["examples_png"] = _contact_sheet(Path(out) / "spatial_probe_examples.png", images)
    return paths


def _contact_sheet(path: Path, images: dict[str, np.ndarray], n: int = 4) -> Path:
    """The first n configurations: reference, same cell, different cell, with the 3x3 grid drawn."""
    from matplotlib.figure import Figure

    n = min(n, len(images["ref"]))
    fig = Figure(figsize=(7.5, 2.5 * n), layout="constrained")
    axes = fig.subplots(n, 3, squeeze=False)
    for i in range(n):
        for j, role in enumerate(("ref", "same", "diff")):
            ax = axes[i][j]
            img = images[role][i]
            ax.imshow(img)
            for k in (1, 2):
                ax.axvline(k * img.shape[1] / GRID, color="white", lw=0.8)
                ax.axhline(k * img.shape[0] / GRID, color="white", lw=0.8)
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title({"ref": "reference", "same": "same cell", "diff": "different cell"}[role])
    fig.savefig(path, dpi=80)
    return path
