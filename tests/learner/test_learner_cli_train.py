"""`vlnav learner train` as a process: from .npz arrays and from MCAP recordings, to a loadable checkpoint."""

from __future__ import annotations

import csv
import subprocess
import sys
import time

import numpy as np
from vlnav_testing import emb_batch, episode_event, obs_batch

from vlnav.common import keys
from vlnav.common.messages import ActBatch
from vlnav.services.bench.learner import synthetic
from vlnav.services.learner.checkpoint import load_checkpoint

VLNAV = [sys.executable, "-m", "vlnav.services"]


def _train(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*VLNAV, "learner", "train", "--no-progress", "--threads", "1", *args],
        capture_output=True,
        text=True,
        timeout=240,
    )


def test_train_from_npz_writes_a_checkpoint_with_curves(tmp_path):
    X, Y, episodes = synthetic(1500, 8, seed=2, steps_per_episode=30)
    np.savez(tmp_path / "demos.npz", emb=X, actions=Y, episodes=episodes, model=np.array("tiny-clip"))
    proc = _train(
        "--data",
        str(tmp_path),
        "--out",
        str(tmp_path / "ckpt"),
        "--epochs",
        "12",
        "--hidden",
        "64,64",
        "--batch-size",
        "64",
    )
    assert proc.returncode == 0, proc.stderr
    model, config = load_checkpoint(tmp_path / "ckpt")
    assert config["model"] == "tiny-clip" and config["embedding_dim"] == 8
    assert config["hidden_sizes"] == [64, 64] and config["standardize"] is True
    summary = config["training_data"]
    assert summary["n_train"] + summary["n_val"] == 1500 and summary["n_val_episodes"] == 5
    assert summary["val_loss"] < 0.2 * float(np.var(Y))
    assert len(list(csv.DictReader((tmp_path / "ckpt" / "bc_loss.csv").open()))) == 12
    assert (tmp_path / "ckpt" / "bc_loss.png").stat().st_size > 1000
    assert np.abs(model.act(X[:10]) - Y[:10]).mean() < 0.2


def test_train_refuses_data_without_an_encoder_name(tmp_path):
    X, Y, episodes = synthetic(100, 4)
    np.savez(tmp_path / "d.npz", emb=X, actions=Y, episodes=episodes)
    proc = _train("--data", str(tmp_path / "d.npz"), "--out", str(tmp_path / "ckpt"), "--epochs", "1")
    assert proc.returncode == 2 and "pass --model" in proc.stderr
    proc = _train("--data", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "ckpt"))
    assert proc.returncode == 2 and "does not exist" in proc.stderr
    # a destination that could not be replaced is refused before training, not after
    proc = _train("--data", str(tmp_path / "d.npz"), "--out", str(tmp_path), "--encoder-model", "m")
    assert proc.returncode == 2 and "refusing to replace" in proc.stderr


def test_an_npz_names_its_embedding_kind_and_an_old_export_with_kind_still_reads(tmp_path):
    from vlnav.services.learner import data as data_mod

    X, Y, episodes = synthetic(60, 4)
    np.savez(tmp_path / "new.npz", emb=X, actions=Y, episodes=episodes, model="m", embedding_kind="text")
    np.savez(tmp_path / "old.npz", emb=X, actions=Y, episodes=episodes, model="m", kind="image")  # before one spelling
    assert data_mod.load([tmp_path / "new.npz"]).embedding_kind == "text"
    assert data_mod.load([tmp_path / "old.npz"]).embedding_kind == "image"


def test_train_from_an_mcap_recording(tmp_path):
    from vlnav.services.recorder import RecorderConfig, Recording

    run, envs, dim = "bc-rec", 4, 8
    X, Y, _ = synthetic(60 * envs, dim, seed=4)
    with Recording(RecorderConfig(run=run, out_dir=str(tmp_path / "rec"))) as rec:
        for seq in range(60):
            rows = slice(seq * envs, (seq + 1) * envs)
            ids = np.arange(envs)
            episodes = (seq // 20) * envs + ids  # 12 episodes of 20 steps
            steps = np.full(envs, seq % 20)
            e = emb_batch("w0", seq, ids, X[rows], run=run, model="tiny-siglip", episodes=episodes, episode_steps=steps)
            a = ActBatch(
                run=run, worker="w0", seq=seq, actor="expert", env_ids=ids[::-1].copy(), actions=Y[rows][::-1].copy()
            )  # rows in another order: joined by env id
            o = obs_batch("w0", seq, ids, run=run, episodes=episodes, episode_steps=steps, state=np.zeros((envs, 17)))
            rec.write(keys.obs(run, "w0", "e0"), o.encode(), time.time_ns())
            rec.write(keys.emb(run, "w0"), e.encode(), time.time_ns())
            rec.write(keys.act(run, "expert", "w0"), a.encode(), time.time_ns())
            if seq % 20 == 19:
                for env, ep in zip(ids, episodes, strict=True):
                    outcome = "success" if env % 2 == 0 else "timeout"
                    end = episode_event(run, "w0", int(ep), outcome=outcome, env_id=int(env), steps=20)
                    rec.write(keys.episode(run, "w0"), end.encode(), time.time_ns())
    proc = _train(
        "--data", str(tmp_path / "rec"), "--out", str(tmp_path / "ckpt"), "--epochs", "2", "--outcome", "success"
    )
    assert proc.returncode == 0, proc.stderr
    _, config = load_checkpoint(tmp_path / "ckpt")
    assert config["model"] == "tiny-siglip" and config["embedding_dim"] == dim
    summary = config["training_data"]
    assert summary["n_train"] + summary["n_val"] == 60 * envs // 2  # only the successful half of the episodes
    assert summary["outcomes"] == ["success"]
