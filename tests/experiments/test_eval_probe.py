"""Spatial probe: placements land in the cell they claim (real MuJoCo rendering), and the table is written."""

from __future__ import annotations

import json

import numpy as np

from vlnav.common.task import get_profile
from vlnav.services.experiments import probe


def test_sphere_centre_lands_in_its_cell():
    task = get_profile("paper")
    scene = probe.Scene(task)
    rng = np.random.default_rng(0)
    size = task.image_size_px
    try:
        for cell in range(9):
            for _ in range(3):
                p = probe.place(task, cell, rng)
                mask = scene.render(p, (1, 0, 0, 1), segmentation=True)
                assert mask.sum() > 10, f"sphere not visible in cell {cell}"
                v, u = np.argwhere(mask).mean(axis=0)
                assert (int(v // (size / 3)), int(u // (size / 3))) == divmod(cell, 3)
    finally:
        scene.close()


def test_cosine_distance_and_direction_words():
    a = np.array([[1.0, 0.0], [1.0, 1.0]])
    b = np.array([[0.0, 2.0], [2.0, 2.0]])
    assert np.allclose(probe.cosine_distance(a, b), [1.0, 0.0])
    assert [probe.direction_word(c) for c in (0, 4, 8)] == ["left", "ahead", "right"]


def test_probe_with_tiny_encoder(tmp_path):
    paths = probe.run_probe("tiny-siglip", 9, 1, tmp_path)
    doc = json.loads(paths["spatial_probe_json"].read_text())
    res = doc["result"]
    assert res["is_tiny"] and res["n_images"] == 27 and len(res["per_cell"]) == 9
    assert res["same_mean"] >= 0 and res["diff_mean"] >= 0
    assert paths["spatial_probe_png"].is_file() and paths["examples_png"].is_file()
    assert "Same Cell" in paths["spatial_probe_md"].read_text()
