"""The side metrics (services/encoder/side_metrics.py, services/experiments/probe.py) can fail: each is fed a stand-in
model that lacks the property it measures and one that has it, and must tell them apart. The stand-ins are
plain functions of the input, so what each metric reads is visible in the test."""

from __future__ import annotations

import hashlib
from types import SimpleNamespace

import numpy as np
import pytest

from vlnav.common.task import get_profile
from vlnav.services.encoder import side_metrics
from vlnav.services.experiments import probe


def _text_vectors(words_seen: set[str]):
    """A text tower that hears only ``words_seen``: texts differing in other words get one vector."""

    def text(texts: list[str]) -> np.ndarray:
        out = []
        for t in texts:
            kept = " ".join(w for w in t.lower().replace(".", " ").split() if w in words_seen)
            digest = hashlib.sha256(kept.encode()).digest()
            out.append(np.frombuffer(digest, dtype=np.uint8).astype(np.float32) - 127.5)
        return np.stack(out)

    return text


COLOURS = set(get_profile("paper").sphere_names)


def test_the_text_distance_is_zero_where_the_tower_cannot_hear_the_side() -> None:
    deaf = side_metrics.text_side_distance(_text_vectors(COLOURS | {"ahead", "straight"}))
    assert deaf["pairs"]["left-right"]["min"] == pytest.approx(0.0, abs=1e-6)
    assert deaf["worst_pair"] == "left-right" and deaf["min"] == pytest.approx(0.0, abs=1e-6)
    # The mean over the three pairs, the old figure, hides it: left-ahead and right-ahead stay apart.
    assert deaf["pairs"]["left-ahead"]["min"] > 0.1
    hearing = side_metrics.text_side_distance(_text_vectors(COLOURS | {"left", "right", "ahead", "straight"}))
    assert hearing["min"] > 0.1, hearing["pairs"]


def _image_features(mirror_invariant: bool):
    def image(frames: np.ndarray) -> np.ndarray:
        x = frames.astype(np.float32).mean(axis=3)  # [N, H, W]
        left, right = x[:, :, : x.shape[2] // 2].mean(axis=(1, 2)), x[:, :, x.shape[2] // 2 :].mean(axis=(1, 2))
        if mirror_invariant:
            feats = np.stack([left + right, np.abs(left - right), x.mean(axis=(1, 2))], axis=1)
        else:
            feats = np.stack([left, right, left - right], axis=1)
        feats = feats + 1e-3
        return feats / np.linalg.norm(feats, axis=1, keepdims=True)

    return image


def test_the_mirror_difference_reads_zero_for_a_mirror_blind_embedding() -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (24, 16, 16, 3), dtype=np.uint8)
    frames[:12, :, :8] = 255  # a bright left half on some frames
    blind = side_metrics.mirror_difference(_image_features(True), frames, seed=0)
    seeing = side_metrics.mirror_difference(_image_features(False), frames, seed=0)
    assert blind["mean"] == pytest.approx(0.0, abs=1e-6) and blind["spread"] > 0
    assert seeing["mean"] > 0.05 and seeing["relative"] > 0.1, seeing


def test_the_side_probe_finds_a_side_that_is_there_and_not_one_that_is_not() -> None:
    rng = np.random.default_rng(1)
    n, k = 200, 5
    sides = rng.integers(0, 3, (n, k))
    held = SimpleNamespace(
        colours=tuple(get_profile("paper").sphere_names),
        pixels=np.full((n, k), 50.0, np.float32),
        bearing_deg=np.zeros((n, k), np.float32),
    )
    noise = rng.standard_normal((n, 8))
    there = np.concatenate([np.eye(3)[sides[:, 0]] * 3.0, noise], axis=1)  # colour 0's side is in the embedding
    found = side_metrics.side_probe(there, held, seed=0, labels=sides)
    assert found["per_colour"][held.colours[0]]["accuracy"] > 0.95
    # The others' sides are not in it: their probes stay near chance, and the minimum (not the mean) says so.
    assert found["min"] < 0.6 and found["worst_colour"] != held.colours[0]
    assert all(v["frames"] == n for v in found["per_colour"].values())


def test_the_spatial_interval_says_when_a_difference_is_noise() -> None:
    rng = np.random.default_rng(2)
    same = rng.uniform(0.1, 0.2, 300)
    lo, hi = probe.interval(same, rng.permutation(same), seed=0)
    assert lo < 0 < hi  # no effect: the interval includes 0
    lo, hi = probe.interval(same, same * 1.5, seed=0)
    assert 0.4 < lo <= hi < 0.6


def test_the_robot_setting_puts_the_camera_at_the_ego_height_and_the_sphere_in_its_column() -> None:
    task = get_profile("paper")
    robot = probe.robot_setting(task)
    assert 0.02 < robot.camera_height_m < 0.2 and robot.on_floor  # the arena's ego camera, not the paper's 1.0 m
    rng = np.random.default_rng(3)
    cell_px = task.image_size_px / probe.GRID
    for cell in (probe.GRID, probe.GRID + 1, probe.GRID + 2):
        p = probe.place(task, cell, rng, robot)
        assert int(p.u_px // cell_px) == cell % probe.GRID and p.xyz_m[2] == pytest.approx(task.sphere_radius_m)


def _figures(cos_lr: float, mirror: float, side: float, probe_min: float, colour: float):
    metrics = {"side": side, "colour": colour}
    sides = {
        "text_side_distance": {"pairs": {"left-right": {"min": 1.0 - cos_lr}}},
        "mirror": {"mean": mirror},
        "side_probe": {"min": probe_min},
    }
    return metrics, sides


def test_the_gates_pass_a_model_that_meets_each_and_name_what_another_misses() -> None:
    good = side_metrics.check_gates(*_figures(0.5, 0.3, 0.92, 0.96, 0.93))
    assert side_metrics.gates_met(good) and "all 5 met" in side_metrics.gates_line(good)
    # The kept sim-siglip's figures (docs/encoder.md): it meets only the colour gate.
    kept = side_metrics.check_gates(*_figures(0.999999, 0.040, 0.422, 0.783, 0.934))
    assert [g["met"] for g in kept] == [False, False, False, False, True]
    assert "1 of 5 met" in side_metrics.gates_line(
        kept
    ) and "not fit to be made the default" in side_metrics.gates_line(kept)
    # A figure that could not be measured is not met.
    unmeasured = side_metrics.check_gates(*_figures(0.5, 0.3, 0.92, None, 0.93))
    assert not side_metrics.gates_met(unmeasured)
    assert "| side probe, the smallest over colours | n/a | >= 0.95 | **no** |" in side_metrics.format_gates(unmeasured)
