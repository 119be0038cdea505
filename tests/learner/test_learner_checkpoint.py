"""Checkpoints: round trip, atomic replacement, refusal of mismatched streams, policy-update blobs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vlnav.common.messages import PolicyUpdate, decode
from vlnav.services.learner.checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    check_compatible,
    from_policy_update,
    load_checkpoint,
    save_checkpoint,
    to_policy_update,
)
from vlnav.services.learner.model import BCPolicy

META = {
    "model": "tiny-siglip",
    "embedding_kind": "joint",
    "profile": "paper",
    "prompt_style": "spatial",
    "vlnav_version": "0.1.0",
    "training_data": {"n_train": 10},
    "policy_version": 3,
}


def _model(dim=12, seed=0):
    import torch

    torch.manual_seed(seed)
    m = BCPolicy(dim, (8, 8))
    m.fit_standardizer(np.random.default_rng(seed).normal(2, 3, size=(50, dim)).astype(np.float32))
    return m


def test_round_trip_keeps_weights_standardiser_and_config(tmp_path):
    m = _model()
    save_checkpoint(tmp_path / "ckpt", m, META, extra_files={"bc_loss.csv": b"epoch\n"})
    loaded, config = load_checkpoint(tmp_path / "ckpt")
    x = np.random.default_rng(5).normal(size=(7, 12)).astype(np.float32)
    assert np.array_equal(loaded.act(x), m.act(x))
    assert config["model"] == "tiny-siglip" and config["embedding_dim"] == 12
    assert config["hidden_sizes"] == [8, 8] and config["policy_version"] == 3
    on_disk = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert on_disk["training_data"] == {"n_train": 10}
    assert (tmp_path / "ckpt" / "bc_loss.csv").read_bytes() == b"epoch\n"


def test_replacement_is_whole_and_leaves_no_temporaries(tmp_path):
    save_checkpoint(tmp_path / "ckpt", _model(seed=0), META)
    second = _model(seed=1)
    save_checkpoint(tmp_path / "ckpt", second, {**META, "policy_version": 4})
    loaded, config = load_checkpoint(tmp_path / "ckpt")
    assert config["policy_version"] == 4
    x = np.ones((2, 12), np.float32)
    assert np.array_equal(loaded.act(x), second.act(x))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]


def test_refuses_to_overwrite_something_else(tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "precious.txt").write_text("x")
    with pytest.raises(CheckpointError, match="refusing"):
        save_checkpoint(tmp_path / "data", _model(), META)


def test_corrupt_or_incomplete_checkpoints_are_named(tmp_path):
    save_checkpoint(tmp_path / "ckpt", _model(), META)
    (tmp_path / "ckpt" / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="safetensors"):
        load_checkpoint(tmp_path / "ckpt")
    (tmp_path / "ckpt" / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="incomplete"):
        load_checkpoint(tmp_path / "ckpt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nowhere")


def test_mismatched_stream_is_refused_with_both_values():
    config = {**META, "embedding_dim": 12}
    check_compatible(config, "tiny-siglip", 12)
    with pytest.raises(CheckpointMismatchError, match=r"checkpoint 'tiny-siglip', stream 'tiny-clip'"):
        check_compatible(config, "tiny-clip", 12)
    with pytest.raises(CheckpointMismatchError, match=r"embedding size: checkpoint 12, stream 64"):
        check_compatible(config, "tiny-siglip", 64)


def test_policy_update_round_trip_over_the_wire_format():
    m = _model()
    msg = to_policy_update("r1", m, META)
    back = decode(msg.encode(), expect=PolicyUpdate)
    model, config = from_policy_update(back)
    assert back.version == 3 and config["model"] == "tiny-siglip"
    x = np.ones((3, 12), np.float32)
    assert np.array_equal(model.act(x), m.act(x))
    forged = PolicyUpdate(run="r1", version=9, meta=back.meta, weights=back.weights)
    with pytest.raises(CheckpointError, match="version 9"):
        from_policy_update(forged)


def _with_old_keys(config: dict) -> dict:
    """``config`` as vlnav wrote it before it spelt each concept once (encoder_model_id, task_profile)."""
    old = dict(config)
    old["encoder_model_id"] = old.pop("model")
    old["task_profile"] = old.pop("profile")
    return old


def test_a_checkpoint_written_with_the_old_keys_loads_and_is_checked_as_before(tmp_path):
    from vlnav.services.learner.facts import checkpoint_facts

    m = _model()
    save_checkpoint(tmp_path / "ckpt", m, META)
    path = tmp_path / "ckpt" / "config.json"
    path.write_text(json.dumps(_with_old_keys(json.loads(path.read_text()))))
    assert "encoder_model_id" in path.read_text() and '"model"' not in path.read_text()

    loaded, config = load_checkpoint(tmp_path / "ckpt")
    assert (config["model"], config["profile"]) == ("tiny-siglip", "paper")
    assert "encoder_model_id" not in config and "task_profile" not in config
    x = np.ones((2, 12), np.float32)
    assert np.array_equal(loaded.act(x), m.act(x))
    check_compatible(config, "tiny-siglip", 12, "joint")
    with pytest.raises(CheckpointMismatchError, match=r"checkpoint 'tiny-siglip', stream 'tiny-clip'"):
        check_compatible(config, "tiny-clip", 12)
    facts = checkpoint_facts(tmp_path / "ckpt")
    assert facts is not None and (facts["model"], facts["profile"]) == ("tiny-siglip", "paper")
    save_checkpoint(tmp_path / "again", loaded, config)  # re-saved: written with the new keys
    on_disk = json.loads((tmp_path / "again" / "config.json").read_text())
    assert on_disk["model"] == "tiny-siglip" and "encoder_model_id" not in on_disk


def test_a_policy_blob_with_the_old_keys_still_reads(tmp_path):
    from safetensors.torch import save as st_save

    from vlnav.services.learner.checkpoint import BYTES_METADATA_KEY, policy_from_bytes

    m = _model()
    new = to_policy_update("r1", m, META).meta
    tensors = {k: v.detach().contiguous() for k, v in m.state_dict().items()}
    blob = st_save(tensors, metadata={BYTES_METADATA_KEY: json.dumps(_with_old_keys(new))})
    _, config = policy_from_bytes(blob)
    assert (config["model"], config["profile"], config["policy_version"]) == ("tiny-siglip", "paper", 3)
