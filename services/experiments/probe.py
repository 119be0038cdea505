"""`vlnav probe spatial`: the paper's Table 1, spatial sensitivity of joint image-text embeddings.

The image is cut into an even 3x3 grid. Each configuration draws a reference image with one coloured sphere
in some cell and two partners with the same sphere and the same instruction: one with the sphere elsewhere in
the same cell, one in a different cell. Background, lighting and camera stay fixed (a MuJoCo scene with the
arena's floor and light), so only the sphere's position changes. The probe reports the cosine distance of
the joint embeddings (reference vs partner), mean and std for same and different cells, and the relative
difference (different - same) / same as the paper's text computes it.

Two settings (``Setting``). ``paper``: the camera 1.0 m high and the sphere anywhere in the 3x3 grid, floating
at a depth of 0.3-0.8 m, the setting vlnav first ran as the paper's Table 1. ``robot``: the camera at the robot's
own ego-camera height (read from the arena's MJCF, 0.08 m) and the sphere resting on the floor as in the task, at
a planar distance of 0.3-0.8 m; seen from there every sphere on the floor projects into the middle row, so the
cells are the three columns (left, centre, right: the side an instruction names). Each setting's relative
difference comes with a 95 % bootstrap interval over configurations (``interval``), so a figure inside its noise
says so (``resolved`` false).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from vlnav.common import arena
from vlnav.common.errors import RuntimeFailure, UserError
from vlnav.common.task import Task, get_profile, instruction

if TYPE_CHECKING:
    from vlnav.services.encoder import Encoder

log = logging.getLogger(__name__)

GRID = 3
CAMERA_HEIGHT_M = 1.0
"""The paper setting's camera stands higher than the robot's so that spheres in the bottom row can rest above the
floor."""
DEPTH_RANGE_M = (0.3, 0.8)
"""Distance of the sphere along the view axis; near enough to cover a good part of a cell at 115 deg fovy."""
BATCH = 32
BOOTSTRAP_RESAMPLES = 2000
"""Resamples of the configurations behind a relative difference's 95 % interval."""


@dataclass(frozen=True)
class Setting:
    """Where the probe camera stands and where its sphere may be."""

    name: str
    camera_height_m: float
    on_floor: bool
    """The sphere rests on the floor (the robot's view: the three columns are the cells) instead of floating
    anywhere in the 3x3 grid."""
    label: str


PAPER_SETTING = Setting(
    "paper", CAMERA_HEIGHT_M, False, "the paper's setting: camera 1.0 m high, sphere anywhere in a 3x3 grid"
)


def ego_camera_height_m(task: Task) -> float:
    """Height of the robot's ego camera above the floor with the robot at rest (from the arena's MJCF)."""
    import mujoco

    model = arena.build_model(task)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return float(data.cam_xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, arena.EGO_CAMERA)][2])


def robot_setting(task: Task) -> Setting:
    """The robot's view: the camera at the ego camera's height, the sphere on the floor."""
    h = ego_camera_height_m(task)
    return Setting(
        "robot", h, True, f"the robot's camera height ({h:.3f} m, the arena's ego camera), sphere on the floor"
    )


def settings(task: Task, names: tuple[str, ...] = ("robot", "paper")) -> list[Setting]:
    known = {"robot": lambda: robot_setting(task), "paper": lambda: PAPER_SETTING}
    bad = [n for n in names if n not in known]
    if bad:
        raise UserError(f"unknown probe setting(s) {bad}; known: {', '.join(known)}")
    return [known[n]() for n in names]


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


def scene_mjcf(task: Task, camera_height_m: float = CAMERA_HEIGHT_M) -> str:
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
    <camera name="probe" pos="0 0 {camera_height_m:.6f}" xyaxes="0 -1 0 {math.sin(t):.6f} 0 {math.cos(t):.6f}"
            fovy="{task.camera_fovy_deg}"/>
    <body name="ball" mocap="true" pos="1 0 {camera_height_m:.6f}">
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


def place(task: Task, cell: int, rng: np.random.Generator, setting: Setting = PAPER_SETTING) -> Placement:
    """A random sphere position whose centre projects inside ``cell`` (with a margin of the sphere's size),
    above the floor, at a depth drawn from DEPTH_RANGE_M (on the floor at that planar distance when
    ``setting.on_floor``: then only the column of ``cell`` is asked for)."""
    if setting.on_floor:
        return _place_on_floor(task, cell, rng, setting.camera_height_m)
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
        xyz = np.array([0.0, 0.0, setting.camera_height_m]) + depth * (forward + x_n * right + y_n * up)
        if xyz[2] >= task.sphere_radius_m:
            return Placement(cell, float(u), float(v), (float(xyz[0]), float(xyz[1]), float(xyz[2])))
    raise ProbeError(f"no sphere position above the floor projects into cell {cell}")


def _place_on_floor(task: Task, cell: int, rng: np.random.Generator, height_m: float) -> Placement:
    size = task.image_size_px
    cell_px = size / GRID
    col = cell % GRID
    right, up, forward = camera_axes(task)
    tan_half = math.tan(math.radians(task.camera_fovy_deg) / 2.0)
    cam = np.array([0.0, 0.0, height_m])
    r = task.sphere_radius_m
    for _ in range(10000):
        dist = rng.uniform(*DEPTH_RANGE_M)
        theta = rng.uniform(-1.2, 1.2)  # beyond the 57.5 deg half field of view; rejected below
        xyz = np.array([dist * math.cos(theta), dist * math.sin(theta), r])
        rel = xyz - cam
        z_c = float(rel @ forward)
        if z_c <= r:
            continue
        u = size / 2.0 + float(rel @ right) / z_c / tan_half * (size / 2.0)
        v = size / 2.0 - float(rel @ up) / z_c / tan_half * (size / 2.0)
        margin = min(r / (z_c * tan_half) * (size / 2.0), cell_px / 2.0 - 1.0)
        if col * cell_px + margin <= u <= (col + 1) * cell_px - margin and margin <= v <= size - margin:
            row = min(GRID - 1, int(v // cell_px))
            return Placement(row * GRID + col, u, v, (float(xyz[0]), float(xyz[1]), float(xyz[2])))
    raise ProbeError(f"no sphere position on the floor projects into column {col}")


def direction_word(cell: int) -> str:
    """The spatial instruction's word for a cell's column."""
    return ("left", "ahead", "right")[cell % GRID]


class Scene:
    """The probe scene and an offscreen renderer (segmentation too, for tests)."""

    def __init__(self, task: Task, setting: Setting = PAPER_SETTING) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco

        self._mujoco = mujoco
        self.task = task
        self.model = mujoco.MjModel.from_xml_string(scene_mjcf(task, setting.camera_height_m))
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


def make_configs(task: Task, n: int, seed: int, setting: Setting = PAPER_SETTING) -> list[dict[str, Any]]:
    """n configurations: sphere colour, reference, same-cell and different-cell placements, instruction.

    On the floor the cells are the columns: the reference and its same-cell partner share a column, the
    different-cell partner is in another column."""
    rng = np.random.default_rng([seed, 0x5EA])
    cells = [GRID + c for c in range(GRID)] if setting.on_floor else list(range(GRID * GRID))
    out = []
    for i in range(n):
        color = int(rng.integers(task.num_spheres))
        cell = cells[i % len(cells)]  # every cell equally often as the reference
        other = int(rng.choice([c for c in cells if c != cell]))
        text = instruction(task.with_overrides(prompt_style="spatial"), task.sphere_names[color], direction_word(cell))
        out.append(
            {
                "color": color,
                "ref": place(task, cell, rng, setting),
                "same": place(task, cell, rng, setting),
                "diff": place(task, other, rng, setting),
                "text": text,
            }
        )
    return out


def interval(same: np.ndarray, diff: np.ndarray, seed: int) -> tuple[float, float]:
    """95 % bootstrap interval (percentile, resampling configurations) of (mean diff - mean same) / mean same."""
    rng = np.random.default_rng([seed, 0xB007])
    idx = rng.integers(len(same), size=(BOOTSTRAP_RESAMPLES, len(same)))
    s, d = same[idx].mean(axis=1), diff[idx].mean(axis=1)
    rel = (d - s) / np.maximum(s, 1e-12)
    lo, hi = np.percentile(rel, [2.5, 97.5])
    return float(lo), float(hi)


def cosine_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return 1.0 - np.sum(a * b, axis=1)


def measure(
    encoder: Encoder, task: Task, n_configs: int, seed: int, setting: Setting = PAPER_SETTING
) -> dict[str, Any]:
    """Run the probe with an encoder that has ``encode(images, texts)`` (joint kind)."""
    configs = make_configs(task, n_configs, seed, setting)
    scene = Scene(task, setting)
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
    rel = (diff_mean - same_mean) / same_mean if same_mean > 0 else None
    ci = interval(same, diff, seed) if n_configs > 1 and same_mean > 0 else None
    return {
        "setting": setting.name,
        "setting_label": setting.label,
        "camera_height_m": setting.camera_height_m,
        "relative_difference_ci95": None if ci is None else list(ci),
        "resolved": ci is not None and (ci[0] > 0 or ci[1] < 0),
        "same_mean": same_mean,
        "same_std": float(same.std(ddof=1)) if n_configs > 1 else 0.0,
        "diff_mean": diff_mean,
        "diff_std": float(diff.std(ddof=1)) if n_configs > 1 else 0.0,
        "relative_difference": rel,
        "n_configs": n_configs,
        "n_images": 3 * n_configs,
        "per_cell": per_cell,
        "same_lower_fraction": float(np.mean(same < diff)),
        "images": images,
    }


def run_probe(model: str, n_configs: int, seed: int, out: Path, profile: str = "paper") -> dict[str, Path]:
    """Load ``model``, measure both settings, write spatial_probe.{md,json,png} and contact sheets of examples.

    The Table 1 figures of the report (the evaluator's write_spatial_probe) are the paper's setting, the one the paper's
    rows are comparable with; the md and JSON add both settings with their 95 % intervals (``settings``), the
    robot's camera height first."""
    from vlnav.services.encoder import ModelUnavailableError, load_encoder
    from vlnav.services.evaluator import write_spatial_probe

    if n_configs < 2:
        raise UserError(f"--configs must be at least 2 (a std needs two), got {n_configs}")
    task = get_profile(profile)
    try:
        encoder = load_encoder(model, embedding_kind="joint")
    except (ModelUnavailableError, ValueError, OSError) as exc:
        raise UserError(f"cannot load encoder {model!r}: {exc}") from None
    by_setting, images = {}, {}
    for setting in settings(task):
        res = measure(encoder, task, n_configs, seed, setting)
        images[setting.name] = res.pop("images")
        by_setting[setting.name] = res
    result = {
        "model": encoder.model,
        "is_tiny": bool(encoder.is_tiny),
        "family": encoder.family,
        "profile": profile,
        "seed": seed,
        "depth_range_m": list(DEPTH_RANGE_M),
        **by_setting["paper"],
        "settings": by_setting,
    }
    paths = write_spatial_probe(out, result)
    md = paths["spatial_probe_md"]
    md.write_text(md.read_text().rstrip("\n") + "\n\n" + settings_markdown(by_setting) + "\n")
    paths["examples_png"] = _contact_sheet(Path(out) / "spatial_probe_examples.png", images["paper"])
    paths["robot_examples_png"] = _contact_sheet(Path(out) / "spatial_probe_robot_examples.png", images["robot"])
    return paths


def settings_markdown(by_setting: dict[str, dict[str, Any]]) -> str:
    """The settings' table: same and different cell, relative difference and its 95 % bootstrap interval."""
    lines = [
        "## Both settings, with 95 % intervals",
        "",
        "Interval: percentile bootstrap over configurations. `robot`: the cells are the three columns (every "
        "sphere on the floor projects into the middle row).",
        "",
        "| setting | camera height | same cell | different cell | relative difference | 95 % interval | configurations |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in by_setting.items():
        ci = r["relative_difference_ci95"]
        rel = r["relative_difference"]
        lines.append(
            f"| {name}: {r['setting_label']} | {r['camera_height_m']:.3f} m | {r['same_mean']:.4f} ± {r['same_std']:.4f} "
            f"| {r['diff_mean']:.4f} ± {r['diff_std']:.4f} | {'n/a' if rel is None else f'{100 * rel:+.1f} %'} | "
            f"{'n/a' if ci is None else f'[{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}] %'}"
            f"{'' if r['resolved'] else ' (includes 0)'} | {r['n_configs']} |"
        )
    return "\n".join(lines)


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
