"""`vlnav export npz`: a real recording written as the .npz `vlnav learner train` reads; training on the file
and on the recording itself sees the same rows (the data fingerprint) and records the same task facts."""

from __future__ import annotations

import json

import numpy as np
from vlnav_testing import record_demos, vlnav

from vlnav.common import dataset
from vlnav.services.learner import load_checkpoint


def test_export_npz_is_what_learner_train_reads(tmp_path):
    rec = record_demos(tmp_path / "rec", run="npz", prompt_style="color-only", episodes=3, max_steps=30)
    out = tmp_path / "demos.npz"
    doc = json.loads(vlnav("export", "npz", str(rec), "--out", str(out)).stdout)
    demos = dataset.load([rec])
    with np.load(out, allow_pickle=False) as z:
        np.testing.assert_array_equal(z["emb"], demos.emb)
        np.testing.assert_array_equal(z["actions"], demos.actions)
        np.testing.assert_array_equal(z["episodes"], demos.episodes)
        assert (str(z["model"]), str(z["embedding_kind"])) == ("tiny-siglip", "joint")
        assert (str(z["profile"]), str(z["prompt_style"]), str(z["instruction_update"])) == (
            "paper",
            "color-only",
            "episode",
        )
    assert doc["rows"] == len(demos) and doc["episodes"] == 3

    configs = {}
    for name, data in (("from-npz", out), ("from-mcap", rec)):
        vlnav("learner", "train", "--data", str(data), "--out", str(tmp_path / name), "--epochs", "2", "--no-progress")
        configs[name] = load_checkpoint(tmp_path / name)[1]
    a, b = configs["from-npz"], configs["from-mcap"]
    for key in ("model", "embedding_kind", "profile", "prompt_style", "instruction_update"):
        assert a[key] == b[key], key
    assert a["prompt_style"] == "color-only"
    assert a["training_data"]["n_train"] == b["training_data"]["n_train"]
    fingerprints = [c["training_data"]["data_sha256"] for c in (a, b)]
    assert fingerprints[0] and fingerprints[0] == fingerprints[1]


def test_export_never_replaces_a_file_without_overwrite(tmp_path):
    rec = record_demos(tmp_path / "rec", run="ow", episodes=1, max_steps=10)
    out = tmp_path / "demos.npz"
    out.write_bytes(b"keep me")
    proc = vlnav("export", "npz", str(rec), "--out", str(out), check=False)
    assert proc.returncode == 2 and "--overwrite" in proc.stderr and out.read_bytes() == b"keep me"
    vlnav("export", "npz", str(rec), "--out", str(out), "--overwrite")
    with np.load(out) as z:
        assert z["emb"].shape[0] == z["actions"].shape[0] > 0
